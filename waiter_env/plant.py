"""The plant: PyBullet simulates the torque-driven arm, its tray and the loose cups.

One ``BulletClient`` per plant, never the default client. The only dynamics are the URDF's
(inertias from the file, PyBullet's link and joint damping off) plus the scenario's joint
friction, and the cups rest on the tray with isotropic Coulomb friction mu (eq. 17).

A known limit at 400 us: a sticking cup on an accelerating tray creeps. Bullet holds the
contact's relative *velocity* at zero, but within a step the free cup moves on a straight line
while the tray point moves on an arc, and that offset of a dt^2 / 2 per step is never corrected:
a creep of a dt / 2 (0.5 mm/s measured on a tray turning at 0.8 mu of centripetal load, which is
that figure). Bullet's friction anchors remove it but add static friction (cups then slid at 24
deg instead of atan(mu) = 18.8 deg), so they stay off: slip onset is exact, and the creep is
reported as what it is.

Joint friction: the viscous part is applied as a torque each step; the Coulomb part is applied
by PyBullet's joint velocity motor with target 0 and a force bound equal to the Coulomb torque.
That is Coulomb friction solved implicitly: it is exactly ``coulomb * sign(qd)`` while a joint
moves (the regressor's model) and holds a joint at rest against smaller torques (stiction),
without the chatter an explicit sign() torque has at 400 us.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pybullet as pb
from pybullet_utils.bullet_client import BulletClient

from .scenario import Scenario

FLOOR_Z_M = -0.6  # the pedestal in the URDF is 0.6 m high
CUP_FOOT_RADIUS_M = 0.003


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
    """

    gui: bool = False
    with_cups: bool = True
    noise: MeasurementNoise | None = None
    solver_iterations: int = 50


