"""The scenario: path, cups, limits, joint friction, OCP and plant settings, what the methods do
not know exactly (``[uncertainty]``, ``uncertainty.py``), and the plant's true robot and cups
(``[truth]``, ``truth.py``), in one TOML file.

``load_scenario`` validates everything and raises a one-line ``ScenarioError`` that names the
field and the value: an unknown key, a wrong shape, a non-finite number, mu <= 0, a cup whose
footprint leaves the tray, or a path that leaves the workspace.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tomli_w

from .atomic import atomic_path
from .errors import ScenarioError, UnreachableError, UrdfError
from .robot.description import SCENARIOS_DIR, check_structure, parse_urdf, tray_footprint, urdf_path
from .robot.friction import JointFriction
from .robot.model import RobotModel
from .robot.path import WristPath
from .robot.truth import TruthSpec, check_physical, true_urdf, truth_report
from .robot.wrist_ik import IKConfig
from .uncertainty import UncertaintySpec

PAPER_SCENARIO = SCENARIOS_DIR / "paper.toml"
N = 6
N_INTERVALS_RANGE = (2, 5000)
# plausible ranges, inclusive (a low bound of 0 is exclusive): outside them a value is a typo or a unit slip
RANGES = {"cups.mu": (0.0, 10.0, ""), "cups.mass_kg": (1e-4, 100.0, "kg"), "cups.radius_m": (1e-3, 0.5, "m"),
          "cups.height_m": (1e-3, 0.5, "m"), "plant.dt_s": (1e-5, 0.1, "s"),
          "plant.gravity_m_s2": (0.0, 100.0, "m/s^2"), "ocp.n_intervals": (*N_INTERVALS_RANGE, "")}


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
    radius_m: float = field(default=0.03, metadata=_spec((), "the base's radius"))
    height_m: float = field(default=0.04, metadata=_spec(()))
    com_height_m: float | None = field(default=None, metadata=_spec((), "above the base; default height / 2"))

    @property
    def count(self) -> int:
        return len(self.positions_m)

    @property
    def com_height(self) -> float:
        """Height of a cup's centre of mass above its base, m."""
        return self.height_m / 2 if self.com_height_m is None else self.com_height_m

    @property
    def tip_ratio(self) -> float:
        """r / h_com: a sticking cup stays upright while |f_t| <= (r / h_com) f_z in E, the same
        cone as eq. (18) with r / h_com for mu (the contact force's line of action stays inside
        the round base)."""
        return self.radius_m / self.com_height

    def contact_coefficients(self, mu: float | None = None, tip: bool = True) -> np.ndarray:
        """(n_cups,) the cone coefficient that binds each cup: min(mu, r / h_com), or mu alone."""
        mu = self.mu if mu is None else mu
        return np.full(self.count, min(mu, self.tip_ratio) if tip else mu)

    def stick_ratios(self, forces: np.ndarray, mu: float | None = None, tip: bool = True) -> np.ndarray:
        """(..., n_cups) |f_t| / (c f_z) of the cups' specific forces (..., n_cups, 3) in E, with c the
        cone coefficient that binds (``contact_coefficients``: min(mu, r / h_com), eq. 18 and the
        tip-over cone; mu alone with ``tip=False``), inf where f_z <= 0. A cup neither slides nor
        tips while its ratio is <= 1: the env's ratio, the residual's and the planner's check."""
        from .robot.model import stick_ratios

        return stick_ratios(forces, self.contact_coefficients(mu, tip))

    def binding(self, mu: float | None = None) -> list[str]:
        """Per cup, which constraint binds first: "slip" (mu) or "tip" (r / h_com)."""
        mu = self.mu if mu is None else mu
        return ["tip" if self.tip_ratio < mu else "slip"] * self.count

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
    cup_rotation: bool = field(default=False, metadata=_spec("bool", "cups may tip and spin (plant.PlantConfig)"))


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
    uncertainty: UncertaintySpec = UncertaintySpec()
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
            out[f.name] = {k.name: _plain(getattr(part, k.name)) for k in dataclasses.fields(part)
                           if getattr(part, k.name) is not None}
        return out

    def to_toml(self) -> str:
        """The validated scenario as TOML text, which ``Scenario.from_toml`` reads back equal."""
        return tomli_w.dumps(self.to_dict())

    def sha256(self) -> str:
        """SHA-256 of ``to_toml()``: the scenario's identity in plan files and run records."""
        return hashlib.sha256(self.to_toml().encode()).hexdigest()

    @classmethod
    def from_toml(cls, text: str, source: str = "<toml>") -> "Scenario":
        try:
            raw = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
        return cls.from_dict(raw, source)

    def first_difference(self, other: "Scenario") -> str | None:
        """The first field (``section.key``) whose value differs from ``other``'s, or None."""
        mine, theirs = self.to_dict(), other.to_dict()
        for section in mine:
            for key in mine[section]:
                if mine[section][key] != theirs.get(section, {}).get(key):
                    return f"{section}.{key}"
        return None

    def with_truth(self, truth: TruthSpec) -> "Scenario":
        """A copy whose plant simulates ``truth``."""
        return self.replace(truth=truth.to_dict())

    def with_random_truth(self, seed: int) -> "Scenario":
        """A copy whose plant simulates the seeded random truth ``TruthSpec.random(seed)`` (the
        cups' truth, if any, kept)."""
        return self.with_truth(dataclasses.replace(TruthSpec.random(seed, self.urdf.read_text()),
                                                   **self.truth.cup_fields()))

    def with_cup_truth(self, mu: float | None = None, cup_mass_factor: float = 1.0, cup_offsets_m=None,
                       com_height_factor: float = 1.0) -> "Scenario":
        """A copy whose plant's cups have this truth (``TruthSpec``'s cup fields; the robot's truth kept)."""
        cups = {"mu": mu, "cup_mass_factor": cup_mass_factor, "com_height_factor": com_height_factor,
                "cup_offsets_m": None if cup_offsets_m is None else np.asarray(cup_offsets_m, float)}
        return self.with_truth(dataclasses.replace(self.truth, **cups))

    def true_cups(self) -> CupSpec:
        """The cups the plant simulates: ``[cups]`` with the truth's mu, mass, offsets and fill.
        Only the plant and the judges read it; the methods know ``[uncertainty]``'s ranges."""
        cups, t = self.cups, self.truth
        com = cups.com_height * t.com_height_factor
        pos = np.array(cups.positions_m, float)
        if t.cup_offsets_m is not None and np.shape(t.cup_offsets_m) == (cups.count, 2):
            pos[:, :2] += t.cup_offsets_m
        pos[:, 2] += com - cups.com_height
        return dataclasses.replace(cups, positions_m=pos, mu=cups.mu if t.mu is None else float(t.mu),
                                   mass_kg=cups.mass_kg * t.cup_mass_factor, com_height_m=com)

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
        """The true robot's parameters and the true cups for a run's JSON (``truth.truth_report``)."""
        report = truth_report(self.urdf.read_text(), self.truth, self.friction.joint_friction,
                              "nominal (no [truth] section)" if self.truth.is_nominal
                              else self.truth.note or self.source)
        cups = self.true_cups()
        report["cups"] = {"mu": cups.mu, "mass_kg": cups.mass_kg, "positions_m": cups.positions_m.tolist(),
                          "offsets_m": (cups.positions_m - self.cups.positions_m)[:, :2].tolist(),
                          "com_height_m": cups.com_height, "nominal": bool(self.truth.cups_are_nominal),
                          "within_uncertainty": self.truth_within_uncertainty()}
        return report

    def truth_within_uncertainty(self) -> bool:
        """The cups' truth lies inside the ``[uncertainty]`` ranges (a truth outside them is allowed:
        it tests what a method does when the world is not what it was told)."""
        u, t, cups = self.uncertainty, self.truth, self.true_cups()
        inside = lambda value, bounds: bounds[0] - 1e-12 <= value <= bounds[1] + 1e-12
        offsets = np.abs(cups.positions_m - self.cups.positions_m)[:, :2]
        return bool(inside(cups.mu, u.mu_range(self.cups.mu)) and inside(t.cup_mass_factor, u.mass_factor_range())
                    and inside(t.com_height_factor, u.com_factor_range())
                    and np.all(offsets <= u.position_box_m + 1e-12))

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
        if not 0.0 < self.cups.com_height < self.cups.height_m:
            raise ScenarioError(f"{src}: cups.com_height_m = {self.cups.com_height} m puts the centre of mass "
                                f"outside a cup {self.cups.height_m} m high")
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
        _positive(src, "ocp.k_jerk", self.ocp.k_jerk, allow_zero=True)
        self._check_ranges()
        self.uncertainty.check(src, self.cups.mu)
        self._check_cup_truth()
        try:
            self.robot.ik_config
        except ValueError as exc:
            raise ScenarioError(f"{src}: robot: {exc}") from None
        try:
            check_physical(self._urdf_text(), self.truth, src)
            self._check_cups_on_tray()
            self._check_uncertain_cups_on_tray()
            self._check_cups_on_tray(self.true_cups(), "truth.cup_offsets_m")
        except UrdfError as exc:
            raise UrdfError(f"{src}: robot.urdf = {_show(self.robot.urdf)}: {exc}") from None
        self._check_path()

    def _check_ranges(self) -> None:
        for where, (low, high, unit) in RANGES.items():
            section, name = where.split(".")
            value = getattr(getattr(self, section), name)
            if not ((low < value if low == 0 else low <= value) and value <= high):
                shown = f"{value:g}" if isinstance(value, float) else str(value)
                bounds = f"{'(' if low == 0 else '['}{low:g}, {high:g}]"
                raise ScenarioError(f"{self.source}: {where} = {shown} {unit} is out of range: it must be in "
                                    f"{bounds} {unit}".replace("  ", " ").rstrip())

    def _urdf_text(self) -> str:
        """The URDF's text once it is known to be a URDF with the parts the model reads."""
        try:
            exists = self.urdf.is_file()
            text = self.urdf.read_bytes().decode("utf-8") if exists else None
        except (OSError, ValueError) as exc:  # unreadable, a name the OS refuses, or not UTF-8
            reason = "not UTF-8 text" if isinstance(exc, UnicodeDecodeError) else getattr(exc, "strerror", None) or exc
            raise UrdfError(f"cannot read it as a URDF: {reason}") from None
        if text is None:
            raise UrdfError(f"no such file {_show(str(self.urdf))}")
        check_structure(parse_urdf(text))
        return text

    def _check_cups_on_tray(self, cups: CupSpec | None = None, where: str = "cups.positions_m") -> None:
        """Every cup of ``cups`` (default ``[cups]``) on the tray top and touching no other; the
        message names ``where``, the field that put it there."""
        cups = self.cups if cups is None else cups
        tray = tray_footprint(self.urdf)
        r = cups.radius_m
        for i, (x, y, z) in enumerate(cups.positions_m):
            if x - r < tray.x_min or x + r > tray.x_max or y - r < tray.y_min or y + r > tray.y_max:
                raise ScenarioError(
                    f"{self.source}: {where}[{i}] puts cup {i + 1} at ({x:.4g}, {y:.4g}) m: a cup of radius {r} m "
                    f"leaves the tray x [{tray.x_min:.3f}, {tray.x_max:.3f}], y [{tray.y_min:.3f}, {tray.y_max:.3f}] m")
            base = z - cups.com_height
            if abs(base - tray.z_top) > 1e-3:
                raise ScenarioError(
                    f"{self.source}: {where}[{i}] z = {z} m puts the cup's base at z = {base:.4f} m, "
                    f"not on the tray top z = {tray.z_top:.3f} m (its centre of mass is {cups.com_height} m "
                    f"above its base: cups.com_height_m, default height_m / 2)")
        pos = cups.positions_m[:, :2]
        for i in range(len(pos)):
            for k in range(i + 1, len(pos)):
                gap = np.linalg.norm(pos[i] - pos[k])
                if gap < 2 * r:
                    raise ScenarioError(f"{self.source}: {where} makes cups {i + 1} and {k + 1} overlap: centres "
                                        f"{gap:.3f} m apart, radius {r} m")

    def _check_uncertain_cups_on_tray(self) -> None:
        """Every cup anywhere in its position box stays on the tray and touches no other, and its
        centre of mass stays inside it over the whole height range."""
        u, cups = self.uncertainty, self.cups
        high = cups.com_height * u.com_factor_range()[1]
        if not high < cups.height_m:
            raise ScenarioError(f"{self.source}: {u.describe('com_height_factor', cups.mu)} puts the centre of "
                                f"mass {high:.4g} m above the base, outside a cup {cups.height_m} m high")
        d = u.position_box_m
        if d == 0:
            return
        where = u.describe("cup_position_m", cups.mu)
        for corner in ((d, d), (d, -d), (-d, d), (-d, -d)):
            moved = np.array(cups.positions_m, float)
            moved[:, :2] += corner
            try:
                self._check_cups_on_tray(dataclasses.replace(cups, positions_m=moved), "cups.positions_m")
            except ScenarioError as exc:
                if "overlap" not in str(exc):
                    raise ScenarioError(f"{self.source}: {where} moves a cup off the tray: "
                                        f"{str(exc).removeprefix(self.source + ': ')}") from None
        pos = np.asarray(cups.positions_m, float)[:, :2]
        for i in range(len(pos)):
            for k in range(i + 1, len(pos)):
                closest = np.linalg.norm(np.maximum(np.abs(pos[i] - pos[k]) - 2 * d, 0.0))
                if closest < 2 * cups.radius_m:
                    raise ScenarioError(f"{self.source}: {where} can make cups {i + 1} and {k + 1} overlap: their "
                                        f"centres may come {closest:.3f} m close, radius {cups.radius_m} m")

    def _check_cup_truth(self) -> None:
        """The cups' truth: mu, mass and fill factors > 0 and plausible, one offset per cup, the
        centre of mass inside the cup (the tray check follows with the URDF's)."""
        t, src = self.truth, self.source
        if t.mu is not None and not 0.0 < t.mu <= RANGES["cups.mu"][1]:
            raise ScenarioError(f"{src}: truth.mu must be in (0, {RANGES['cups.mu'][1]:g}], got {t.mu:g}")
        for name, bound in (("cup_mass_factor", 100.0), ("com_height_factor", 100.0)):
            value = getattr(t, name)
            if not 0.0 < value <= bound:
                raise ScenarioError(f"{src}: truth.{name} must be in (0, {bound:g}], got {value:g}")
        if t.cup_offsets_m is not None and np.shape(t.cup_offsets_m) != (self.cups.count, 2):
            raise ScenarioError(f"{src}: truth.cup_offsets_m must be one [dx, dy] per cup, shape "
                                f"({self.cups.count}, 2), got shape {np.shape(t.cup_offsets_m)}")
        com = self.cups.com_height * t.com_height_factor
        if not com < self.cups.height_m:
            raise ScenarioError(f"{src}: truth.com_height_factor = {t.com_height_factor:g} puts the centre of mass "
                                f"{com:.4g} m above the base, outside a cup {self.cups.height_m} m high")

    def _check_path(self) -> None:
        cp = self.path.control_points_m
        if self.path.degree < 1:
            raise ScenarioError(f"{self.source}: path.degree must be >= 1 (1: straight segments), "
                                f"got {self.path.degree}")
        if self.path.degree >= len(cp):
            raise ScenarioError(f"{self.source}: path.degree = {self.path.degree} needs more than "
                                f"{self.path.degree} control points, got {len(cp)}")
        try:
            model = self.robot_model(friction=False)
        except (ValueError, RuntimeError, IndexError) as exc:  # Pinocchio refuses the URDF
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise UrdfError(f"{self.source}: robot.urdf = {_show(self.robot.urdf)}: the robot model cannot be "
                            f"built from it: {first}") from None
        path = self.wrist_path()
        for s in np.linspace(0.0, 1.0, 401):
            try:
                model.check_reachable(path.position(s))
            except UnreachableError as exc:
                raise ScenarioError(f"{self.source}: path leaves the workspace at s = {s:.4f}: {exc}") from None


