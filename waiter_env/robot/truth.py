"""The plant's true robot: how the simulated arm differs from the nominal model (scenario [truth]).

A real robot is never its datasheet. The plant, and only the plant, loads the scenario's URDF
with the truth applied: per-link mass factors, centre-of-mass shifts and principal-inertia
factors, joint friction scaled from the nominal ``[friction]``, and a payload on the tray that
the URDF does not list. The planner, the controllers, the environment's observation and the
identification see the nominal model (``Scenario.robot_model``) or what they measured.

``true_robot_model`` exists to *judge* results against the robot that was simulated (the
identification's base-parameter error, the torques a plan really needs). Nothing that decides a
motion may call it; ``tests/waiter_env/test_truth.py`` holds that apart.

Sizes of the paper's truth (``scenarios/paper.toml``) and of ``TruthSpec.random``:
- masses 5-20 % off: CAD and datasheet masses leave out cables, dress pack, brakes and grease;
  identified link masses and first moments of industrial arms differ from CAD values by that order
  (Swevers, Verdonck, De Schutter, "Dynamic model identification for industrial robots", IEEE
  Control Systems Magazine 27(5), 2007; Khalil and Dombre, "Modeling, Identification and Control
  of Robots", 2002, ch. 12);
- centres of mass shifted 1-3 cm: the same unmodelled parts sit off the link axis, a 10-20 % mass
  share at the link radius (0.08-0.2 m here) moves the centre of mass by about that much;
- friction 0.5-2x nominal: joint friction of a geared robot joint changes by about a factor of two
  with temperature and load (Bittencourt and Gunnarsson, "Static friction in a robot joint:
  modeling and identification of load and temperature effects", J. Dyn. Sys., Meas., Control
  134(5), 2012);
- principal inertias 0.85-1.15x: follow the masses and the unmodelled parts' placement;
- payload: a tray heavier than the URDF's 1.5 kg (an anti-slip mat, a handle), 0.3-0.8 kg.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace

import numpy as np
import pinocchio as pin

from ..errors import ScenarioError
from .description import TRAY_LINK, moving_links, parse_urdf
from .friction import JointFriction

N = 6
# TruthSpec.random's ranges (see the module docstring for where they come from)
MASS_DEVIATION = (0.05, 0.20)
COM_SHIFT_M = (0.01, 0.03)
INERTIA_FACTOR = (0.85, 1.15)
FRICTION_FACTOR = (0.5, 2.0)
PAYLOAD_KG = (0.3, 0.8)
# what check_physical accepts at all: far beyond any real robot, short of numbers that overflow
PLAUSIBLE = {"mass_factors": 10.0, "inertia_factors": 10.0, "viscous_factors": 100.0, "coulomb_factors": 100.0,
             "payload_mass_kg": 100.0, "payload_inertia_kg_m2": 100.0, "payload_com_m": 1.0}
TRAY_SIZE_M = (0.34, 0.28, 0.01)  # the payload's shape for its inertia: a plate under the tray
CUP_TRUTH_KEYS = ("mu", "cup_mass_factor", "cup_offsets_m", "com_height_factor")


class TruthError(ScenarioError):
    """A truth that no physical robot can have (message names the field and the value)."""


def _spec(shape, doc: str = ""):
    return {"shape": shape, "doc": doc}


@dataclass(frozen=True)
class TruthSpec:
    """How the plant's robot differs from the URDF and the nominal friction (scenario [truth]).

    Per link, the link_1..link_6 that joints 1..6 move:

    Attributes:
        mass_factors: (6,) true mass / URDF mass.
        com_offset_m: (6, 3) shift of the centre of mass in the link's inertial frame, m.
        inertia_factors: (6, 3) factors on the URDF inertia about the centre of mass,
            I' = D I D with D = diag(sqrt(f)) (for a diagonal I: Ixx, Iyy, Izz times f).
        viscous_factors, coulomb_factors: (6,) true / nominal joint friction ([friction]).
        payload_mass_kg: mass on the tray that the URDF does not list, kg.
        payload_com_m: (3,) its centre of mass in the tray frame E, m.
        payload_inertia_kg_m2: (3,) its principal inertias about its centre of mass (axes of E).
        note: where the numbers come from.

    The cups' truth (``Scenario.true_cups``; the methods know only ``[uncertainty]``'s ranges):

    Attributes:
        mu: the cups' true friction coefficient (None: ``cups.mu``).
        cup_mass_factor: true cup mass / ``cups.mass_kg``.
        cup_offsets_m: (n_cups, 2) each cup's true point minus its nominal one, in E's x and y, m
            (None: at the nominal points).
        com_height_factor: true centre-of-mass height above the base / nominal (the cup's shape
            is the nominal one: it is filled higher or lower).
    """

    mass_factors: np.ndarray = field(default_factory=lambda: np.ones(N), metadata=_spec((N,)))
    com_offset_m: np.ndarray = field(default_factory=lambda: np.zeros((N, 3)), metadata=_spec((N, 3)))
    inertia_factors: np.ndarray = field(default_factory=lambda: np.ones((N, 3)), metadata=_spec((N, 3)))
    viscous_factors: np.ndarray = field(default_factory=lambda: np.ones(N), metadata=_spec((N,)))
    coulomb_factors: np.ndarray = field(default_factory=lambda: np.ones(N), metadata=_spec((N,)))
    payload_mass_kg: float = field(default=0.0, metadata=_spec(()))
    payload_com_m: np.ndarray = field(default_factory=lambda: np.zeros(3), metadata=_spec((3,)))
    payload_inertia_kg_m2: np.ndarray = field(default_factory=lambda: np.zeros(3), metadata=_spec((3,)))
    note: str = field(default="", metadata=_spec("str"))
    mu: float | None = field(default=None, metadata=_spec(()))
    cup_mass_factor: float = field(default=1.0, metadata=_spec(()))
    cup_offsets_m: np.ndarray | None = field(default=None, metadata=_spec((None, 2)))
    com_height_factor: float = field(default=1.0, metadata=_spec(()))

    @property
    def is_nominal(self) -> bool:
        """The plant is the nominal world: the nominal robot and the cups as the scenario says."""
        return self.robot_is_nominal and self.cups_are_nominal

    @property
    def robot_is_nominal(self) -> bool:
        """The plant's robot is the nominal model (no deviation at all)."""
        return bool(np.all(self.mass_factors == 1) and not np.any(self.com_offset_m)
                    and np.all(self.inertia_factors == 1) and np.all(self.viscous_factors == 1)
                    and np.all(self.coulomb_factors == 1) and self.payload_mass_kg == 0)

    @property
    def cups_are_nominal(self) -> bool:
        """The cups are as ``[cups]`` says: no true mu, mass, placement or fill of their own."""
        return (self.mu is None and self.cup_mass_factor == 1 and self.com_height_factor == 1
                and (self.cup_offsets_m is None or not np.any(self.cup_offsets_m)))

    def cup_fields(self) -> dict:
        """The cups' truth as ``[truth]`` keys (the ones set), to carry over to another robot truth."""
        return {k: getattr(self, k) for k in CUP_TRUTH_KEYS if getattr(self, k) is not None}

    @classmethod
    def random(cls, seed: int, urdf_text: str | None = None) -> "TruthSpec":
        """A seeded random truth with the documented sizes (module docstring).

        With ``urdf_text``, inertia factors that would make a link unphysical (a flat link_6 is
        close to the triangle inequality's edge) are drawn again from the same generator, so the
        result is still one truth per seed.
        """
        rng = np.random.default_rng(seed)
        truth = cls._draw(rng, seed)
        while urdf_text is not None and not is_physical(urdf_text, truth):
            truth = replace(truth, inertia_factors=rng.uniform(*INERTIA_FACTOR, (N, 3)))
        return truth

    @classmethod
    def _draw(cls, rng: np.random.Generator, seed: int) -> "TruthSpec":
        sign = lambda shape: rng.choice([-1.0, 1.0], shape)
        mass = 1.0 + sign(N) * rng.uniform(*MASS_DEVIATION, N)
        direction = rng.standard_normal((N, 3))
        com = direction / np.linalg.norm(direction, axis=1, keepdims=True) * rng.uniform(*COM_SHIFT_M, (N, 1))
        inertia = rng.uniform(*INERTIA_FACTOR, (N, 3))
        log_f = lambda: np.exp(rng.uniform(*np.log(FRICTION_FACTOR), N))
        viscous, coulomb = log_f(), log_f()
        m_p = float(rng.uniform(*PAYLOAD_KG))
        com_p = np.array([0.17 + rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), -0.005])
        return cls(mass, com, inertia, viscous, coulomb, m_p, com_p, plate_inertia(m_p),
                   note=f"TruthSpec.random(seed={seed}): waiter_env/robot/truth.py's documented ranges")

    def to_dict(self) -> dict:
        """The spec as ``[truth]`` keys (the ones left unset are left out)."""
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.__dict__.items()
                if v is not None}

    def friction(self, nominal: JointFriction) -> JointFriction:
        """The plant's joint friction: the nominal friction times the truth's factors."""
        return JointFriction(nominal.viscous_nm_s_rad * self.viscous_factors,
                             nominal.coulomb_nm * self.coulomb_factors)


