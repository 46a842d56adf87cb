"""The input stage: the scan read from its file (or the bundled one), its region found."""

from __future__ import annotations

import hashlib
from pathlib import Path

from ...errors import SceneError
from ..table import BUNDLED, Context, Param, Stage, between, scene_path

__all__ = ["resolve_input", "file_digest", "read_input", "INPUT_STAGE"]


def resolve_input(params: dict, ctx: Context) -> Path:
    """The scan's path.

    Parameters
    ----------
    params : dict
        The [input] parameters (``path``: a file or folder, or 'grainforge:snow').
    ctx : Context
        The scene's folder (a relative path is relative to it).

    Returns
    -------
    Path
        The file or folder read.
    """
    p = params["path"]
    if p in BUNDLED:
        from ... import data

        return data.snow_path()
    return scene_path(p, ctx)


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes, or of every file in a folder (with their relative names).

    Parameters
    ----------
    path : Path
        A file or a folder.

    Returns
    -------
    str
        The hex digest (the input stage's cache key hashes the scan's contents, not its name).
    """
    h = hashlib.sha256()
    files = sorted(path.rglob("*")) if path.is_dir() else [path]
    for f in files:
        if f.is_file():
            h.update(f.name.encode())
            with open(f, "rb") as fh:
                for chunk in iter(lambda: fh.read(1 << 20), b""):
                    h.update(chunk)
    return h.hexdigest()


def read_input(params: dict, ctx: Context):
    """Read the scan as the [input] parameters say.

    Parameters
    ----------
    params : dict
        The [input] parameters (path, spacing, ndim, and a .raw file's shape, dtype, byte order, offset; rgb).
    ctx : Context
        The scene's folder.

    Returns
    -------
    Image
        The scan's grey values and spacing (`grainforge.io.images.read_image`).
    """
    from ...io.images import read_image

    raw = {k: params[k] for k in ("shape", "dtype", "byte_order", "offset", "rgb") if params.get(k) is not None}
    return read_image(resolve_input(params, ctx), spacing=params["spacing"], ndim=params["ndim"], **raw)


def _run_input(params, inputs, workdir, ctx):
    img = read_input(params, ctx)
    return {
        "input": {
            "shape": list(img.shape),
            "dtype": str(img.data.dtype),
            "spacing": list(img.spacing),
            "binary": img.is_binary,
        }
    }, img


def _load_input(workdir, params, ctx):
    return read_input(params, ctx)  # the cache keeps only the content hash, not a copy of the scan


def _check_input(params, outputs, needed, where) -> None:
    if params["input"]["path"] is None:
        raise SceneError(f"{where}[input] path is required (a file, a folder, or 'grainforge:snow')")


INPUT_STAGE = Stage(
    "input",
    (),
    {
        "path": Param(
            None, (str,), "image file or folder, relative to the scene; 'grainforge:snow' for the bundled scan"
        ),
        "spacing": Param(1.0, (int, float, list), "voxel size per axis (z, y, x), or one number"),
        "ndim": Param(None, (int,), "expected dimension, 2 or 3", check=between(2, 3, whole=True)),
        "shape": Param(None, (list,), ".raw only: shape (z, y, x)"),
        "dtype": Param(None, (str,), ".raw only: numpy dtype, e.g. 'uint16'"),
        "byte_order": Param("little", (str,), ".raw only: 'little' or 'big'"),
        "offset": Param(0, (int,), ".raw only: header bytes to skip", check=between(0, None, whole=True)),
        "rgb": Param("error", (str,), "an RGB TIFF: 'error', or 'luminance' to convert it to grey"),
        "region": Param(
            "auto",
            (str, dict),
            "the part of the image that is sample: 'auto' (a blank frame or "
            "a cylindrical field of view found from the image), 'all', a mask file, "
            "{box = [[lo, hi], ...]} or {cylinder = {centre = [y, x], radius = r}} (voxels)",
        ),
    },
    _run_input,
    _load_input,
    check=_check_input,
)
