"""The plant: PyBullet simulates the torque-driven arm, its tray and the loose cups.

One ``BulletClient`` per plant, never the default client, made by ``connect`` (which keeps
PyBullet's ``argv[0]=`` off stdout). The plant simulates the true robot,
not the nominal model: the URDF with the scenario's [truth] applied (masses, centres of mass,
inertias, a tray payload; ``waiter_env/robot/truth.py``) and the true joint friction. Its only dynamics
are those (inertias from the file, PyBullet's link and joint damping off), and the cups rest on
the tray with isotropic Coulomb friction mu (eq. 17).

The cups are links of the robot's multibody, each hung from the tray by free, undriven joints
(``waiter_env.plant.cups``): PyBullet then integrates their offsets in E, and a sticking cup does not creep as
a loose world body does at 400 us. Their only hold is the contact with the tray.

One URDF file per plant: the generated URDF (truth and cups applied) is written once into the
plant's own temporary folder and rewritten only when ``set_world`` changes it. PyBullet's file
cache is off: it keeps every file it ever read by name, which a new temporary file per reset
turned into a leak of about 13 KiB per reset.

Joint friction: the viscous part is applied as a torque each step; the Coulomb part is applied
by PyBullet's joint velocity motor with target 0 and a force bound equal to the Coulomb torque.
That is Coulomb friction solved implicitly: it is exactly ``coulomb * sign(qd)`` while a joint
moves (the regressor's model) and holds a joint at rest against smaller torques (stiction),
without the chatter an explicit sign() torque has at 400 us.
"""
from __future__ import annotations

import dataclasses
import math
import shutil
import tempfile
import weakref
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pybullet as pb
from pybullet_utils.bullet_client import BulletClient

from ..console import c_stdout_silenced
from ..errors import BackendError
from ..robot.truth import TruthSpec
from ..scenario import Scenario
from . import cups

FLOOR_Z_M = -0.6  # the pedestal in the URDF is 0.6 m high
CUP_FOOT_RADIUS_M = 0.003
# PyBullet frees a removed body's collision shapes only with resetSimulation (bullet3 issue 1807),
# about 22 kB a reload of the robot with its cups: so many reloads, then a new world (Plant.reset)
RELOADS_PER_WORLD = 15
# collision groups: robot links touch neither each other nor the tray, the cups touch everything
FLOOR, ARM, TRAY, CUP = 1, 2, 4, 8
COLLIDES_WITH = {ARM: FLOOR | CUP, TRAY: FLOOR | CUP, CUP: FLOOR | ARM | TRAY | CUP}


def connect(connection_mode: int = pb.DIRECT) -> BulletClient:
    """A new ``BulletClient``. PyBullet prints ``argv[0]=`` on C's stdout as it connects: that goes
    to /dev/null, so a command's stdout holds its result alone. Its build-time banner is on stderr
    and stays there."""
    with c_stdout_silenced():
        return BulletClient(connection_mode=connection_mode)


@dataclass(frozen=True)
class MeasurementNoise:
    """Seeded sensor noise: encoder quantization and white noise on q, torque noise.

    Attributes:
        encoder_resolution_rad: quantization step of the joint positions (0: none).
        q_std_rad: standard deviation of white noise on q.
        tau_std_frac: standard deviation of the measured torque noise, as a fraction of tau_max.
    """

    encoder_resolution_rad: float = 2 * np.pi / 2**20
    q_std_rad: float = 0.0
    tau_std_frac: float = 0.002


@dataclass(frozen=True)
class PlantConfig:
    """How to build the plant.

    Attributes:
        gui: open PyBullet's GUI instead of the headless DIRECT mode.
        with_cups: place the scenario's cups on the tray.
        noise: measurement noise, or None for exact readouts.
        solver_iterations: PyBullet's constraint-solver iterations per step.
        cup_rotation: let the cups tip and spin too (``waiter_env.plant.cups``; the step then costs about
            4.5 times as much); ``[plant] cup_rotation`` in the scenario does the same.
        visual_shapes: load the URDF's visual shapes, which only ``render`` and the GUI draw; without
            them a reset costs some 4 ms less and the physics is bit-identical.
    """

    gui: bool = False
    with_cups: bool = True
    noise: MeasurementNoise | None = None
    solver_iterations: int = 50
    cup_rotation: bool = False
    visual_shapes: bool = True


