"""The scenario: path, cups, limits, joint friction, OCP and plant settings, and the plant's true
robot (``[truth]``, ``truth.py``), in one TOML file.

``load_scenario`` validates everything and raises a one-line ``ScenarioError`` that names the
field and the value: an unknown key, a wrong shape, a non-finite number, mu <= 0, a cup whose
footprint leaves the tray, or a path that leaves the workspace.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .errors import ScenarioError, UnreachableError
from .friction import JointFriction
from .model import RobotModel
from .path import WristPath
from .robot_description import SCENARIOS_DIR, tray_footprint, urdf_path
from .truth import TruthSpec, check_physical, true_urdf, truth_report
from .wrist_ik import IKConfig

PAPER_SCENARIO = SCENARIOS_DIR / "paper.toml"
N = 6


def _spec(shape, doc: str = ""):
    """Field metadata: the expected shape, () for a float, "str" or "int"; None is any length."""
    return {"shape": shape, "doc": doc}


@dataclass(frozen=True)
class RobotSpec:
    urdf: str = field(default="rx130l.urdf", metadata=_spec("str"))
    shoulder: str = field(default="front", metadata=_spec("str"))
    elbow: str = field(default="up", metadata=_spec("str"))
    wrist: str = field(default="flip", metadata=_spec("str"))

    @property
    def ik_config(self) -> IKConfig:
        return IKConfig(self.shoulder, self.elbow, self.wrist)


@dataclass(frozen=True)
class PathSpec:
    control_points_m: np.ndarray = field(metadata=_spec((None, 3), "Table 1"))
    degree: int = field(default=4, metadata=_spec("int"))


@dataclass(frozen=True)
class CupSpec:
    positions_m: np.ndarray = field(metadata=_spec((None, 3), "Table 2, in E"))
    mu: float = field(default=0.34, metadata=_spec(()))
    mass_kg: float = field(default=0.15, metadata=_spec(()))
    radius_m: float = field(default=0.03, metadata=_spec(()))
    height_m: float = field(default=0.04, metadata=_spec(()))

    @property
    def count(self) -> int:
        return len(self.positions_m)

    @property
    def inertia_diag_kg_m2(self) -> np.ndarray:
        """(3,) principal inertias of a cup, a uniform solid cylinder, about its centre of mass."""
        r, h, m = self.radius_m, self.height_m, self.mass_kg
        return np.array([m * (3 * r**2 + h**2) / 12.0] * 2 + [m * r**2 / 2.0])


@dataclass(frozen=True)
class Limits:
    tau_max_nm: np.ndarray = field(metadata=_spec((N,), "Table 3"))
    qd_max_rad_s: np.ndarray = field(metadata=_spec((N,), "Table 3"))
    wrist_qdd_max_rad_s2: float = field(default=200.0, metadata=_spec(()))
    wrist_jerk_max_rad_s3: float = field(default=1000.0, metadata=_spec(()))
    s_dd_max_1_s2: float = field(default=200.0, metadata=_spec(()))
    s_ddd_max_1_s3: float = field(default=1000.0, metadata=_spec(()))
    margin: float = field(default=0.9, metadata=_spec(()))

    @property
    def chain_acc_max(self) -> np.ndarray:
        """(4,) acceleration bounds of p = (s, q4, q5, q6): 1/s^2, then rad/s^2."""
        return np.array([self.s_dd_max_1_s2] + [self.wrist_qdd_max_rad_s2] * 3)

    @property
    def chain_jerk_max(self) -> np.ndarray:
        """(4,) jerk bounds of p = (s, q4, q5, q6), the planner's input u: 1/s^3, then rad/s^3."""
        return np.array([self.s_ddd_max_1_s3] + [self.wrist_jerk_max_rad_s3] * 3)


@dataclass(frozen=True)
class FrictionSpec:
    viscous_nm_s_rad: np.ndarray = field(metadata=_spec((N,)))
    coulomb_nm: np.ndarray = field(metadata=_spec((N,)))

    @property
    def joint_friction(self) -> JointFriction:
        return JointFriction(np.array(self.viscous_nm_s_rad), np.array(self.coulomb_nm))


@dataclass(frozen=True)
class OcpSpec:
    n_intervals: int = field(default=250, metadata=_spec("int"))
    k_jerk: float = field(default=1e-5, metadata=_spec(()))


