"""The WaiterEnv backend "hil": the env drives the robot through the CAN stack (protocols.Backend).

Every block goes over the bus: the master streams the block's rows as setpoints (one every bus
cycle, two cycles ahead; beyond the block's end it extrapolates the last row with its velocity),
the drives interpolate and close their own 400 us loops on the plant. Every row is checked
against the joint, velocity and torque limits before it is sent. ``apply_torque`` switches
the drives to CST (by SDO) and sends the torques as torque offsets. ``info()`` carries the bus
and drive state.
"""
from __future__ import annotations

import warnings

import numpy as np

from waiter_env.control import default_gains
from waiter_env.plant.simulation import MeasurementNoise, Plant, PlantConfig
from waiter_env.env.protocols import BackendState, StepBlock

from . import cia402
from .busload import BusLoadWarning
from .runner import NODE_IDS, HilConfig, HilRig
from .units import object_dictionaries
from .safety import check_setpoints


class HilBackend:
    """Emulated CiA 402 drives over CAN on the PyBullet plant.

    Args:
        scenario: the scenario.
        gains: the drives' cascaded PD gains (default: ``control.default_gains`` at q0).
        q0: (6,) start joints rad (default: the path start with a level tray).
        gui, with_cups, noise, solver_iterations, cup_rotation, visual_shapes: plant options.
        hil: the HIL configuration (bus, cycle, drive settings, faults).
    """

    def __init__(self, scenario, gains=None, q0=None, gui: bool = False, with_cups: bool = True,
                 noise: MeasurementNoise | None = None, solver_iterations: int = 50, hil: HilConfig | None = None,
                 cup_rotation: bool = False, visual_shapes: bool = True):
        self.scenario = scenario
        self.config = hil or HilConfig()
        self.plant = Plant(scenario, PlantConfig(gui=gui, with_cups=with_cups, noise=noise,
                                                 solver_iterations=solver_iterations, cup_rotation=cup_rotation,
                                                 visual_shapes=visual_shapes), q0)
        self.dt_s = self.plant.dt_s
        self.n_cups = self.plant.cups.count
        model = scenario.robot_model(friction=False)
        self._limits = (np.asarray(model.q_min_rad), np.asarray(model.q_max_rad),
                        np.asarray(scenario.limits.qd_max_rad_s, float), np.asarray(scenario.limits.tau_max_nm, float))
        # fixed once at the first start, as SimBackend does, not re-derived at every reset's q0
        self._gains = gains if gains is not None else default_gains(model, self.plant.q0, self.dt_s)
        self._ods = object_dictionaries(NODE_IDS)
        self.rig: HilRig | None = None
        self.reset()

    def reset(self, seed: int | None = None, q0=None) -> None:
        if self.rig is not None:
            self.rig.close()
        self.plant.reset(seed=seed, q0=q0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", BusLoadWarning)
            self.rig = HilRig(self.scenario, self.config, self.plant.q, gains=self._gains, plant=self.plant,
                              ods=self._ods)
        self._phase = 0
        self._last_qd = None
        self._started = False
        self._mode = cia402.MODE_CSP
        self.saturated_steps = 0

    # --- blocks -------------------------------------------------------------------------------
    def track(self, q_ref, qd_ref, tau_ff) -> StepBlock:
        """k inner steps towards the rows of (q_ref, qd_ref, tau_ff) (k, 6), sent once per bus cycle."""
        q_ref, qd_ref, tau_ff = (np.atleast_2d(np.asarray(a, float)) for a in (q_ref, qd_ref, tau_ff))
        check_setpoints(self.plant.t_s + np.arange(len(q_ref)) * self.dt_s, q_ref, qd_ref, tau_ff, *self._limits)
        self._set_mode(cia402.MODE_CSP)
        if self._last_qd is None:
            self._last_qd = qd_ref[0]
        block = self._run(len(q_ref), lambda i: self._knot(q_ref, qd_ref, tau_ff, i))
        self._last_qd = qd_ref[-1]
        return block

    def apply_torque(self, tau, n_steps: int) -> StepBlock:
        """Hold tau (6,) N m for n_steps: the drives in CST, tau as their torque offset."""
        tau = np.asarray(tau, float)
        q_min, q_max, qd_max, tau_max = self._limits
        check_setpoints(np.array([self.plant.t_s]), self.plant.q[None], np.zeros((1, 6)), tau[None],
                        q_min - np.inf, q_max + np.inf, qd_max, tau_max)
        self._set_mode(cia402.MODE_CST)
        zero = np.zeros(6)
        return self._run(n_steps, lambda i: (self.plant.q, zero, tau))

    def _knot(self, q, qd, tau, i):
        """Row i of the block; beyond its end, the last row's position extrapolated to second order
        (the acceleration from the last two rows, across blocks), its torque held (the Coulomb
        part of the feed-forward jumps where a joint reverses: no rate to extrapolate)."""
        k = len(q) - 1
        if i <= k:
            return q[i], qd[i], tau[i]
        acc = (qd[k] - (qd[k - 1] if k >= 1 else self._last_qd)) / self.dt_s
        h = (i - k) * self.dt_s
        return q[k] + qd[k] * h + 0.5 * acc * h * h, qd[k] + acc * h, tau[k]

    def _run(self, k: int, knot) -> StepBlock:
        rig, n = self.rig, self.rig.steps_per_cycle
        if not self._started:
            rig.start(knot(0), knot(n))
            self._started = True
            if self._mode != rig.config.settings.mode:
                for node in rig.master.nodes:
                    node.sdo[0x6060].raw = self._mode
        for i in range(k):
            if self._phase == 0:
                rig.begin_cycle(knot(i + 2 * n))
            rig.inner_steps(1)
            self._phase = (self._phase + 1) % n
            if self._phase == 0:
                rig.end_cycle()
        q, qd, tau = rig.trace.recent_steps(k)
        block = StepBlock(q, qd, tau, self.plant.tau_max_nm)
        self.saturated_steps += block.saturated_steps
        return block

    def _set_mode(self, mode: int) -> None:
        if mode == self._mode:
            return
        self._mode = mode
        if self._started and "master" not in self.rig.link.bus_off:
            for node in self.rig.master.nodes:
                node.sdo[0x6060].raw = mode

    # --- readouts -----------------------------------------------------------------------------
    def state(self) -> BackendState:
        plant = self.plant
        q = plant.measured_q()
        pos, slip, fell = plant.cup_readouts()
        return BackendState(plant.t_s, q, plant.qd, plant.tau_applied_nm.copy(), pos, slip, fell,
                            self.saturated_steps)

    def render(self, width: int = 480, height: int = 360):
        return self.plant.render(width, height)

    def info(self) -> dict:
        rig = self.rig
        master = rig.master
        return {"backend": "hil", "dt_s": self.dt_s, "steps": self.plant.steps,
                "bus": {"interface": rig.config.bus.interface, "cycle_s": rig.config.bus.cycle_s,
                        "load_worst": rig.load.load_worst, "load_nominal": rig.load.load_nominal,
                        "frames": rig.link.stats.as_dict()},
                "drives": [d.status() for d in rig.station.drives],
                "drive_faults": [e.as_dict() for e in rig.station.events() if e.code],
                "emcy": list(master.emcy), "syncs": master.sync_count,
                "master_stopping": master.stopping}

    def close(self) -> None:
        if self.rig is not None:
            self.rig.close()
            self.rig = None
        self.plant.close()

    def __enter__(self) -> "HilBackend":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