@dataclass(frozen=True)
class Camera:
    """A camera for ``Plant.render``: it looks at ``target_m`` from ``distance_m`` away, turned by
    ``yaw_deg`` about the world's z and tilted by ``pitch_deg`` (negative: from above), as
    PyBullet's ``computeViewMatrixFromYawPitchRoll`` (z up) takes them.

    Attributes:
        target_m: (3,) the point in the image centre, world frame, m.
        distance_m: from the target to the eye, m.
        yaw_deg, pitch_deg: the eye's direction, deg.
        fov_deg: vertical field of view, deg.
    """

    target_m: tuple[float, float, float] = (0.8, 0.0, 0.25)
    distance_m: float = 3.0
    yaw_deg: float = 50.0
    pitch_deg: float = -32.0
    fov_deg: float = 50.0
    near_m: float = 0.05
    far_m: float = 20.0

    def matrices(self, width: int, height: int) -> tuple[list[float], list[float]]:
        """PyBullet's view and projection matrices (16 floats each, column-major) for the image size."""
        view = pb.computeViewMatrixFromYawPitchRoll(list(self.target_m), self.distance_m, self.yaw_deg,
                                                    self.pitch_deg, 0.0, 2)
        proj = pb.computeProjectionMatrixFOV(self.fov_deg, width / height, self.near_m, self.far_m)
        return list(view), list(proj)

    def project(self, points_m, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """World points (n, 3) m onto the image of ``render``: pixel coordinates (n, 2) (x right,
        y down, from the top-left corner) and (n,) their depth on the scale of the depth buffer
        ``render(..., depth=True)`` returns (0 at the near plane, 1 at the far one; NaN behind
        the camera), so that a point is hidden where the buffer holds a smaller depth."""
        view, proj = (np.asarray(m, float).reshape(4, 4).T for m in self.matrices(width, height))
        points = np.atleast_2d(np.asarray(points_m, float))
        clip = np.hstack([points, np.ones((len(points), 1))]) @ (proj @ view).T
        w = clip[:, 3]
        front = w > self.near_m
        ndc = clip[:, :3] / np.where(front, w, 1.0)[:, None]
        px = np.column_stack([(ndc[:, 0] + 1.0) * 0.5 * width, (1.0 - ndc[:, 1]) * 0.5 * height])
        return px, np.where(front, 0.5 * (ndc[:, 2] + 1.0), np.nan)

@dataclass
class CupBodies:
    """The cups in the robot's multibody: link indices (n,), slide joints (n, 3) along E's x, y, z,
    and their start points in E (n, 3) m."""

    links: list[int] = field(default_factory=list)
    slide_joints: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), int))
    start_E: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def count(self) -> int:
        return len(self.links)