@dataclass(frozen=True)
class PlantSpec:
    dt_s: float = field(default=4e-4, metadata=_spec(()))
    gravity_m_s2: float = field(default=9.81, metadata=_spec(()))


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Build it with ``load_scenario`` or ``Scenario.from_dict``."""

    robot: RobotSpec
    path: PathSpec
    cups: CupSpec
    limits: Limits
    friction: FrictionSpec
    ocp: OcpSpec
    plant: PlantSpec
    truth: TruthSpec = TruthSpec()
    source: str = "<dict>"

    @classmethod
    def from_dict(cls, raw: dict, source: str = "<dict>") -> "Scenario":
        sections = {f.name: f.type for f in dataclasses.fields(cls) if f.name != "source"}
        if not isinstance(raw, dict):
            raise ScenarioError(f"{source}: a scenario is a table of sections, got {type(raw).__name__}")
        for key in raw:
            if key not in sections:
                raise ScenarioError(f"{source}: unknown section [{key}] (known: {', '.join(sections)})")
        parts = {name: _parse_section(raw.get(name, {}), name, _SECTION_TYPES[name], source)
                 for name in sections}
        scenario = cls(**parts, source=source)
        scenario.check()
        return scenario

    def to_dict(self) -> dict:
        """Plain-Python dict that ``from_dict`` reads back (for the plan's JSON sidecar)."""
        out = {}
        for f in dataclasses.fields(self):
            if f.name == "source":
                continue
            part = getattr(self, f.name)
            out[f.name] = {k.name: _plain(getattr(part, k.name)) for k in dataclasses.fields(part)}
        return out

    def with_truth(self, truth: TruthSpec) -> "Scenario":
        """A copy whose plant simulates ``truth``."""
        return self.replace(truth=truth.to_dict())

    def with_random_truth(self, seed: int) -> "Scenario":
        """A copy whose plant simulates the seeded random truth ``TruthSpec.random(seed)``."""
        return self.with_truth(TruthSpec.random(seed, self.urdf.read_text()))

    def replace(self, **changes) -> "Scenario":
        """A copy with sections or ``section__field`` values changed, validated again."""
        raw = self.to_dict()
        for key, value in changes.items():
            section, _, name = key.partition("__")
            if name:
                raw[section][name] = _plain(value)
            else:
                raw[section] = value
        return Scenario.from_dict(raw, self.source)

    # --- derived objects ----------------------------------------------------------------------
    @property
    def urdf(self) -> Path:
        return urdf_path(self.robot.urdf)

    def wrist_path(self) -> WristPath:
        return WristPath(self.path.control_points_m, self.path.degree)

    def plant_urdf_text(self) -> str:
        """The URDF the plant loads: the scenario's robot with [truth] applied (``truth``). Only
        the plant and the files that record what it simulated read it."""
        return true_urdf(self.urdf.read_text(), self.truth)

    def truth_report(self) -> dict:
        """The true robot's parameters for a run's JSON (``truth.truth_report``)."""
        return truth_report(self.urdf.read_text(), self.truth, self.friction.joint_friction,
                            "nominal (no [truth] section)" if self.truth.is_nominal else self.truth.note or self.source)

    def write_plant_urdf(self, out_dir: str | Path) -> Path:
        """Write ``plant.urdf`` (the URDF the plant loads, truth applied, cups left out) into
        out_dir, atomically; returns its path."""
        path = Path(out_dir) / "plant.urdf"
        with atomic_path(path) as tmp:
            tmp.write_text(self.plant_urdf_text())
        return path

    def robot_model(self, friction: bool = True) -> RobotModel:
        """The nominal model: URDF inertias plus (unless ``friction=False``) the declared friction."""
        return RobotModel(self.urdf, self.friction.joint_friction if friction else None,
                          self.robot.ik_config, self.cups.positions_m, self.plant.gravity_m_s2)

    # --- semantic checks ----------------------------------------------------------------------
    def check(self) -> None:
        src = self.source
        _positive(src, "cups.mu", self.cups.mu)
        for name in ("mass_kg", "radius_m", "height_m"):
            _positive(src, f"cups.{name}", getattr(self.cups, name))
        for name in ("tau_max_nm", "qd_max_rad_s"):
            for j, v in enumerate(getattr(self.limits, name)):
                _positive(src, f"limits.{name}[{j}]", v)
        for name in ("wrist_qdd_max_rad_s2", "wrist_jerk_max_rad_s3", "s_dd_max_1_s2", "s_ddd_max_1_s3"):
            _positive(src, f"limits.{name}", getattr(self.limits, name))
        if not 0.0 < self.limits.margin <= 1.0:
            raise ScenarioError(f"{src}: limits.margin must be in (0, 1], got {self.limits.margin}")
        for name in ("viscous_nm_s_rad", "coulomb_nm"):
            for j, v in enumerate(getattr(self.friction, name)):
                if v < 0:
                    raise ScenarioError(f"{src}: friction.{name}[{j}] must be >= 0, got {v}")
        _positive(src, "plant.dt_s", self.plant.dt_s)
        _positive(src, "plant.gravity_m_s2", self.plant.gravity_m_s2)
        _positive(src, "ocp.k_jerk", self.ocp.k_jerk, allow_zero=True)
        if self.ocp.n_intervals < 2:
            raise ScenarioError(f"{src}: ocp.n_intervals must be >= 2, got {self.ocp.n_intervals}")
        try:
            self.robot.ik_config
        except ValueError as exc:
            raise ScenarioError(f"{src}: robot: {exc}") from None
        if not self.urdf.is_file():
            raise ScenarioError(f"{src}: robot.urdf: no such file {self.urdf}")
        check_physical(self.urdf.read_text(), self.truth, src)
        self._check_cups_on_tray()
        self._check_path()

    def _check_cups_on_tray(self) -> None:
        tray = tray_footprint(self.urdf)
        r = self.cups.radius_m
        for i, (x, y, z) in enumerate(self.cups.positions_m):
            if x - r < tray.x_min or x + r > tray.x_max or y - r < tray.y_min or y + r > tray.y_max:
                raise ScenarioError(
                    f"{self.source}: cups.positions_m[{i}] = ({x}, {y}) m: a cup of radius {r} m "
                    f"leaves the tray x [{tray.x_min:.3f}, {tray.x_max:.3f}], y [{tray.y_min:.3f}, {tray.y_max:.3f}] m")
            if z <= tray.z_top:
                raise ScenarioError(f"{self.source}: cups.positions_m[{i}] z = {z} m is not above the tray top "
                                    f"z = {tray.z_top:.3f} m")
        pos = self.cups.positions_m[:, :2]
        for i in range(len(pos)):
            for k in range(i + 1, len(pos)):
                gap = np.linalg.norm(pos[i] - pos[k])
                if gap < 2 * r:
                    raise ScenarioError(f"{self.source}: cups {i + 1} and {k + 1} overlap: centres "
                                        f"{gap:.3f} m apart, radius {r} m")

    def _check_path(self) -> None:
        cp = self.path.control_points_m
        if not 1 <= self.path.degree < len(cp):
            raise ScenarioError(f"{self.source}: path.degree = {self.path.degree} needs more than "
                                f"{self.path.degree} control points, got {len(cp)}")
        model = self.robot_model(friction=False)
        path = self.wrist_path()
        for s in np.linspace(0.0, 1.0, 401):
            try:
                model.check_reachable(path.position(s))
            except UnreachableError as exc:
                raise ScenarioError(f"{self.source}: path leaves the workspace at s = {s:.4f}: {exc}") from None


_SECTION_TYPES = {"robot": RobotSpec, "path": PathSpec, "cups": CupSpec, "limits": Limits,
                  "friction": FrictionSpec, "ocp": OcpSpec, "plant": PlantSpec, "truth": TruthSpec}


def load_scenario(path: str | Path = PAPER_SCENARIO) -> Scenario:
    """Read and validate a scenario TOML file (default: the paper's)."""
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"scenario file not found: {path}")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    return Scenario.from_dict(raw, str(path))


