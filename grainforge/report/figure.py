"""What every figure of the report shares: matplotlib without a display, and a PNG written atomically."""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import require
from ..io.atomic import atomic_path

__all__ = ["pyplot", "save_png"]


def pyplot():
    """matplotlib's pyplot on the Agg backend (no display needed).

    Returns
    -------
    module
        ``matplotlib.pyplot``; a `MissingDependencyError` naming the extra to install when matplotlib is missing.
    """
    require("matplotlib", "render")
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def save_png(fig, path: str | os.PathLike, dpi: int) -> Path:
    """Write ``fig`` as a PNG at ``path`` (the old file stays whole until the new one is complete) and close it.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure.
    path : path-like
        Where it goes.
    dpi : int
        Its resolution.

    Returns
    -------
    Path
        ``path``.
    """
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return Path(path)
