"""Atomic file output: write to a temporary name in the target folder, then rename into place."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_path", "atomic_dir", "write_text", "write_json", "write_csv", "disk_full"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def disk_full(exc: BaseException, path: str | os.PathLike):
    """A `grainforge.errors.DiskFullError` naming ``path`` and the space left when ``exc`` is a write that
    ran out of disk space (ENOSPC or EDQUOT, or numpy's "N requested and M written"), else None.

    Parameters
    ----------
    exc : BaseException
        The error a write raised.
    path : path-like
        What was being written.

    Returns
    -------
    DiskFullError or None
    """
    import errno
    import shutil

    from ..errors import DiskFullError

    if not isinstance(exc, OSError):
        return None
    short = "requested and" in str(exc) and "written" in str(exc)
    if exc.errno not in (errno.ENOSPC, errno.EDQUOT) and not short:
        return None
    path = Path(path)
    folder = next((p for p in (path, *path.parents) if p.exists()), Path("/"))
    try:
        free = f"{shutil.disk_usage(folder).free / 1e6:.1f} MB left"
    except OSError:
        free = "no space left"
    return DiskFullError(
        f"{path}: the disk is full ({free} on the file system of {folder}): free some space there or give "
        f"an output folder on another disk, then run again (what was complete is kept)"
    )


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it to ``path`` when the block succeeds.

    On an exception the temporary file is removed and ``path`` is left as it was.
    The temporary name keeps the suffix of ``path`` so that writers that pick a format
    from the suffix (tifffile, numpy, trimesh) still do.

    Parameters
    ----------
    path : path-like
        The file written (replaced only when the block succeeds).

    Yields
    ------
    Path
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual mode
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        full = disk_full(exc, path)
        if full is not None:
            raise full from exc
        raise


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (UTF-8).

    Parameters
    ----------
    path : path-like
        Where the file is written (the old one stays whole until the new one is complete).
    text : str
        The log's text.

    Returns
    -------
    Path
    """
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_csv(path: str | os.PathLike, columns: dict) -> Path:
    """Write equal-length columns as a CSV file (a header of their names, numbers to 6 significant digits).

    Parameters
    ----------
    path : path-like
        Where the file is written (the old one stays whole until the new one is complete).
    columns : dict of str to sequence of numbers
        Column name -> values, all of one length.

    Returns
    -------
    Path
    """
    import numpy as np

    names = list(columns)
    values = [np.asarray(columns[k]) for k in names]
    n = {len(v) for v in values}
    if len(n) > 1:
        raise ValueError(f"columns of different lengths: {dict(zip(names, map(len, values)))}")
    lines = [",".join(names)] + [",".join(f"{v[i]:.6g}" for v in values) for i in range(n.pop() if n else 0)]
    return write_text(path, "\n".join(lines) + "\n")


def _default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write {type(obj).__name__} to JSON")


def _finite(obj):
    """Replace NaN and infinities (not valid JSON) by None, recursively."""
    import math

    import numpy as np

    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite(obj.tolist())
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def write_json(path: str | os.PathLike, obj) -> Path:
    """Write ``obj`` as indented JSON to ``path`` atomically.

    numpy scalars and arrays are converted; NaN and infinities become ``null``.

    Parameters
    ----------
    path : path-like
        Where the file is written (the old one stays whole until the new one is complete).
    obj : object
        What is written (numbers, strings, lists and dicts of them).

    Returns
    -------
    Path
    """
    text = json.dumps(_finite(obj), indent=2, sort_keys=True, default=_default, allow_nan=False)
    return write_text(path, text + "\n")


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; it replaces ``path`` (a folder) when the block succeeds.

    Parameters
    ----------
    path : path-like
        The folder written (replaced only when the block succeeds).

    Yields
    ------
    Path
    """
    import shutil

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        full = disk_full(exc, path)
        if full is not None:
            raise full from exc
        raise
