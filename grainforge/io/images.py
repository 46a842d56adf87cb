"""Images in and out: an array (z, y, x) or (y, x) with its spacing per axis, read from
a multi-page TIFF, a folder of TIFF slices, ``.npy`` or ``.raw``.

Every check names the file and what was expected, and runs before any work is done on the data.
"""

from __future__ import annotations

import logging
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import InputError
from .atomic import atomic_path

__all__ = ["Image", "is_binary", "check_spacing", "check_image", "read_image", "write_tiff"]

log = logging.getLogger(__name__)

TIFF_SUFFIXES = (".tif", ".tiff")


@dataclass(frozen=True, repr=False, eq=False)
class Image:
    """An image with its voxel spacing.

    Attributes
    ----------
    data : ndarray, shape (z, y, x) or (y, x)
        Grey or binary values.
    spacing : tuple of float
        Physical size of one voxel along each axis, in the order of ``data``'s axes.
    source : str or None
        Where the image was read from, used in messages.
    """

    data: np.ndarray
    spacing: tuple[float, ...]
    source: str | None = None

    @property
    def ndim(self) -> int:
        return self.data.ndim

    @property
    def shape(self) -> tuple[int, ...]:
        return self.data.shape

    @property
    def is_binary(self) -> bool:
        """True for a boolean image or one whose only values are 0 and 1."""
        return is_binary(self.data)

    @property
    def voxel_volume(self) -> float:
        return float(np.prod(self.spacing))

    def __repr__(self) -> str:
        src = f", source={Path(self.source).name!r}" if self.source else ""
        return f"Image(shape={self.shape}, dtype={self.data.dtype}, spacing={self.spacing}{src})"


def is_binary(data: np.ndarray) -> bool:
    """True for a boolean array or a numeric one holding only the values 0 and 1.

    Parameters
    ----------
    data : ndarray
        The image.

    Returns
    -------
    bool
    """
    if data.dtype == bool:
        return True
    if data.size == 0:
        return False
    lo, hi = data.min(), data.max()
    if lo < 0 or hi > 1:
        return False
    return bool(np.all((data == 0) | (data == 1)))


def check_spacing(spacing, ndim: int, *, name: str = "spacing") -> tuple[float, ...]:
    """Return ``spacing`` as a tuple of ``ndim`` positive finite floats, or raise `InputError`.

    A scalar is repeated along every axis.

    Parameters
    ----------
    spacing : float or sequence of float
        Voxel size per axis (z, y, x).
    ndim : int
        The image's dimension, 2 or 3.
    name : str
        For messages.

    Returns
    -------
    tuple of float
    """
    if spacing is None:
        return (1.0,) * ndim
    try:
        values = np.atleast_1d(np.asarray(spacing, dtype=float)).ravel()
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be numbers, got {spacing!r}") from exc
    if values.size == 1:
        values = np.repeat(values, ndim)
    if values.size != ndim:
        raise InputError(f"{name} needs 1 or {ndim} values for a {ndim}D image, got {values.size}: {spacing!r}")
    bad = [float(v) for v in values if not (math.isfinite(v) and v > 0)]
    if bad:
        raise InputError(f"{name} must be finite and positive along every axis, got {tuple(values.tolist())}")
    lo, hi = SPACING_RANGE
    if any(not lo <= v <= hi for v in values):
        raise InputError(
            f"{name} = {tuple(values.tolist())} lies outside {lo:g} to {hi:g}: a grain's volume and inertia "
            f"(spacing^3 to spacing^5) would overflow or vanish; give the voxel size in a unit near it "
            f"(micrometres or millimetres, say, and [settle] unit for the metres)"
        )
    return tuple(float(v) for v in values)


#: voxel sizes ``check_spacing`` accepts, in any length unit
SPACING_RANGE = (1e-9, 1e9)