def plate_inertia(mass_kg: float, size_m=TRAY_SIZE_M) -> np.ndarray:
    """(3,) principal inertias of a uniform box of the given size, about its centre."""
    a, b, c = size_m
    return mass_kg / 12.0 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])


# --- the true URDF ----------------------------------------------------------------------------
def true_urdf(urdf_text: str, truth: TruthSpec) -> str:
    """The URDF text with the truth applied: the robot the plant simulates (without its cups)."""
    try:
        root = ET.fromstring(urdf_text, parser=ET.XMLParser(target=ET.TreeBuilder(insert_comments=True)))
    except ET.ParseError as exc:
        raise TruthError(f"the URDF is not XML: {exc}") from None
    for j, link in enumerate(moving_links(root)):
        m, c, inertia = _read_inertial(link)
        D = np.diag(np.sqrt(truth.inertia_factors[j]))
        _write_inertial(link, m * truth.mass_factors[j], c + truth.com_offset_m[j], D @ inertia @ D)
    if truth.payload_mass_kg > 0:
        tray = root.find(f"./link[@name='{TRAY_LINK}']")
        if tray is None:
            raise TruthError(f"the URDF has no link {TRAY_LINK!r} to carry the payload")
        combined = pin.Inertia(*_read_inertial(tray)) + pin.Inertia(
            truth.payload_mass_kg, np.asarray(truth.payload_com_m, float), np.diag(truth.payload_inertia_kg_m2))
        _write_inertial(tray, combined.mass, combined.lever, combined.inertia)
    root.insert(0, ET.Comment(" waiter: the plant's true robot, the URDF with the scenario's [truth] applied "
                              "(waiter_env/robot/truth.py); masses, centres of mass and inertias differ from the "
                              "nominal model's "))
    return ET.tostring(root, encoding="unicode")