_SECTION_TYPES = {"robot": RobotSpec, "path": PathSpec, "cups": CupSpec, "limits": Limits,
                  "friction": FrictionSpec, "ocp": OcpSpec, "plant": PlantSpec, "uncertainty": UncertaintySpec,
                  "truth": TruthSpec}


def load_scenario(path: str | Path = PAPER_SCENARIO) -> Scenario:
    """Read and validate a scenario TOML file (default: the paper's)."""
    path = Path(path)
    try:
        if not path.is_file():
            raise ScenarioError(f"scenario file not found: {path}")
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: not UTF-8 text (byte {exc.start}): a scenario is a TOML file") from None
    except (OSError, ValueError) as exc:
        raise ScenarioError(f"{path}: cannot read the scenario: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        raw = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, RecursionError) as exc:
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
            raise ScenarioError(f"{source}: {where} must be a string, got {_show(value)}")
        return value
    if shape == "bool":
        if not isinstance(value, bool):
            raise ScenarioError(f"{source}: {where} must be true or false, got {_show(value)}")
        return value
    if shape == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{source}: {where} must be an integer, got {_show(value)}")
        return value
    expected = tuple(shape)
    dims = tuple("n" if e is None else e for e in expected)
    want = "a number" if not expected else "shape " + str(dims).replace("'", "")
    if (leaf := _non_number(value)) is not None:
        kind = {bool: "a boolean", str: "a string", dict: "a table"}.get(type(leaf), type(leaf).__name__)
        raise ScenarioError(f"{source}: {where} must {'hold numbers only' if expected else 'be a number'}, "
                            f"got {_show(leaf)} ({kind})")
    try:
        arr = np.asarray(value, dtype=float)
    except (ValueError, OverflowError):  # ragged lists, or an integer beyond any float
        raise ScenarioError(f"{source}: {where} must be {want} of finite numbers, got {_show(value)}") from None
    if arr.ndim != len(expected) or any(e is not None and e != a for e, a in zip(expected, arr.shape)):
        raise ScenarioError(f"{source}: {where} must be {want}, got shape {arr.shape}: {_show(value)}")
    if not np.all(np.isfinite(arr)):
        raise ScenarioError(f"{source}: {where} holds a non-finite number: {value!r}")
    return float(arr) if not expected else arr


def _non_number(value):
    """The first leaf of nested lists that is not an int or a float (booleans are not numbers), else None."""
    if isinstance(value, list):
        return next((bad for v in value if (bad := _non_number(v)) is not None), None)
    return None if isinstance(value, (int, float)) and not isinstance(value, bool) else value


def _show(value, limit: int = 60) -> str:
    """A value as the message shows it: TOML's true and false, anything else by repr, cut short."""
    text = str(value).lower() if isinstance(value, bool) else repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _positive(source: str, where: str, value: float, allow_zero: bool = False) -> None:
    if value < 0 or (value == 0 and not allow_zero) or not math.isfinite(value):
        raise ScenarioError(f"{source}: {where} must be {'>= 0' if allow_zero else '> 0'}, got {value}")


def _plain(value):
    return value.tolist() if isinstance(value, np.ndarray) else value