def check_image(data, *, source: str | None = None, ndim: int | None = None) -> np.ndarray:
    """Validate an image array and return it as a numpy array.

    Checks: 2 or 3 dimensions (or exactly ``ndim``), a numeric or boolean dtype, at least 2 voxels
    along every axis, and no NaN or infinite value.

    Parameters
    ----------
    data : array-like
        The image.
    source : str, optional
        The image's name, for messages.
    ndim : int, optional
        The image's dimension, 2 or 3.

    Returns
    -------
    ndarray
    """
    where = f"{source}: " if source else ""
    arr = np.asarray(data)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise InputError(f"{where}image must be numeric or boolean, got dtype {arr.dtype}")
    if np.iscomplexobj(arr):
        raise InputError(f"{where}image must be real, got dtype {arr.dtype}")
    if ndim is not None and arr.ndim != ndim:
        extra = " (a TIFF with one page reads as 2D)" if ndim == 3 and arr.ndim == 2 else ""
        raise InputError(f"{where}expected a {ndim}D image, got {arr.ndim}D with shape {arr.shape}{extra}")
    if arr.ndim not in (2, 3):
        raise InputError(f"{where}image must be 2D or 3D, got {arr.ndim}D with shape {arr.shape}")
    if min(arr.shape) < 2:
        raise InputError(f"{where}image needs at least 2 voxels along every axis, got shape {arr.shape}")
    if np.issubdtype(arr.dtype, np.floating):
        n_bad = int(np.count_nonzero(~np.isfinite(arr)))
        if n_bad:
            raise InputError(f"{where}image holds {n_bad} NaN or infinite values")
    return arr


def _natural_key(path: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def _read_tiff(path: Path, rgb: str = "error") -> np.ndarray:
    import tifffile

    try:
        with tifffile.TiffFile(path) as tf:
            photometric = tf.pages[0].photometric if len(tf.pages) else None
            data = tf.asarray()
    except Exception as exc:
        raise InputError(f"{path}: cannot be read as a TIFF ({type(exc).__name__}: {exc})") from exc
    if photometric is not None and photometric.name == "RGB" and data.shape[-1] in (3, 4):
        if rgb != "luminance":
            raise InputError(
                f"{path}: an RGB image (shape {data.shape}, the colour channels last), not a grey scan: "
                f"export the grey values from your reconstruction, or set [input] rgb = 'luminance' "
                f"to convert it (0.2125 R + 0.7154 G + 0.0721 B)"
            )
        data = data[..., :3].astype(np.float64) @ np.array([0.2125, 0.7154, 0.0721])
    return data


def _check_numbering(folder: Path, files: list) -> None:
    """Raise `InputError` when the slices' numbers (the last number in each name) skip some: a missing
    slice would shift every grain above it."""
    nums = []
    for f in files:
        found = re.findall(r"\d+", f.stem)
        if not found:
            return
        nums.append(int(found[-1]))
    if len(nums) < 3 or len(set(nums)) != len(nums):
        return
    steps = np.diff(nums)
    step = int(np.min(steps))
    if step < 1 or np.all(steps == step):
        return
    have = set(nums)
    missing = [n for n in range(nums[0], nums[-1] + 1, step) if n not in have]
    shown = ", ".join(map(str, missing[:8])) + (" ..." if len(missing) > 8 else "")
    raise InputError(
        f"{folder}: {len(missing)} slice(s) missing from the numbering {nums[0]} to {nums[-1]} (number(s) "
        f"{shown}): the stack would close the gap and shift every grain above it. Restore the missing "
        f"slices, or renumber the files if the gap is meant"
    )


def _byteswap_hint(path: Path, data: np.ndarray, byte_order: str) -> None:
    """Raise `InputError` when a multi-byte ``.raw`` read with ``byte_order`` looks byte-swapped: its grey
    values jump between neighbouring voxels far more than those of the other byte order."""
    if data.dtype.itemsize < 2 or data.dtype.kind not in "uif":
        return
    flat = data.reshape(-1)[: 1 << 21]
    sample = flat.reshape(-1, data.shape[-1]) if flat.size % data.shape[-1] == 0 else flat[None, :]

    def roughness(a):
        a = np.asarray(a, np.float64)
        a = a[np.isfinite(a).all(axis=1)] if a.ndim == 2 else a
        spread = float(np.std(a)) if a.size else 0.0
        return float(np.mean(np.abs(np.diff(a, axis=-1)))) / spread if spread > 0 else np.inf

    with np.errstate(all="ignore"):
        own, other = roughness(sample), roughness(sample.byteswap())
    if other < 0.3 * own:
        flip = "big" if byte_order in ("little", "<", "native", "=") else "little"
        raise InputError(
            f"{path}: read as {byte_order}-endian the grey values look like noise (neighbouring voxels differ "
            f"by {own:.2f} of their spread, {other:.2f} with the other byte order): the file looks "
            f"byte-swapped. Give [input] byte_order = {flip!r} (the scanner's export says which)"
        )


def _read_slices(folder: Path) -> np.ndarray:
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in TIFF_SUFFIXES), key=_natural_key)
    if not files:
        raise InputError(f"{folder}: folder holds no TIFF slices (*.tif, *.tiff)")
    _check_numbering(folder, files)
    first = _read_tiff(files[0])
    if first.ndim != 2:
        raise InputError(f"{files[0]}: a slice must be 2D, got shape {first.shape}")
    stack = np.empty((len(files),) + first.shape, dtype=first.dtype)
    stack[0] = first
    for i, f in enumerate(files[1:], start=1):
        sl = _read_tiff(f)
        if sl.shape != first.shape or sl.dtype != first.dtype:
            raise InputError(
                f"{f}: slice has shape {sl.shape} and dtype {sl.dtype}, "
                f"the first slice {files[0].name} has {first.shape} and {first.dtype}"
            )
        stack[i] = sl
    return stack