def _parse_section(data, name: str, cls, source: str):
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: [{name}] must be a table, got {data!r}")
    known = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in known:
            raise ScenarioError(f"{source}: unknown key {name}.{key} (known: {', '.join(known)})")
    values = {}
    for key, f in known.items():
        if key not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ScenarioError(f"{source}: missing key {name}.{key}")
            continue
        values[key] = _convert(data[key], f.metadata["shape"], f"{name}.{key}", source)
    return cls(**values)


def _convert(value, shape, where: str, source: str):
    if shape == "str":
        if not isinstance(value, str):
            raise ScenarioError(f"{source}: {where} must be a string, got {value!r}")
        return value
    if shape == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{source}: {where} must be an integer, got {value!r}")
        return value
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ScenarioError(f"{source}: {where} must be numeric, got {value!r}") from None
    expected = tuple(shape)
    if arr.ndim != len(expected) or any(e is not None and e != a for e, a in zip(expected, arr.shape)):
        dims = tuple("n" if e is None else e for e in expected)
        want = "a number" if not expected else "shape " + str(dims).replace("'", "")
        raise ScenarioError(f"{source}: {where} must be {want}, got shape {arr.shape}: {value!r}")
    if not np.all(np.isfinite(arr)):
        raise ScenarioError(f"{source}: {where} holds a non-finite number: {value!r}")
    return float(arr) if not expected else arr


def _positive(source: str, where: str, value: float, allow_zero: bool = False) -> None:
    if value < 0 or (value == 0 and not allow_zero) or not math.isfinite(value):
        raise ScenarioError(f"{source}: {where} must be {'>= 0' if allow_zero else '> 0'}, got {value}")


def _plain(value):
    return value.tolist() if isinstance(value, np.ndarray) else value