def _read_inertial(link: ET.Element) -> tuple[float, np.ndarray, np.ndarray]:
    """(mass, centre of mass (3,), inertia about it (3, 3)) in the link frame."""
    name = link.get("name")
    inertial = link.find("inertial")
    if inertial is None or inertial.find("mass") is None or inertial.find("inertia") is None:
        raise TruthError(f"URDF link {name!r} has no <inertial> with <mass> and <inertia>")
    origin = inertial.find("origin")
    xyz = _vector(origin.get("xyz", "0 0 0") if origin is not None else "0 0 0", name, "origin xyz")
    rpy = _vector(origin.get("rpy", "0 0 0") if origin is not None else "0 0 0", name, "origin rpy")
    e = inertial.find("inertia")
    try:
        get = lambda k: float(e.get(k, 0.0))
        local = np.array([[get("ixx"), get("ixy"), get("ixz")],
                          [get("ixy"), get("iyy"), get("iyz")],
                          [get("ixz"), get("iyz"), get("izz")]])
        mass = float(inertial.find("mass").get("value"))
    except (TypeError, ValueError):
        raise TruthError(f"URDF link {name!r}: its <mass> or <inertia> holds something that is not a number") from None
    if not (np.all(np.isfinite(local)) and math.isfinite(mass)):
        raise TruthError(f"URDF link {name!r}: its <mass> or <inertia> holds a non-finite number")
    R = pin.rpy.rpyToMatrix(*rpy)
    return mass, xyz, R @ local @ R.T


def _vector(text: str, link: str, what: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.split()])
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise TruthError(f"URDF link {link!r}: inertial {what} must be 3 finite numbers, got {text!r}")
    return v


def _write_inertial(link: ET.Element, mass: float, com: np.ndarray, inertia: np.ndarray) -> None:
    """Rewrite <inertial> in the link frame (rpy 0) with Python-float reprs (urdfdom reads them)."""
    inertial = link.find("inertial")
    origin = inertial.find("origin")
    if origin is None:
        origin = ET.SubElement(inertial, "origin")
    origin.set("xyz", " ".join(repr(float(v)) for v in com))
    origin.set("rpy", "0 0 0")
    inertial.find("mass").set("value", repr(float(mass)))
    e = inertial.find("inertia")
    for k, (a, b) in {"ixx": (0, 0), "ixy": (0, 1), "ixz": (0, 2), "iyy": (1, 1), "iyz": (1, 2), "izz": (2, 2)}.items():
        e.set(k, repr(float(inertia[a, b])))