class Plant:
    """The simulated robot with tray and cups, stepped at the scenario's dt (400 us).

    Args:
        scenario: the validated scenario (cups, friction, limits, dt).
        config: build options.
        q0: (6,) initial joint positions in rad; default: the path start with the tray level.
    """

    def __init__(self, scenario: Scenario, config: PlantConfig = PlantConfig(), q0=None):
        self.scenario = scenario
        self.config = config
        self.dt_s = scenario.plant.dt_s
        self.tau_max_nm = np.array(scenario.limits.tau_max_nm, float)
        self.cup_rotation = config.cup_rotation or scenario.plant.cup_rotation
        folder = tempfile.mkdtemp(prefix="waiter_plant_")
        # removed on close, or quietly when the plant is collected unclosed (no ResourceWarning)
        self._remove_folder = weakref.finalize(self, shutil.rmtree, folder, ignore_errors=True)
        self._urdf_file = Path(folder) / "plant.urdf"
        self._written_text: str | None = None
        self._use_world(scenario)
        self._rng = np.random.default_rng(0)
        self.client = connect(pb.GUI if config.gui else pb.DIRECT)
        self.robot_id: int | None = None  # no robot in the world yet: the first reset builds it
        self._reloads = 0
        self._loaded: tuple[tuple, int] | None = None  # (_world_key(), saveState id) of the world as loaded
        self._cid = self.client._client
        self.q0 = np.array(default_start(scenario) if q0 is None else q0, float)
        self.reset()

    # --- construction -----------------------------------------------------------------------
    def set_world(self, scenario: Scenario) -> None:
        """Simulate ``scenario``'s world (its truth, cups, mu and friction) from the next ``reset``
        on: domain randomization. Its robot, path, limits and dt must be this plant's."""
        self._use_world(scenario)

    def _use_world(self, scenario: Scenario) -> None:
        # the true robot: only the plant reads the scenario's [truth] (waiter_env/robot/truth.py)
        self.scenario = scenario
        self.friction = scenario.truth.friction(scenario.friction.joint_friction)
        self.true_cups = scenario.true_cups()  # the cups' truth: mu, mass, placement, fill
        self._urdf_text = scenario.plant_urdf_text()
        self._load_text = self._urdf_text
        if self.config.with_cups:
            self._load_text = cups.with_cups(self._urdf_text, self.true_cups, CUP_FOOT_RADIUS_M,
                                             rotation=self.cup_rotation)

    def _build(self) -> None:
        """Load the robot into the world: the same world with the last robot removed (``reset``),
        or every RELOADS_PER_WORLD loads a new one with the floor. Saves the loaded world's state
        (``_loaded``), which ``reset`` restores while the world stays the same (``_world_key``)."""
        c = self.client
        if self._loaded is not None:
            c.removeState(self._loaded[1])
            self._loaded = None
        if self.robot_id is None or self._reloads >= RELOADS_PER_WORLD:
            c.resetSimulation()
            floor = c.createCollisionShape(pb.GEOM_PLANE)
            self.floor_id = c.createMultiBody(0, floor, -1, [0.0, 0.0, FLOOR_Z_M])
            self._reloads = 0
        else:
            c.removeBody(self.robot_id)
            self._reloads += 1
        c.setGravity(0.0, 0.0, -self.scenario.plant.gravity_m_s2)
        c.setTimeStep(self.dt_s)
        c.setPhysicsEngineParameter(numSolverIterations=self.config.solver_iterations,
                                    enableConeFriction=1, deterministicOverlappingPairs=1,
                                    numSubSteps=0, enableFileCaching=0)
        self.robot_id = self._load_robot()
        self._indices = self._read_indices()
        self.joints = list(range(6))
        self.tray_link = self._link_index("tray")
        self.cups = self._find_cups() if self.config.with_cups else CupBodies()
        self._slide_list = self.cups.slide_joints.ravel().tolist()
        self._set_link_dynamics()
        self._check_friction_set()
        # Coulomb friction as the velocity motor's force bound (see the module docstring)
        c.setJointMotorControlArray(self.robot_id, self.joints, pb.VELOCITY_CONTROL,
                                    targetVelocities=[0.0] * 6, forces=list(self.friction.coulomb_nm))
        self._free_cup_joints()
        self._set_joints(self.q0, np.zeros(6))
        if not self.cup_rotation:  # restoreState misses some state of the cups' spherical joints
            c.performCollisionDetection()  # the start's contact manifolds go into the saved state (reset)
            self._loaded = (self._world_key(), c.saveState())

    def _world_key(self) -> tuple:
        """All that ``_build`` takes from the world: the URDF (truth and cups), then the cups' mu,
        the joints' Coulomb friction and gravity, which are set after loading."""
        return (self._load_text, self.true_cups.mu, tuple(self.friction.coulomb_nm.tolist()),
                self.scenario.plant.gravity_m_s2)

    def _load_robot(self) -> int:
        """The true robot (``Scenario.plant_urdf_text``: the URDF with [truth] applied), with the
        cups appended under the tray when the plant has cups."""
        flags = pb.URDF_USE_INERTIA_FROM_FILE
        if not (self.config.visual_shapes or self.config.gui):
            flags |= pb.URDF_IGNORE_VISUAL_SHAPES
        if self.config.with_cups:
            flags |= pb.URDF_USE_SELF_COLLISION | pb.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT
        text = self._load_text
        if text != self._written_text:
            self._urdf_file.write_text(text)
            self._written_text = text
        return self.client.loadURDF(str(self._urdf_file), useFixedBase=True, flags=flags)

    def _find_cups(self) -> CupBodies:
        n = self.scenario.cups.count
        links = [self._link_index(cups.cup_link_name(i)) for i in range(n)]
        slides = [[self._joint_index(cups.slide_joint_name(i, a)) for a in cups.SLIDE_AXES]
                  for i in range(n)]
        return CupBodies(links, np.array(slides, int).reshape(n, 3), np.array(self.true_cups.positions_m, float))

    def _set_link_dynamics(self) -> None:
        """No hidden damping anywhere; mu on the cups and 1.0 elsewhere (PyBullet multiplies the
        two bodies' coefficients); collision groups (``COLLIDES_WITH``); no sleeping."""
        robot, cid = self.robot_id, self._cid  # pb's functions with the client id: no BulletClient lookups
        for link in range(-1, len(self._indices["joint"])):
            is_cup = link in self.cups.links
            pb.changeDynamics(robot, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                              lateralFriction=self.true_cups.mu if is_cup else 1.0, spinningFriction=0.0,
                              rollingFriction=0.0, restitution=0.0, physicsClientId=cid)
            if link >= 0:
                group = CUP if is_cup else TRAY if link == self.tray_link else ARM
                pb.setCollisionFilterGroupMask(robot, link, group, COLLIDES_WITH[group], physicsClientId=cid)
        pb.changeDynamics(robot, -1, activationState=pb.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=cid)

    def _free_cup_joints(self) -> None:
        """Switch off PyBullet's default motors on the cups' joints (the spherical joints' hold
        the cups upright otherwise): nothing but contact holds a cup."""
        c = self.client
        slides = self._slide_list
        if slides:
            c.setJointMotorControlArray(self.robot_id, slides, pb.VELOCITY_CONTROL, forces=[0.0] * len(slides))
        for link in self.cups.links if self.cup_rotation else []:
            c.setJointMotorControlMultiDof(self.robot_id, link, pb.POSITION_CONTROL, targetPosition=[0, 0, 0, 1],
                                           positionGain=0.0, velocityGain=0.0, force=[0.0, 0.0, 0.0])

    def _check_friction_set(self) -> None:
        for link in range(-1, len(self._indices["joint"])):
            want = self.true_cups.mu if link in self.cups.links else 1.0
            info = pb.getDynamicsInfo(self.robot_id, link, physicsClientId=self._cid)
            if info[1] != want:
                raise RuntimeError(f"PyBullet kept lateral friction {info[1]} on link {link}, not {want}")

    def _read_indices(self) -> dict[str, dict[str, int]]:
        """{"joint": {name: index}, "link": {name: index}} of the loaded robot, read once per load."""
        out: dict[str, dict[str, int]] = {"joint": {}, "link": {}}
        for j in range(pb.getNumJoints(self.robot_id, physicsClientId=self._cid)):
            info = pb.getJointInfo(self.robot_id, j, physicsClientId=self._cid)
            out["joint"][info[1].decode()] = j
            out["link"][info[12].decode()] = j
        return out

    def _link_index(self, name: str) -> int:
        return self._info_index("link", name)

    def _joint_index(self, name: str) -> int:
        return self._info_index("joint", name)

    def _info_index(self, kind: str, name: str) -> int:
        try:
            return self._indices[kind][name]
        except KeyError:
            raise ValueError(f"the URDF has no {kind} {name!r}") from None

    # --- state --------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, q0=None) -> None:
        """Back at rest at q0 (default: the last q0), with the cups on the tray; ``seed`` seeds the
        measurement noise (the physics itself is deterministic).

        Bit-exact whatever ran before: a reset plant moves as a new one does
        (tests/waiter_env/test_plant.py, test_env_conventions.py). While the world is the one
        loaded last (``set_world`` not called with another), the state saved right after loading
        it, before any step, is restored (``restoreState``, a fraction of a millisecond) and the
        joints are set to q0. That state holds the contact manifolds of the start (collision
        detection runs before it is saved): restoring it replaces the cached contact points of the
        last episode, and their warm-start impulses, which restoring a state without manifolds
        left in place for the next step (a seeded reset then stepped otherwise after some
        histories: Gymnasium's determinism check failed now and then in torque mode).
        Not with rotating cups: after a run, a restored plant's spherical joints move the cups
        otherwise than a new plant's. Else, and for a new world, the robot is removed from the
        world and loaded again: the body takes its contact manifolds and broadphase pairs with it,
        and PyBullet sorts the pairs that remain (``deterministicOverlappingPairs``). The floor,
        static, stays. Every RELOADS_PER_WORLD such reloads a new world is built, since PyBullet
        frees removed robots' shapes only with it.
        """
        if q0 is not None:
            self.q0 = np.array(q0, float)
        if self._loaded is not None and self._loaded[0] == self._world_key():
            self.client.restoreState(self._loaded[1])
            self._set_joints(self.q0, np.zeros(6))
        else:
            self._build()
        self._rng = np.random.default_rng(seed)
        self.t_s = 0.0
        self.steps = 0
        self.tau_applied_nm = np.zeros(6)
        self._read_joints()

    def _set_joints(self, q: np.ndarray, qd: np.ndarray) -> None:
        for j in self.joints:
            pb.resetJointState(self.robot_id, j, q[j], qd[j], physicsClientId=self._cid)

    def _read_joints(self) -> None:
        states = pb.getJointStates(self.robot_id, self.joints, physicsClientId=self._cid)
        q, qd = zip(*[s[:2] for s in states])
        self._q, self._qd = np.array(q), np.array(qd)

    # --- stepping -----------------------------------------------------------------------------
    def step(self, tau_cmd_nm) -> None:
        """Apply motor torques (6,) N m, saturated at tau_max, for one step of dt_s."""
        tau = np.minimum(np.maximum(tau_cmd_nm, -self.tau_max_nm), self.tau_max_nm)
        self.tau_applied_nm = tau
        net = tau - self.friction.viscous_nm_s_rad * self._qd
        # the module functions with an explicit client id: BulletClient's per-call wrapping
        # would cost a tenth of a physics step
        pb.setJointMotorControlArray(self.robot_id, self.joints, pb.TORQUE_CONTROL,
                                     forces=net.tolist(), physicsClientId=self._cid)
        pb.stepSimulation(physicsClientId=self._cid)
        self.t_s += self.dt_s
        self.steps += 1
        self._read_joints()

    def step_feedback(self, offset_nm: np.ndarray, k_q, k_qd) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """len(offset_nm) steps of the linear state feedback tau_i = offset_nm[i] - k_q q - k_qd qd
        (``CascadedPD.block_law``), each as ``step`` takes it: the same float operations in the
        same order, so the motion is bit-identical to ``step(offset_nm[i] - k_q * q - k_qd * qd)``
        called step by step. The loop runs on Python floats: for six joints they cost less than
        numpy's per-call overhead, and a block of 25 spends a quarter less Python per step than
        ``step`` does. Returns q, qd and the applied (saturated) torques after each step, (k, 6)
        each, and the number of steps in which a torque was cut at tau_max (``saturated``)."""
        robot, joints, cid, torque_mode = self.robot_id, self.joints, self._cid, pb.TORQUE_CONTROL
        set_motors, step, read = pb.setJointMotorControlArray, pb.stepSimulation, pb.getJointStates
        tau_max, viscous = self.tau_max_nm.tolist(), self.friction.viscous_nm_s_rad.tolist()
        k_q, k_qd = _per_joint(k_q), _per_joint(k_qd)
        q, qd = self._q.tolist(), self._qd.tolist()
        out_q, out_qd, out_tau = [], [], []  # flat, six per step: numpy reads a flat list faster
        t_s, dt_s, cut_steps = self.t_s, self.dt_s, 0
        for row in np.asarray(offset_nm, float).tolist():
            tau, net, cut = [], [], False
            for o, a, x, b, v, m, c in zip(row, k_q, q, k_qd, qd, tau_max, viscous):
                t = o - a * x - b * v
                if t >= m:  # step's saturation without min/max calls; |t| = m counts as cut, as in saturated
                    t, cut = m, True
                elif t <= -m:
                    t, cut = -m, True
                tau.append(t)
                net.append(t - c * v)
            cut_steps += cut
            set_motors(robot, joints, torque_mode, forces=net, physicsClientId=cid)
            step(cid)  # positional: keyword parsing costs a tenth of the read
            t_s += dt_s
            states = read(robot, joints, cid)
            q, qd, _, _ = zip(*states)  # (position, velocity, reaction, torque) per joint
            out_q += q
            out_qd += qd
            out_tau += tau
        self.t_s = t_s
        self.steps += len(out_q) // 6
        if out_q:
            self._q, self._qd, self.tau_applied_nm = np.array(q), np.array(qd), np.array(tau)
        return (np.array(out_q).reshape(-1, 6), np.array(out_qd).reshape(-1, 6), np.array(out_tau).reshape(-1, 6),
                cut_steps)

    # --- readouts -----------------------------------------------------------------------------
    @property
    def saturated(self) -> np.ndarray:
        """(6,) bool: the last step's torque command was cut at tau_max."""
        return np.abs(self.tau_applied_nm) >= self.tau_max_nm

    @property
    def q(self) -> np.ndarray:
        """True joint positions (6,) rad."""
        return self._q.copy()

    @property
    def qd(self) -> np.ndarray:
        """True joint velocities (6,) rad/s."""
        return self._qd.copy()

    def measured_q(self) -> np.ndarray:
        """Joint positions (6,) rad as the encoders report them (noise and quantization if set)."""
        noise = self.config.noise
        if noise is None:
            return self.q
        q = self._q + noise.q_std_rad * self._rng.standard_normal(6)
        if noise.encoder_resolution_rad > 0:
            q = np.round(q / noise.encoder_resolution_rad) * noise.encoder_resolution_rad
        return q

    def measured_tau(self) -> np.ndarray:
        """Applied motor torques (6,) N m as measured (noise if set)."""
        noise = self.config.noise
        if noise is None:
            return self.tau_applied_nm.copy()
        return self.tau_applied_nm + noise.tau_std_frac * self.tau_max_nm * self._rng.standard_normal(6)

    def tray_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Tray frame E in the world: R_IE (3, 3) and origin (3,) m."""
        state = self.client.getLinkState(self.robot_id, self.tray_link, computeForwardKinematics=True)
        return _matrix_from_quat(state[5]), np.array(state[4])

    def cup_positions_E(self) -> np.ndarray:
        """Cup centres of mass in the tray frame E, (n_cups, 3) m."""
        return self.cups.start_E + self._cup_slides()[0]

    def cup_velocities_E(self) -> np.ndarray:
        """Cup velocities relative to the tray, in E, (n_cups, 3) m/s."""
        return self._cup_slides()[1]

    def _cup_slides(self) -> tuple[np.ndarray, np.ndarray]:
        """The slide joints' positions and velocities, each (n_cups, 3): the offsets in E."""
        states = self._cup_joint_states()
        return (np.array([s[0] for s in states]).reshape(-1, 3),
                np.array([s[1] for s in states]).reshape(-1, 3))

    def _cup_joint_states(self) -> tuple:
        if self.cups.count == 0:
            return ()
        return pb.getJointStates(self.robot_id, self._slide_list, physicsClientId=self._cid)

    def cup_slip_m(self) -> np.ndarray:
        """Each cup's slip since reset, (n_cups,) m: its displacement in the tray's plane (E's x-y)."""
        return self.cup_readouts()[1]

    def cup_sink_m(self) -> np.ndarray:
        """Each cup's vertical settling into its contact since reset, (n_cups,) m (down positive):
        the solver's contact penetration, not slip."""
        return -self._cup_slides()[0][:, 2]

    def cup_fell(self) -> np.ndarray:
        """(n_cups,) bool: the cup is no longer on the tray (off its footprint or below its top)."""
        return self.cup_readouts()[2]

    def cup_tilt_rad(self) -> np.ndarray:
        """(n_cups,) each cup's tilt against the tray normal, rad (0 unless the cups may rotate)."""
        if not self.cup_rotation or self.cups.count == 0:
            return np.zeros(self.cups.count)
        quats = [pb.getJointStateMultiDof(self.robot_id, link, physicsClientId=self._cid)[0]
                 for link in self.cups.links]
        return np.array([np.arccos(np.clip(_matrix_from_quat(q)[2, 2], -1.0, 1.0)) for q in quats])

    def cup_readouts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """From one read of the cups' joints: positions in E (n_cups, 3) m, slip since reset in the
        tray's plane (n_cups,) m and fallen flags (n_cups,) bool."""
        flat = [s[0] for s in self._cup_joint_states()]  # x, y, z of each cup in turn
        pos = self.cups.start_E + np.array(flat).reshape(-1, 3)
        # a few cups: Python's floats cost less than numpy's calls, and round alike
        x, y, z, h = flat[0::3], flat[1::3], flat[2::3], self.scenario.cups.height_m
        slip = np.array([math.sqrt(a * a + b * b) for a, b in zip(x, y)])  # the in-plane norm
        fell = np.array([top < 0.0 or abs(dz) > h for top, dz in zip(pos[:, 2].tolist(), z)], bool)
        if self.cup_rotation:
            fell |= self.cup_tilt_rad() > np.pi / 4  # tipped over
        return pos, slip, fell

    def render(self, width: int = 480, height: int = 360, camera: Camera | None = None, *,
               target=None, distance: float | None = None, depth: bool = False):
        """An RGB image (height, width, 3) uint8 from TinyRenderer (works headless).

        Args:
            width, height: image size, px.
            camera: where to look from (default ``Camera()``: the whole arm from 3 m).
            target: (3,) m, look at this point instead (the tray's origin, say: a camera that
                follows the tray); distance: m, from this far instead.
            depth: also return the depth buffer (height, width) float, on the scale of
                ``Camera.project``'s depth.
        """
        if not (self.config.visual_shapes or self.config.gui):
            raise BackendError("Plant.render needs the visual shapes: this plant was built with "
                             "PlantConfig(visual_shapes=False)")
        camera = camera or Camera()
        if target is not None or distance is not None:
            camera = replace(camera, target_m=tuple(camera.target_m if target is None else map(float, target)),
                             distance_m=camera.distance_m if distance is None else float(distance))
        view, proj = camera.matrices(width, height)
        img = self.client.getCameraImage(width, height, view, proj, renderer=pb.ER_TINY_RENDERER)
        rgb = np.reshape(np.asarray(img[2], dtype=np.uint8), (height, width, 4))[:, :, :3].copy()
        if depth:
            return rgb, np.reshape(np.asarray(img[3], dtype=float), (height, width))
        return rgb

    def close(self) -> None:
        if self.client is not None:
            self.client.disconnect()
            self.client = None
        self._remove_folder()

    def __enter__(self) -> "Plant":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _per_joint(k) -> list[float]:
    """A gain as six Python floats: one per joint, or one for all."""
    k = np.asarray(k, float)
    return k.tolist() if k.shape == (6,) else np.broadcast_to(k, (6,)).tolist()


