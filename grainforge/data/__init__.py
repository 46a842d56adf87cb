"""Small sample data bundled with grainforge (see ``SNOW-LICENSE.md`` beside this file)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["snow_path", "snow"]

SNOW_SHA256 = "5c3ebd9b0435d19621cc7dc07f85382b1acee14f25f571873ba0146d4086a3c9"


def snow_path() -> Path:
    """Path of the bundled snow scan (100^3 uint16 TIFF, axes z, y, x).

    Returns
    -------
    Path
    """
    return Path(str(resources.files(__name__).joinpath("snow.tif")))


def snow(*, spacing=1.0):
    """The bundled X-ray micro-CT scan of snow: about 300 rounded ice grains.

    From the ``spam`` package's data (GPL-3.0-or-later, credit to the spam authors). The scan records
    no voxel size, so ``spacing`` is the caller's (1.0 by default, in the caller's unit).

    Parameters
    ----------
    spacing : float or sequence of 3 float
        The voxel size to record.

    Returns
    -------
    grainforge.io.Image
        Grey values, shape (100, 100, 100), dtype uint16.
    """
    from ..io import read_image

    return read_image(snow_path(), spacing=spacing, ndim=3)
