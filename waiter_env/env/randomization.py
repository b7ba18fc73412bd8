"""Domain randomization of WaiterEnv: the world of an episode, drawn as ``waiter bench`` draws its
randomized family (planners/bench/config.py):

  mu x U(1 - mu_spread, 1 + mu_spread); each cup's (x, y) in E shifted by U(-cup_shift_m, cup_shift_m);
  a seeded random true robot (``TruthSpec.random``, link masses 5-20 % off, centres of mass
  1-3 cm, friction 0.5-2x, a tray payload; the plant alone sees it); the cups' true mass x
  U(1 - mass_spread, 1 + mass_spread).

The draws come in that order from one generator (the env's ``np_random``), so a generator in the
same state gives the bench's world. The controller (feed-forward, eq. 11) and the env's stick
ratios know mu and the cup positions of the episode, but not the true robot or the cup mass, as
the bench's planners do. A World can also hide the cups' truth from the controller (true mu,
points, fill: ``World.cup_truth``), as the bench's uncertain family does; ``RandomizeConfig`` never
draws it.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ..errors import WaiterError
from ..scenario import Scenario


class RandomizeError(WaiterError, ValueError):
    """A randomization range or a world is out of range."""


@dataclass(frozen=True)
class RandomizeConfig:
    """The ranges of WaiterEnv's domain randomization (module docstring); bench's defaults.

    Attributes:
        mu_spread: mu x U(1 - mu_spread, 1 + mu_spread), in [0, 1).
        cup_shift_m: each cup's (x, y) in E + U(-cup_shift_m, cup_shift_m) each, m, >= 0.
        mass_spread: true cup mass x U(1 - mass_spread, 1 + mass_spread), in [0, 1).
        random_truth: a seeded random true robot per episode (False: the scenario's own [truth]).
    """

    mu_spread: float = 0.15
    cup_shift_m: float = 0.010
    mass_spread: float = 0.10
    random_truth: bool = True

    def __post_init__(self):
        for name in ("mu_spread", "mass_spread"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise RandomizeError(f"RandomizeConfig.{name} must be in [0, 1), got {value!r}")
        if not 0.0 <= self.cup_shift_m < math.inf:
            raise RandomizeError(f"RandomizeConfig.cup_shift_m must be >= 0 m, got {self.cup_shift_m!r}")

    def draw(self, rng: np.random.Generator, n_cups: int) -> "World":
        """One world from ``rng``, in the bench's order (module docstring)."""
        mu = float(rng.uniform(1 - self.mu_spread, 1 + self.mu_spread))
        shift = rng.uniform(-self.cup_shift_m, self.cup_shift_m, (n_cups, 2))
        truth_seed = int(rng.integers(2**31))
        mass = float(rng.uniform(1 - self.mass_spread, 1 + self.mass_spread))
        return World(mu, tuple(map(tuple, shift.tolist())), truth_seed if self.random_truth else None, mass)

    def check_fits(self, nominal: Scenario) -> None:
        """Refuse ranges that could put a cup off the tray or onto another one: every cup shifted
        to the corners of its square must stay a valid scenario, and no two cups may touch."""
        if self.cup_shift_m == 0.0:
            return
        d = self.cup_shift_m
        pos = np.asarray(nominal.cups.positions_m, float)
        for sx, sy in ((d, d), (d, -d), (-d, d), (-d, -d)):
            moved = pos.copy()
            moved[:, :2] += (sx, sy)
            try:
                nominal.replace(cups__positions_m=moved)
            except WaiterError as exc:
                raise RandomizeError(f"RandomizeConfig.cup_shift_m = {d} m moves a cup off the tray: {exc}") from None
        gaps = [np.linalg.norm(pos[i, :2] - pos[k, :2]) for i in range(len(pos)) for k in range(i + 1, len(pos))]
        if gaps and min(gaps) - 2 * math.sqrt(2) * d < 2 * nominal.cups.radius_m:
            raise RandomizeError(f"RandomizeConfig.cup_shift_m = {d} m can make two cups overlap "
                                 f"(closest centres {min(gaps):.3f} m apart, radius {nominal.cups.radius_m} m)")


@dataclass(frozen=True)
class World:
    """One episode's world relative to the scenario: factors 1 and shifts 0 are the scenario's.

    mu_factor and cup_shift_m are told to the controller (``known``); the other fields are the
    plant's alone (``cup_truth``): the bench's uncertain family sets the last three, the cups' truth
    drawn from the scenario's ``[uncertainty]``, which no controller is told.

    Attributes:
        mu_factor: mu over the scenario's.
        cup_shift_m: (n_cups, 2) x, y shifts of the cups in E, m (empty: none).
        truth_seed: the plant's random true robot (None: the scenario's [truth]).
        mass_factor: the cups' true mass over the scenario's (the controller assumes the scenario's).
        true_mu: the cups' true mu (None: the known one, scenario mu x mu_factor).
        true_cup_offsets_m: (n_cups, 2) each cup's true point minus its known one in E's x, y, m
            (empty: at the known points).
        com_height_factor: the cups' true centre-of-mass height over the scenario's.
    """

    mu_factor: float = 1.0
    cup_shift_m: tuple = ()
    truth_seed: int | None = None
    mass_factor: float = 1.0
    true_mu: float | None = None
    true_cup_offsets_m: tuple = ()
    com_height_factor: float = 1.0

    @classmethod
    def from_option(cls, value) -> "World":
        """A World from ``reset(options={"world": ...})``: a World, a dict of its fields, or "nominal"."""
        if isinstance(value, World):
            return value
        if value == "nominal":
            return cls()
        if not isinstance(value, dict):
            raise RandomizeError(f"options['world'] must be a World, a dict of its fields or 'nominal', "
                                 f"got {value!r}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(value) - known)
        if unknown:
            raise RandomizeError(f"options['world'] has unknown field {unknown[0]!r} "
                                 f"(known: {', '.join(sorted(known))})")
        shift = value.get("cup_shift_m", ())
        hidden = value.get("true_cup_offsets_m", ())
        return cls(float(value.get("mu_factor", 1.0)), tuple(map(tuple, np.asarray(shift, float).tolist())),
                   None if value.get("truth_seed") is None else int(value["truth_seed"]),
                   float(value.get("mass_factor", 1.0)),
                   None if value.get("true_mu") is None else float(value["true_mu"]),
                   tuple(map(tuple, np.asarray(hidden, float).tolist())), float(value.get("com_height_factor", 1.0)))

    @property
    def is_nominal(self) -> bool:
        return (self.mu_factor == 1.0 and not np.any(self.cup_shift_m) and self.truth_seed is None
                and self.mass_factor == 1.0 and not self.hides_cups)

    @property
    def hides_cups(self) -> bool:
        """The plant's cups have a truth the controller is not told (true mu, points or fill)."""
        return self.true_mu is not None or bool(np.any(self.true_cup_offsets_m)) or self.com_height_factor != 1.0

    def known(self, nominal: Scenario) -> Scenario:
        """The scenario as the controller knows it: mu and the cup positions of this world."""
        cups = nominal.cups
        pos = np.asarray(cups.positions_m, float).copy()
        if len(self.cup_shift_m):
            shift = np.asarray(self.cup_shift_m, float)
            if shift.shape != (len(pos), 2):
                raise RandomizeError(f"World.cup_shift_m must be ({len(pos)}, 2), got shape {shift.shape}")
            pos[:, :2] += shift
        if not (self.mu_factor > 0 and self.mass_factor > 0):
            raise RandomizeError(f"World factors must be > 0, got mu_factor {self.mu_factor}, "
                                 f"mass_factor {self.mass_factor}")
        known_cups = dataclasses.replace(cups, mu=cups.mu * self.mu_factor, positions_m=pos)
        return dataclasses.replace(nominal, cups=known_cups)

    def cup_truth(self) -> dict | None:
        """The cups' hidden truth as ``Scenario.with_cup_truth``'s keywords (mu, cup_offsets_m,
        com_height_factor), which the plant alone simulates (``simulation.world_scenario``); None
        when nothing is hidden."""
        if not self.hides_cups:
            return None
        if not (self.com_height_factor > 0 and (self.true_mu is None or self.true_mu > 0)):
            raise RandomizeError(f"World.true_mu and com_height_factor must be > 0, got {self.true_mu}, "
                                 f"{self.com_height_factor}")
        offsets = np.asarray(self.true_cup_offsets_m, float) if len(self.true_cup_offsets_m) else None
        return {"mu": self.true_mu, "cup_offsets_m": offsets, "com_height_factor": self.com_height_factor}

    def to_dict(self) -> dict:
        return {"mu_factor": self.mu_factor, "cup_shift_m": [list(r) for r in self.cup_shift_m],
                "truth_seed": self.truth_seed, "mass_factor": self.mass_factor, "true_mu": self.true_mu,
                "true_cup_offsets_m": [list(r) for r in self.true_cup_offsets_m],
                "com_height_factor": self.com_height_factor}
