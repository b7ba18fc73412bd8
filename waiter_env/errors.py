"""Errors that reach the user as one line: they name the problem and the offending value."""


class WaiterError(Exception):
    """Base class of every error the CLI reports as a one-line message (exit code 2)."""


class ScenarioError(WaiterError, ValueError):
    """A scenario file or value is malformed: unknown key, wrong shape, bad number."""


class UnreachableError(WaiterError, ValueError):
    """A wrist-centre point lies outside the arm's workspace or its joint limits."""


class PlanFileError(WaiterError, ValueError):
    """A trajectory file is missing, incomplete or holds non-finite numbers."""


class BackendError(WaiterError, ValueError):
    """A backend name is unknown or its module cannot be loaded."""