def _read_raw(path: Path, shape, dtype, byte_order: str, offset: int) -> np.ndarray:
    if shape is None or dtype is None:
        raise InputError(f"{path}: a .raw file needs shape= and dtype= (and byte_order=) to be read")
    try:
        dt = np.dtype(dtype)
    except TypeError as exc:
        raise InputError(f"{path}: unknown dtype {dtype!r}") from exc
    orders = {"little": "<", "<": "<", "big": ">", ">": ">", "native": "="}
    if byte_order not in orders:
        raise InputError(f"{path}: byte_order must be one of {sorted(orders)}, got {byte_order!r}")
    dt = dt.newbyteorder(orders[byte_order])
    if not (
        isinstance(shape, (list, tuple))
        and len(shape) in (2, 3)
        and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0 for v in shape)
    ):
        raise InputError(f"{path}: shape must be 2 or 3 positive integers (z, y, x), got {shape!r}")
    if not (isinstance(offset, (int, np.integer)) and offset >= 0):
        raise InputError(f"{path}: offset must be a whole number of bytes, at least 0, got {offset!r}")
    shape = tuple(int(s) for s in shape)
    expected = int(np.prod(shape)) * dt.itemsize
    actual = path.stat().st_size - int(offset)
    if actual != expected:
        raise InputError(
            f"{path}: file holds {actual} bytes after an offset of {offset}, but shape {shape} "
            f"of {dt.name} needs {expected}"
        )
    data = np.fromfile(path, dtype=dt, offset=int(offset)).reshape(shape)
    data = data.astype(data.dtype.newbyteorder("="), copy=False)
    _byteswap_hint(path, data, byte_order)
    return data


