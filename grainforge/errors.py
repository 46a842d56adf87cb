"""Exceptions raised by grainforge, and the one place that says how a missing extra is reported."""

from __future__ import annotations

import importlib

__all__ = [
    "GrainforgeError",
    "InputError",
    "DiskFullError",
    "SceneError",
    "EngineError",
    "MissingDependencyError",
    "require",
]


class GrainforgeError(Exception):
    """Base class of every error grainforge raises on purpose."""


class InputError(GrainforgeError, ValueError):
    """Bad input: a file, an array, a spacing or a parameter that cannot be used as given."""


class DiskFullError(InputError):
    """A write that ran out of disk space (the message names the file and the space left)."""


class SceneError(GrainforgeError, ValueError):
    """A scene file that cannot be planned: unknown stage, key or output, wrong type."""


class EngineError(GrainforgeError, RuntimeError):
    """A DEM engine that is missing, crashed, or wrote no usable output."""


class MissingDependencyError(GrainforgeError, ImportError):
    """An optional dependency is not installed."""


def require(module: str, extra: str):
    """Import an optional dependency, or raise an error that names the extra to install.

    Parameters
    ----------
    module : str
        Import name, for example ``"pyvista"``.
    extra : str
        The grainforge extra that provides it, for example ``"render"``.

    Returns
    -------
    module
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise MissingDependencyError(
            f"{module} is needed for this step but is not installed; install it with: pip install 'grainforge[{extra}]'"
        ) from exc