def default_start(scenario: Scenario) -> np.ndarray:
    """Joint positions (6,) rad at the path start, with the tray level (yaw in the arm's plane)."""
    model = scenario.robot_model(friction=False)
    q123 = model.ik_wrist(scenario.wrist_path().position(0.0))
    return np.concatenate([q123, model.level_tray_wrist(q123)])


def world_scenario(known: Scenario, truth_seed: int | None = None, cup_mass_kg: float | None = None,
                   cup_truth: dict | None = None) -> Scenario:
    """The plant's world of a domain-randomized episode: ``known`` (the cups' positions and mu as
    the controller knows them) with the seeded random true robot ``TruthSpec.random(truth_seed)``
    (None: ``known``'s own [truth]) and the cups' true mass (None: ``known``'s). The same draw as
    ``Scenario.with_random_truth``, without its 20 ms of validation: the changes lie in ranges that
    ``waiter_env.env.randomization`` validated once. ``cup_truth``: the cups' hidden truth
    (``World.cup_truth``: mu, cup_offsets_m, com_height_factor, validated here: a cup stays on the
    tray), kept over the random robot as ``with_random_truth`` keeps it."""
    if cup_truth is not None:
        known = known.with_cup_truth(cup_mass_factor=known.truth.cup_mass_factor, **cup_truth)
    truth = known.truth if truth_seed is None else dataclasses.replace(
        TruthSpec.random(truth_seed, known.urdf.read_text()), **known.truth.cup_fields())
    cups_spec = known.cups if cup_mass_kg is None else dataclasses.replace(known.cups, mass_kg=float(cup_mass_kg))
    return dataclasses.replace(known, truth=truth, cups=cups_spec)


def _matrix_from_quat(quat) -> np.ndarray:
    return np.array(pb.getMatrixFromQuaternion(quat)).reshape(3, 3)
