"""The "sim" backend: the PyBullet plant under the cascaded PD, block by block (protocols.Backend)."""
from __future__ import annotations

import os
import sys

import numpy as np

from ..control import CascadedPD, CascadedPDGains, default_gains
from ..env.protocols import BackendState, StepBlock
from ..errors import BackendError
from ..scenario import Scenario
from .simulation import MeasurementNoise, Plant, PlantConfig, world_scenario


def display_available() -> bool:
    """False on a Linux machine without X or Wayland display (PyBullet's GUI would hang there)."""
    return not sys.platform.startswith("linux") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def require_display() -> None:
    """PyBullet's GUI blocks forever without a display: refuse it with a clear error instead."""
    if not display_available():
        raise BackendError("the GUI (render_mode 'human') needs a display and DISPLAY is not set; "
                           "use render_mode 'rgb_array' on a headless machine")


class SimBackend:
    """The simulated plant driven at 400 us by feed-forward plus ``CascadedPD`` feedback.

    Args:
        scenario: the scenario the plant is built from.
        gains: feedback gains (default: ``control.default_gains`` at q0).
        q0: (6,) start joints rad (default: the path start with a level tray).
        gui, with_cups, noise, solver_iterations, cup_rotation, visual_shapes: ``PlantConfig`` options.
    """

    def __init__(self, scenario: Scenario, gains: CascadedPDGains | None = None, q0=None,
                 gui: bool = False, with_cups: bool = True, noise: MeasurementNoise | None = None,
                 solver_iterations: int = 50, cup_rotation: bool = False, visual_shapes: bool = True):
        if gui:
            require_display()
        config = PlantConfig(gui=gui, with_cups=with_cups, noise=noise, solver_iterations=solver_iterations,
                             cup_rotation=cup_rotation, visual_shapes=visual_shapes)
        self.plant = Plant(scenario, config, q0)
        self.dt_s = self.plant.dt_s
        self.n_cups = self.plant.cups.count
        if gains is None:
            gains = default_gains(scenario.robot_model(friction=False), self.plant.q0, self.dt_s)
        self.pd = CascadedPD(gains, self.dt_s)
        self._exact = noise is None
        self.saturated_steps = 0

    def set_world(self, known: Scenario, truth_seed: int | None = None, cup_mass_kg: float | None = None,
                  cup_truth: dict | None = None) -> None:
        """Simulate another world from the next ``reset`` on (``simulation.world_scenario``): the
        optional capability of ``protocols.Backend`` that domain randomization needs."""
        self.plant.set_world(world_scenario(known, truth_seed, cup_mass_kg, cup_truth))

    def reset(self, seed: int | None = None, q0=None) -> None:
        self.plant.reset(seed=seed, q0=q0)
        self.pd.reset()
        self.saturated_steps = 0

    def _measured(self) -> tuple[np.ndarray, np.ndarray]:
        plant = self.plant
        if self._exact:
            return plant._q, plant._qd
        return plant.measured_q(), plant._qd

    def track(self, q_ref, qd_ref, tau_ff) -> StepBlock:
        """k inner steps of tau_ff[i] + cascaded PD towards (q_ref[i], qd_ref[i]); arrays (k, 6)."""
        plant, law = self.plant, self.pd.block_law(q_ref, qd_ref, tau_ff)
        if law is not None and self._exact:  # the same law, its reference terms for the whole block at once
            return self._block(*plant.step_feedback(*law))
        k = len(q_ref)
        out_q, out_qd, out_tau = np.empty((k, 6)), np.empty((k, 6)), np.empty((k, 6))
        for i in range(k):
            q, qd = self._measured()
            plant.step(tau_ff[i] + self.pd.torque(q_ref[i], qd_ref[i], q, qd))
            out_q[i], out_qd[i], out_tau[i] = plant._q, plant._qd, plant.tau_applied_nm
        return self._block(out_q, out_qd, out_tau, None)

    def apply_torque(self, tau, n_steps: int) -> StepBlock:
        """Hold tau (6,) N m for n_steps inner steps, without feedback: the feedback block with
        zero gains, the torques ``Plant.step`` would apply step by step (a torque of -0.0 may
        reach PyBullet as +0.0)."""
        offset = np.broadcast_to(np.asarray(tau, float), (n_steps, 6))
        return self._block(*self.plant.step_feedback(offset, 0.0, 0.0))

    def _block(self, q, qd, tau, cut_steps: int | None) -> StepBlock:
        """The block, counting its steps with a saturated torque (``cut_steps``: the feedback
        block's own count; None: count them here)."""
        block = StepBlock(q, qd, tau, self.plant.tau_max_nm)
        self.saturated_steps += block.saturated_steps if cut_steps is None else cut_steps
        return block

    def state(self) -> BackendState:
        plant = self.plant
        q, qd = self._measured()
        pos, slip, fell = plant.cup_readouts()
        return BackendState(plant.t_s, q.copy(), qd.copy(), plant.tau_applied_nm.copy(), pos, slip, fell,
                            self.saturated_steps)

    def render(self, width: int = 480, height: int = 360) -> np.ndarray:
        return self.plant.render(width, height)

    def info(self) -> dict:
        return {"backend": "sim", "dt_s": self.dt_s, "steps": self.plant.steps}

    def close(self) -> None:
        self.plant.close()

    def __enter__(self) -> "SimBackend":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
