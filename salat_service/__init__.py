"""salat-service: a robot skill server for SALaT motion skills over Zenoh."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("salat-service")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+source"

__all__ = ["__version__"]
