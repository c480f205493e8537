"""Errors jaxdea raises. Each names the offending value and what is allowed."""


class JaxdeaError(Exception):
    """Base class of jaxdea's errors."""


class ParameterError(JaxdeaError, ValueError):
    """A physical parameter outside its allowed range (e.g. a negative mass)."""


class SimulationError(JaxdeaError, RuntimeError):
    """The ODE solver failed (ran out of steps, diverged, produced NaN)."""


class StaticsError(JaxdeaError, ValueError):
    """An equilibrium that does not exist or could not be found."""


class RecordError(JaxdeaError, ValueError):
    """A malformed experiment record or parameter file."""


class OverwriteError(JaxdeaError, FileExistsError):
    """Refusing to overwrite an existing file without being asked to."""


class OutputError(JaxdeaError, OSError):
    """An output that cannot be written: its folder is missing or not writable, it is a
    folder, or two outputs of one run share a name."""


class FitError(JaxdeaError, RuntimeError):
    """A fit that cannot start (its start's residuals are not finite on some record) or
    that ends where a parameter the records leave unbounded has overflowed to infinity."""


class ControlError(ParameterError):
    """A target or a controller setting that cannot work (e.g. an unreachable radius)."""


class HeartError(ParameterError):
    """A circulation or an actuation that cannot work (e.g. a pulse longer than a beat)."""


class UnitError(JaxdeaError, ValueError):
    """A value with a missing, unknown or wrong-dimension unit."""
