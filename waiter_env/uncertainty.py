"""What the methods do not know exactly: the scenario's ``[uncertainty]`` section.

A real cell knows its cups' friction, mass, placement and fill only within ranges: mu from a few
sliding experiments (a wet cup or another tray mat changes it), the cups placed by hand, filled
to different heights. The section states those ranges; the true values, which only the plant and
the judges see, are the ``[truth]`` section's ``mu``, ``cup_mass_factor``, ``cup_offsets_m`` and
``com_height_factor`` (``waiter_env/robot/truth.py``).

```toml
[uncertainty]
mu = [0.26, 0.40]              # range of the cups' true friction coefficient
cup_mass_factor = [0.7, 1.3]   # true cup mass / cups.mass_kg
cup_position_m = 0.008         # each cup's true point lies within +- this of its nominal one, in E's x and y
com_height_factor = [0.8, 1.2] # true centre-of-mass height / nominal
```

A key left out is known exactly (its range is the nominal value alone). ``Scenario.check`` holds
every range to these rules, each refused in one line naming the field: low end <= high end, the
nominal value inside its range, no negative (or zero, where it is a factor or mu) value, and
every cup, moved anywhere in its position box and filled anywhere in its height range, still a
valid cup on the tray that touches no other.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import ScenarioError

RANGE_KEYS = ("mu", "cup_mass_factor", "com_height_factor")
# the largest high end a range may have: [truth]'s own bounds (a larger one is a typo or a unit slip)
HIGHEST = {"mu": 10.0, "cup_mass_factor": 100.0, "com_height_factor": 100.0}


def _spec(shape, doc: str = ""):
    return {"shape": shape, "doc": doc}


@dataclass(frozen=True)
class UncertaintySpec:
    """The scenario's ``[uncertainty]`` (module docstring); None: known exactly."""

    mu: np.ndarray | None = field(default=None, metadata=_spec((2,), "range of the cups' true mu"))
    cup_mass_factor: np.ndarray | None = field(default=None, metadata=_spec((2,), "true / nominal cup mass"))
    cup_position_m: float | None = field(default=None, metadata=_spec((), "+- box of each cup's point in E's x, y"))
    com_height_factor: np.ndarray | None = field(default=None, metadata=_spec((2,), "true / nominal com height"))

    @property
    def is_empty(self) -> bool:
        """Nothing is uncertain: every key left out."""
        return all(getattr(self, k) is None for k in (*RANGE_KEYS, "cup_position_m"))

    def mu_range(self, nominal_mu: float) -> tuple[float, float]:
        return _range(self.mu, nominal_mu)

    def mass_factor_range(self) -> tuple[float, float]:
        return _range(self.cup_mass_factor, 1.0)

    def com_factor_range(self) -> tuple[float, float]:
        return _range(self.com_height_factor, 1.0)

    @property
    def position_box_m(self) -> float:
        return 0.0 if self.cup_position_m is None else float(self.cup_position_m)

    def bound(self, key: str, nominal_mu: float) -> tuple[float, float]:
        """(low, high) of ``key`` ("mu", "cup_mass_factor", "com_height_factor", "cup_position_m")."""
        if key == "mu":
            return self.mu_range(nominal_mu)
        if key == "cup_position_m":
            return -self.position_box_m, self.position_box_m
        return _range(getattr(self, key), 1.0)

    def describe(self, key: str, nominal_mu: float) -> str:
        """``uncertainty.KEY = VALUE`` as the scenario file writes it (for messages)."""
        if key == "cup_position_m":
            return f"uncertainty.cup_position_m = {self.position_box_m:g} m"
        low, high = self.bound(key, nominal_mu)
        return f"uncertainty.{key} = [{low:g}, {high:g}]"

    def draw(self, rng: np.random.Generator, nominal_mu: float, n_cups: int) -> dict:
        """One world's cup truth, uniform in every range, as ``[truth]`` keys: mu, cup_mass_factor,
        cup_offsets_m (n_cups, 2) and com_height_factor (``Scenario.with_cup_truth``)."""
        d = self.position_box_m
        return {"mu": float(rng.uniform(*self.mu_range(nominal_mu))),
                "cup_mass_factor": float(rng.uniform(*self.mass_factor_range())),
                "cup_offsets_m": rng.uniform(-d, d, (n_cups, 2)),
                "com_height_factor": float(rng.uniform(*self.com_factor_range()))}

    def to_dict(self, nominal_mu: float) -> dict:
        """Every range, the ones left out as their nominal value (for records)."""
        return {"mu": list(self.mu_range(nominal_mu)), "cup_mass_factor": list(self.mass_factor_range()),
                "cup_position_m": self.position_box_m, "com_height_factor": list(self.com_factor_range())}

    def check(self, source: str, nominal_mu: float) -> None:
        """The rules of the module docstring that need no tray: order, sign, the nominal inside."""
        for key, nominal in (("mu", nominal_mu), ("cup_mass_factor", 1.0), ("com_height_factor", 1.0)):
            value = getattr(self, key)
            if value is None:
                continue
            low, high = (float(v) for v in value)
            where = f"{source}: uncertainty.{key} = [{low:g}, {high:g}]"
            if low <= 0:
                raise ScenarioError(f"{where}: its low end must be > 0, got {low:g}")
            if low > high:
                raise ScenarioError(f"{where}: its low end {low:g} is above its high end {high:g}")
            if high > HIGHEST[key]:
                raise ScenarioError(f"{where}: its high end must be <= {HIGHEST[key]:g}, got {high:g}")
            if not low <= nominal <= high:
                what = f"cups.mu = {nominal:g}" if key == "mu" else "the nominal factor 1"
                raise ScenarioError(f"{where}: the nominal value ({what}) lies outside the range")
        if self.cup_position_m is not None and self.cup_position_m < 0:
            raise ScenarioError(f"{source}: uncertainty.cup_position_m must be >= 0 m, got {self.cup_position_m:g}")


def _range(value, nominal: float) -> tuple[float, float]:
    return (nominal, nominal) if value is None else (float(value[0]), float(value[1]))


def box_corners(d_m: float) -> np.ndarray:
    """(k, 2) the corners of the square +-d in x and y (one point, the centre, when d = 0)."""
    if d_m == 0:
        return np.zeros((1, 2))
    return np.array([[sx * d_m, sy * d_m] for sx in (-1, 1) for sy in (-1, 1)])
