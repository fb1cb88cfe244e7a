"""sbw-can: the service shell around the steer-by-wire diagnostic core."""

__version__ = "0.1.0"
