"""Errors of the identification: one line that names the problem and the value."""
from waiter_env.errors import WaiterError


class IdentificationError(WaiterError, ValueError):
    """Data or settings that would give a wrong or meaningless fit: rank-deficient, too short,
    non-finite, or an excitation that cannot be made feasible."""