# --- physical checks --------------------------------------------------------------------------
def check_physical(urdf_text: str, truth: TruthSpec, source: str) -> None:
    """Raise TruthError (one line, naming the field) unless every true link is a physical body:
    mass > 0, inertia about the centre of mass positive definite and its principal moments obeying
    the triangle inequality (I1 + I2 >= I3)."""
    _check_plausible(truth, source)
    root = parse_urdf(urdf_text)
    for j, link in enumerate(moving_links(root)):
        m, _, inertia = _read_inertial(link)
        mass = m * truth.mass_factors[j]
        if not mass > 0:
            raise TruthError(f"{source}: truth.mass_factors[{j}] = {truth.mass_factors[j]} gives "
                             f"{link.get('name')} a mass of {mass:.4g} kg (must be > 0)")
        f = truth.inertia_factors[j]
        if np.any(f <= 0):
            raise TruthError(f"{source}: truth.inertia_factors[{j}] = {f.tolist()}: every factor must be > 0")
        D = np.diag(np.sqrt(f))
        _check_inertia(D @ inertia @ D, f"truth.inertia_factors[{j}] = {f.tolist()}", link.get("name"), source)
    if truth.payload_mass_kg < 0:
        raise TruthError(f"{source}: truth.payload_mass_kg must be >= 0, got {truth.payload_mass_kg}")
    if truth.payload_mass_kg > 0:
        _check_inertia(np.diag(truth.payload_inertia_kg_m2),
                       f"truth.payload_inertia_kg_m2 = {np.asarray(truth.payload_inertia_kg_m2).tolist()}",
                       "the payload", source)
    for name in ("viscous_factors", "coulomb_factors"):
        bad = np.flatnonzero(getattr(truth, name) < 0)
        if bad.size:
            j = int(bad[0])
            raise TruthError(f"{source}: truth.{name}[{j}] must be >= 0, got {getattr(truth, name)[j]}")
    shift = np.linalg.norm(truth.com_offset_m, axis=1)
    if np.any(shift > 0.5):
        j = int(np.argmax(shift))
        raise TruthError(f"{source}: truth.com_offset_m[{j}] moves the centre of mass by {shift[j]:.3f} m "
                         f"(more than 0.5 m, off the link)")


def _check_plausible(truth: TruthSpec, source: str) -> None:
    """Every number of the truth within PLAUSIBLE's bounds (in absolute value)."""
    for name, bound in PLAUSIBLE.items():
        values = np.abs(np.atleast_1d(np.asarray(getattr(truth, name), float)))
        if np.any(values > bound):
            raise TruthError(f"{source}: truth.{name} = {np.asarray(getattr(truth, name)).tolist()} is implausible: "
                             f"each value must be within {bound:g} in size")


def is_physical(urdf_text: str, truth: TruthSpec) -> bool:
    try:
        check_physical(urdf_text, truth, "")
    except TruthError:
        return False
    return True


def _check_inertia(inertia: np.ndarray, field_desc: str, body: str, source: str) -> None:
    moments = np.linalg.eigvalsh(0.5 * (inertia + inertia.T))
    if moments[0] <= 0:
        raise TruthError(f"{source}: {field_desc} gives {body} a principal inertia of {moments[0]:.4g} "
                         f"kg m^2 (must be > 0)")
    a, b, c = moments
    if a + b < c * (1 - 1e-9):
        raise TruthError(f"{source}: {field_desc} gives {body} principal inertias "
                         f"({a:.4g}, {b:.4g}, {c:.4g}) kg m^2 that break the triangle inequality "
                         f"({a:.4g} + {b:.4g} < {c:.4g}): no body has them")


# --- judging results against the truth -----------------------------------------------------------
def truth_report(urdf_text: str, truth: TruthSpec, nominal_friction: JointFriction, source: str) -> dict:
    """The truth's parameters for a run's JSON: the spec, and the true links' masses, centres of mass
    and inertias, and the true friction, as the plant loaded them."""
    root = parse_urdf(true_urdf(urdf_text, truth))
    links = {}
    for link in moving_links(root) + [root.find(f"./link[@name='{TRAY_LINK}']")]:
        m, c, inertia = _read_inertial(link)
        links[link.get("name")] = {"mass_kg": m, "com_m": c.tolist(), "inertia_about_com_kg_m2": inertia.tolist()}
    friction = truth.friction(nominal_friction)
    return {"source": source, "nominal": bool(truth.is_nominal), "spec": truth.to_dict(),
            "links": links, "friction": {"viscous_nm_s_rad": friction.viscous_nm_s_rad.tolist(),
                                         "coulomb_nm": friction.coulomb_nm.tolist()},
            "urdf": "plant.urdf", "seen_by": "the plant only; planner, controllers and identification "
                                             "use the nominal model or what they measured"}


def true_robot_model(scenario, friction: bool = True):
    """A ``RobotModel`` of the robot the plant simulates (truth applied, cups not included).

    For judging results only (the identification's base-parameter error, the torques a plan
    really needs): nothing that decides a motion may use it.
    """
    import tempfile
    from pathlib import Path

    from .model import RobotModel

    with tempfile.TemporaryDirectory(prefix="waiter_truth_") as tmp:
        urdf = Path(tmp) / "plant.urdf"
        urdf.write_text(scenario.plant_urdf_text())
        fric = scenario.truth.friction(scenario.friction.joint_friction) if friction else None
        model = RobotModel(urdf, fric, scenario.robot.ik_config, scenario.cups.positions_m,
                           scenario.plant.gravity_m_s2)
    return model