def read_image(
    path: str | os.PathLike,
    *,
    spacing: float | Sequence[float] | None = None,
    ndim: int | None = None,
    shape: Sequence[int] | None = None,
    dtype=None,
    byte_order: str = "little",
    offset: int = 0,
    rgb: str = "error",
) -> Image:
    """Read a 2D or 3D image and carry its spacing with it.

    Parameters
    ----------
    path : path-like
        A multi-page TIFF (``.tif``/``.tiff``), a folder of 2D TIFF slices (sorted by name, numbers
        in natural order), a ``.npy`` file, or a ``.raw`` file of bare voxels in C order.
    spacing : float or sequence of float, optional
        Physical voxel size per axis (z, y, x) or (y, x); a scalar for isotropic voxels.
        Defaults to 1.0 along every axis.
    ndim : {2, 3}, optional
        Dimension the caller expects; another one is an error.
    shape, dtype, byte_order, offset
        Layout of a ``.raw`` file: ``shape`` in (z, y, x) order, a numpy ``dtype``,
        ``byte_order`` ``"little"`` or ``"big"``, and a header ``offset`` in bytes.
    rgb : {"error", "luminance"}
        An RGB TIFF is an error (a colour image is not a scan), or converted to its luminance.

    Returns
    -------
    Image

    Raises
    ------
    InputError
        The file is missing or unreadable, its size or dimension is wrong, it holds NaN,
        or the spacing is not finite and positive.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    suffix = path.suffix.lower()
    if rgb not in ("error", "luminance"):
        raise InputError(f"rgb must be 'error' or 'luminance', got {rgb!r}")
    if path.is_dir():
        data = _read_slices(path)
    elif suffix in TIFF_SUFFIXES:
        data = _read_tiff(path, rgb)
    elif suffix == ".npy":
        try:
            data = np.load(path, allow_pickle=False)
        except Exception as exc:
            raise InputError(f"{path}: cannot be read as .npy ({type(exc).__name__}: {exc})") from exc
    elif suffix == ".raw":
        data = _read_raw(path, shape, dtype, byte_order, offset)
    else:
        raise InputError(f"{path}: unknown image format {suffix!r}; expected .tif, .tiff, .npy, .raw or a folder")
    data = check_image(data, source=str(path), ndim=ndim)
    sp = check_spacing(spacing, data.ndim, name=f"{path}: spacing")
    log.debug("read %s: shape %s, dtype %s, spacing %s", path, data.shape, data.dtype, sp)
    return Image(data=data, spacing=sp, source=str(path))


def write_tiff(path: str | os.PathLike, data: np.ndarray, *, spacing: Sequence[float] | None = None) -> Path:
    """Write a 2D or 3D array as an ImageJ-compatible TIFF, atomically.

    Labels up to 65535 are written as uint16 (ImageJ and Fiji open them); larger ones as uint32.
    ``spacing`` (z, y, x) goes into the resolution tags and ImageJ's ``spacing`` field.

    Parameters
    ----------
    path : path-like
        Where the file is written (the old one stays whole until the new one is complete).
    data : ndarray
        The image, (z, y, x) or (y, x).
    spacing : sequence of float, optional
        Voxel size per axis (z, y, x).

    Returns
    -------
    Path
    """
    import tifffile

    data = np.asarray(data)
    if data.dtype == bool:
        data = data.astype(np.uint8)
    elif np.issubdtype(data.dtype, np.integer) and data.dtype.itemsize > 2:
        if data.size and 0 <= data.min() and data.max() <= np.iinfo(np.uint16).max:
            data = data.astype(np.uint16)
        else:
            data = data.astype(np.uint32)
    imagej = data.dtype in (np.uint8, np.uint16, np.float32)
    kwargs: dict = {}
    if spacing is not None:
        sp = check_spacing(spacing, data.ndim)
        kwargs["resolution"] = (1.0 / sp[-1], 1.0 / sp[-2])
        if imagej:
            kwargs["metadata"] = {"axes": "ZYX" if data.ndim == 3 else "YX"}
            if data.ndim == 3:
                kwargs["metadata"]["spacing"] = sp[0]
    elif imagej:
        kwargs["metadata"] = {"axes": "ZYX" if data.ndim == 3 else "YX"}
    with atomic_path(path) as tmp:
        tifffile.imwrite(tmp, data, imagej=imagej, **kwargs)
    return Path(path)
