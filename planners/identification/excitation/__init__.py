"""The excitation trajectories of identification (paper Sect. 2.1): finite Fourier series whose
regressor's condition number is minimized under the joint, workspace and rest constraints.

Modules: ``config`` (``ExcitationConfig``), ``optimize`` (the optimization, ``ExcitationResult``),
``store`` (the stored results, found by the key of their inputs). The names below load on first use.
"""
from waiter_env.lazy import exports_of, lazy_exports

_EXPORTS = exports_of({
    ".config": ("ExcitationConfig",),
    ".optimize": ("ExcitationResult", "optimize_excitation", "seeded_start"),
    "..constraints": ("ExcitationLimits", "ExcitationConstraints", "check_excitation"),
    "..conditioning": ("ConditionObjective",),
    ".store": ("excitation_for", "save_stored", "find_stored", "read_stored"),
})
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
