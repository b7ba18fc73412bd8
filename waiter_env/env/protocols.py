"""The two small protocols through which WaiterEnv meets the outside: policies and backends.

``Policy``: anything with ``act(obs) -> action`` (waiter_env.env.policies, an SB3 model wrapper, ...).

``Backend``: what WaiterEnv and ``waiter run`` drive, block by block, on the plant's 400 us grid.
A backend is chosen by name and imported lazily (waiter_env never imports hil):

==========  =================================  ====================================
name        entry point                        what it drives
==========  =================================  ====================================
``"sim"``   ``waiter_env.plant.backend:SimBackend``  the PyBullet plant (waiter_env.plant.simulation)
``"hil"``   ``hil.backend:HilBackend``         emulated CiA 402 drives over CAN
==========  =================================  ====================================

Contract (every array in SI units, joints in URDF order):

- ``cls(scenario, **options)`` builds a backend. Options every backend accepts (and may ignore):
  ``gains`` (``waiter_env.control.CascadedPDGains`` or None for the defaults), ``q0`` (6,) rad,
  ``gui`` (bool), ``with_cups`` (bool), ``noise`` (``waiter_env.plant.simulation.MeasurementNoise`` or None),
  ``visual_shapes`` (bool: False when nothing will be drawn; WaiterEnv passes it when it has no render_mode).
- ``dt_s``: the inner loop period, 400 us. ``n_cups``: number of cups.
- ``reset(seed=None, q0=None)``: back to rest at q0 (default: the last q0) with the cups in their
  start positions; bit-exact for a backend that is deterministic.
- ``track(q_ref, qd_ref, tau_ff) -> StepBlock``: run ``k = len(q_ref)`` inner steps. At inner step
  i the joint controller applies ``tau_ff[i] + cascaded PD(q_ref[i], qd_ref[i], q, qd)``
  (``waiter_env.control.CascadedPD``), saturated at tau_max. Arrays (k, 6) on the 400 us grid:
  row i is the setpoint for the step that starts at ``t_s + i*dt_s``. A drive-based backend may
  send only every n-th row (its bus cycle) and let the drives interpolate between them.
- ``apply_torque(tau, n_steps) -> StepBlock``: hold the motor torques tau (6,) N m (saturated)
  for n_steps inner steps, no feedback (the env's "torque" action mode).
- ``state() -> BackendState``: the readouts at the end of the last block.
- ``render(width, height) -> ndarray | None``: an RGB image (height, width, 3) uint8, or None if
  the backend has no picture.
- ``info() -> dict``: backend-specific figures (bus load, missed cycles, ...), JSON-serialisable.
- ``close()``.
- Optional, for domain randomization (``EnvConfig.randomize``, ``reset(options={"world": ...})``):
  ``set_world(known, truth_seed=None, cup_mass_kg=None, cup_truth=None)`` simulates from the next
  ``reset`` on the scenario ``known`` (the episode's mu and cup positions) with the seeded random
  true robot, the cups' true mass and their hidden truth (``World.cup_truth``). "sim" has it;
  WaiterEnv refuses randomization on a backend without it.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..errors import BackendError

BACKENDS = {"sim": "waiter_env.plant.backend:SimBackend", "hil": "hil.backend:HilBackend"}


@runtime_checkable
class Policy(Protocol):
    """Maps an observation of WaiterEnv to an action of its action space."""

    def act(self, obs: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class StepBlock:
    """What happened during one block of k inner steps (row i: after inner step i).

    Attributes:
        q, qd: (k, 6) joint positions rad, velocities rad/s.
        tau_nm: (k, 6) motor torques applied (after saturation), N m.
        tau_max_nm: (6,) the limits they were cut at, N m.
    """

    q: np.ndarray
    qd: np.ndarray
    tau_nm: np.ndarray
    tau_max_nm: np.ndarray

    def __post_init__(self):
        if np.ndim(self.tau_max_nm) != 1:  # before, the fourth field was the (k, 6) saturated flags
            raise BackendError(f"StepBlock.tau_max_nm must be the (6,) torque limits N m, got shape "
                               f"{np.shape(self.tau_max_nm)}")

    @property
    def saturated(self) -> np.ndarray:
        """(k, 6) bool: the command was cut at tau_max (the applied torque is at its limit)."""
        return np.abs(self.tau_nm) >= self.tau_max_nm

    @property
    def saturated_steps(self) -> int:
        """The block's steps in which any joint's command was cut."""
        return int(np.count_nonzero(self.saturated.any(axis=1)))


@dataclass(frozen=True)
class BackendState:
    """Readouts at the end of the last block.

    Attributes:
        t_s: time since reset, s.
        q, qd: (6,) joint positions rad, velocities rad/s (as measured).
        tau_nm: (6,) the last applied motor torques, N m.
        cup_positions_E: (n_cups, 3) cup centres in the tray frame E, m.
        cup_slip_m: (n_cups,) each cup's slip since reset in the tray's plane (E's x-y), m.
        cup_fell: (n_cups,) bool, the cup left the tray.
        saturated_steps: inner steps since reset in which any joint saturated.
    """

    t_s: float
    q: np.ndarray
    qd: np.ndarray
    tau_nm: np.ndarray
    cup_positions_E: np.ndarray
    cup_slip_m: np.ndarray
    cup_fell: np.ndarray
    saturated_steps: int


@runtime_checkable
class Backend(Protocol):
    """A 400 us joint-level executor: the simulated plant or the CAN drives (module docstring)."""

    dt_s: float
    n_cups: int

    def reset(self, seed: int | None = None, q0: np.ndarray | None = None) -> None: ...

    def track(self, q_ref: np.ndarray, qd_ref: np.ndarray, tau_ff: np.ndarray) -> StepBlock: ...

    def apply_torque(self, tau: np.ndarray, n_steps: int) -> StepBlock: ...

    def state(self) -> BackendState: ...

    def render(self, width: int = 480, height: int = 360) -> np.ndarray | None: ...

    def info(self) -> dict: ...

    def close(self) -> None: ...


def import_optional(name: str):
    """The module ``name``, or None if it (or its package) is not installed; an import error
    inside a module that exists still raises."""
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name is None or not (name == exc.name or name.startswith(exc.name + ".")):
            raise
        return None


def require_extra(extra: str, modules: tuple[str, ...], what: str = "this") -> list:
    """The ``modules`` of the optional dependency group ``extra``, imported. If one of them (or a
    module it needs) is not installed: a ``MissingExtraError`` whose one line names the extra and
    how to install it, ``pip install "waiter[EXTRA]"``."""
    from ..errors import MissingExtraError

    found = []
    for name in modules:
        try:
            found.append(importlib.import_module(name))
        except ModuleNotFoundError as exc:
            missing = exc.name or name
            raise MissingExtraError(f"{what} needs the optional dependencies [{extra}] ({', '.join(modules)}); "
                                    f"{missing} is not installed: pip install \"waiter[{extra}]\"") from None
    return found


def backend_class(name: str) -> type:
    """The backend class registered as ``name`` (lazy import; unknown names are a WaiterError)."""
    if name not in BACKENDS:
        raise BackendError(f"unknown backend {name!r} (known: {', '.join(BACKENDS)})")
    module_name, _, attr = BACKENDS[name].partition(":")
    module = import_optional(module_name)
    if module is None:
        raise BackendError(f"backend {name!r} is not available: no module {module_name}")
    try:
        return getattr(module, attr)
    except AttributeError:
        raise BackendError(f"backend {name!r} is not available: {module_name} has no {attr}") from None


def make_backend(name: str, scenario, **options: Any) -> Backend:
    """Build the backend ``name`` for ``scenario`` with the options of the module docstring."""
    return backend_class(name)(scenario, **options)
