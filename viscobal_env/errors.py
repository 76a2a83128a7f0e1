"""Exception types raised by viscobal; each subclasses the built-in a caller would expect."""


class ConfigError(ValueError):
    """A parameter is outside its valid range, has the wrong type, or is unknown."""


class DimensionError(ValueError):
    """An array argument has the wrong shape."""


class SimulationDiverged(RuntimeError):
    """The simulator was stepped after it had reported a diverged step (call ``reset``)."""