@dataclass
class CupBodies:
    ids: list[int] = field(default_factory=list)
    start_E: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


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
        self.friction = scenario.friction.joint_friction
        self._rng = np.random.default_rng(0)
        self.client = BulletClient(connection_mode=pb.GUI if config.gui else pb.DIRECT)
        self._cid = self.client._client
        self.q0 = np.array(default_start(scenario) if q0 is None else q0, float)
        self.reset()

    # --- construction -----------------------------------------------------------------------
    def _build(self) -> None:
        c = self.client
        c.resetSimulation()
        c.setGravity(0.0, 0.0, -self.scenario.plant.gravity_m_s2)
        c.setTimeStep(self.dt_s)
        c.setPhysicsEngineParameter(numSolverIterations=self.config.solver_iterations,
                                    enableConeFriction=1, deterministicOverlappingPairs=1,
                                    numSubSteps=0)
        floor = c.createCollisionShape(pb.GEOM_PLANE)
        self.floor_id = c.createMultiBody(0, floor, -1, [0.0, 0.0, FLOOR_Z_M])
        self.robot_id = c.loadURDF(str(self.scenario.urdf), useFixedBase=True,
                                   flags=pb.URDF_USE_INERTIA_FROM_FILE)
        self.joints = list(range(6))
        self.tray_link = self._link_index("tray")
        # PyBullet multiplies the two bodies' coefficients: 1.0 here leaves the cups' mu
        for link in range(-1, c.getNumJoints(self.robot_id)):
            c.changeDynamics(self.robot_id, link, linearDamping=0.0, angularDamping=0.0,
                             jointDamping=0.0, lateralFriction=1.0, spinningFriction=0.0,
                             rollingFriction=0.0, restitution=0.0)
        c.changeDynamics(self.robot_id, -1, activationState=pb.ACTIVATION_STATE_DISABLE_SLEEPING)
        self._check_friction_set()
        # Coulomb friction as the velocity motor's force bound (see the module docstring)
        c.setJointMotorControlArray(self.robot_id, self.joints, pb.VELOCITY_CONTROL,
                                    targetVelocities=[0.0] * 6, forces=list(self.friction.coulomb_nm))
        self._set_joints(self.q0, np.zeros(6))
        self.cups = self._make_cups() if self.config.with_cups else CupBodies()

    def _check_friction_set(self) -> None:
        for link in range(-1, self.client.getNumJoints(self.robot_id)):
            info = self.client.getDynamicsInfo(self.robot_id, link)
            if info[1] != 1.0:
                raise RuntimeError(f"PyBullet kept lateral friction {info[1]} on robot link {link}")

    def _link_index(self, name: str) -> int:
        for j in range(self.client.getNumJoints(self.robot_id)):
            if self.client.getJointInfo(self.robot_id, j)[12].decode() == name:
                return j
        raise ValueError(f"the URDF has no link {name!r}")

    def _make_cups(self) -> CupBodies:
        """Each cup: a uniform solid cylinder (mass, radius, height of the scenario) that stands
        on a foot ring, modelled as three small spheres on its rim. Three point contacts per cup
        carry the same Coulomb cone as a flat base (the slip condition of eq. 17 does not depend
        on the contact area) at three quarters of the solver cost of a cylinder's four."""
        c, spec = self.client, self.scenario.cups
        r, h, m = spec.radius_m, spec.height_m, spec.mass_kg
        angles = 2.0 * np.pi * np.arange(3) / 3.0
        feet = [[(r - CUP_FOOT_RADIUS_M) * np.cos(a), (r - CUP_FOOT_RADIUS_M) * np.sin(a),
                 -h / 2.0 + CUP_FOOT_RADIUS_M] for a in angles]
        shape = c.createCollisionShapeArray([pb.GEOM_SPHERE] * 3, radii=[CUP_FOOT_RADIUS_M] * 3,
                                            collisionFramePositions=feet)
        visual = c.createVisualShape(pb.GEOM_CYLINDER, radius=r, length=h, rgbaColor=[0.9, 0.9, 0.92, 1.0])
        inertia = [m * (3 * r**2 + h**2) / 12.0] * 2 + [m * r**2 / 2.0]
        R, p = self.tray_pose()
        orn = _quat_from_matrix(R)
        ids = []
        for pos_E in spec.positions_m:
            cup = c.createMultiBody(m, shape, visual, list(p + R @ pos_E), orn)
            c.changeDynamics(cup, -1, localInertiaDiagonal=inertia, lateralFriction=spec.mu,
                             spinningFriction=0.0, rollingFriction=0.0, restitution=0.0,
                             linearDamping=0.0, angularDamping=0.0,
                             activationState=pb.ACTIVATION_STATE_DISABLE_SLEEPING)
            ids.append(cup)
        return CupBodies(ids, np.array(spec.positions_m, float))

    # --- state --------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, q0=None) -> None:
        """Rebuild the world at rest at q0 (default: the last q0), with the cups on the tray.

        A rebuild (about 10 ms) is bit-exact whatever ran before. ``restoreState`` is not: it
        keeps the broadphase pairs that a run created (a cup that touched the floor, say), and
        the solver then visits contacts in another order. ``seed`` seeds the measurement noise;
        the physics itself is deterministic.
        """
        if q0 is not None:
            self.q0 = np.array(q0, float)
        self._build()
        self._rng = np.random.default_rng(seed)
        self.t_s = 0.0
        self.steps = 0
        self.tau_applied_nm = np.zeros(6)
        self._read_joints()
        self._cups_start_E = self.cups.start_E.copy()

    def _set_joints(self, q: np.ndarray, qd: np.ndarray) -> None:
        for j in self.joints:
            self.client.resetJointState(self.robot_id, j, q[j], qd[j])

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

    def tray_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """Tray frame E: linear velocity of its origin (3,) m/s and angular velocity (3,) rad/s, world."""
        state = self.client.getLinkState(self.robot_id, self.tray_link, computeLinkVelocity=True,
                                         computeForwardKinematics=True)
        R, p_E = _matrix_from_quat(state[5]), np.array(state[4])
        v_com, w = np.array(state[6]), np.array(state[7])
        return v_com + np.cross(w, p_E - np.array(state[0])), w

    def cup_positions_E(self) -> np.ndarray:
        """Cup centres of mass in the tray frame E, (n_cups, 3) m."""
        R, p = self.tray_pose()
        pos = [self.client.getBasePositionAndOrientation(c)[0] for c in self.cups.ids]
        return (np.array(pos).reshape(-1, 3) - p) @ R

    def cup_velocities_E(self) -> np.ndarray:
        """Cup velocities relative to the tray, in E, (n_cups, 3) m/s."""
        R, p = self.tray_pose()
        v_E, w = self.tray_velocity()
        out = []
        for c in self.cups.ids:
            pos = np.array(self.client.getBasePositionAndOrientation(c)[0])
            v = np.array(self.client.getBaseVelocity(c)[0])
            out.append(R.T @ (v - v_E - np.cross(w, pos - p)))
        return np.array(out).reshape(-1, 3)

    def cup_slip_m(self) -> np.ndarray:
        """Each cup's displacement in E since reset, (n_cups,) m."""
        return np.linalg.norm(self.cup_positions_E() - self._cups_start_E, axis=1)

    def cup_fell(self) -> np.ndarray:
        """(n_cups,) bool: the cup is no longer on the tray (off its footprint or below its top)."""
        pos = self.cup_positions_E()
        return (pos[:, 2] < 0.0) | (np.abs(pos[:, 2] - self._cups_start_E[:, 2]) > self.scenario.cups.height_m)

    def render(self, width: int = 480, height: int = 360) -> np.ndarray:
        """An RGB image (height, width, 3) uint8 from TinyRenderer (works headless)."""
        c = self.client
        view = c.computeViewMatrixFromYawPitchRoll([0.8, 0.0, 0.25], 3.0, 50.0, -32.0, 0.0, 2)
        proj = c.computeProjectionMatrixFOV(50.0, width / height, 0.05, 20.0)
        img = c.getCameraImage(width, height, view, proj, renderer=pb.ER_TINY_RENDERER)
        return np.reshape(np.asarray(img[2], dtype=np.uint8), (height, width, 4))[:, :, :3].copy()

    def close(self) -> None:
        if self.client is not None:
            self.client.disconnect()
            self.client = None

    def __enter__(self) -> "Plant":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def default_start(scenario: Scenario) -> np.ndarray:
    """Joint positions (6,) rad at the path start, with the tray level (yaw in the arm's plane)."""
    model = scenario.robot_model(friction=False)
    q123 = model.ik_wrist(scenario.wrist_path().position(0.0))
    return np.concatenate([q123, model.level_tray_wrist(q123)])


def _quat_from_matrix(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation
    return Rotation.from_matrix(R).as_quat().tolist()


def _matrix_from_quat(quat) -> np.ndarray:
    return np.array(pb.getMatrixFromQuaternion(quat)).reshape(3, 3)
