"""Errors that reach the user as one line: they name the problem and the offending value."""


class WaiterError(Exception):
    """Base class of every error the CLI reports as a one-line message, exiting with ``exit_code``
    (2, bad input, unless a subclass says 1, a failed check)."""

    exit_code = 2


class ScenarioError(WaiterError, ValueError):
    """A scenario file or value is malformed: unknown key, wrong shape, bad number."""


class UrdfError(ScenarioError):
    """The scenario's robot.urdf is not a usable URDF: unreadable, not XML, or missing a part."""


class OutputPathError(WaiterError):
    """An output file cannot be written where asked: its folder is a file, or is not writable."""


class UnreachableError(WaiterError, ValueError):
    """A wrist-centre point lies outside the arm's workspace or its joint limits."""


class PlanFileError(WaiterError, ValueError):
    """A trajectory file is missing, incomplete or holds non-finite numbers."""


class BackendError(WaiterError, ValueError):
    """A backend name is unknown or its module cannot be loaded."""


class MissingExtraError(WaiterError, ImportError):
    """A feature needs optional dependencies (an extra, ``pip install "waiter[NAME]"``) that are not
    installed."""
