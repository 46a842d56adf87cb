"""The stage cache: whether a cached stage is whole, and copies that leave no half-written file."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

from ..io.atomic import atomic_path

__all__ = ["cache_ok", "copy_atomic", "copy_tree_atomic"]

log = logging.getLogger(__name__)


def cache_ok(name: str, workdir: Path) -> bool:
    """Whether a stage's cached artefacts can be reused.

    Parameters
    ----------
    name : str
        The stage's name (for the warning).
    workdir : Path
        Its cache folder ``OUTPUT/.cache/STAGE-HASH``.

    Returns
    -------
    bool
        True when its done.json is there and every artefact it records has its size and hash; a missing or
        changed one gives a warning and False (the stage runs again).
    """
    from ..io.guard import verify_folder

    done = workdir / "done.json"
    if not done.is_file():
        return False
    try:
        files = json.loads(done.read_text()).get("files")
    except (OSError, ValueError, AttributeError):
        files, why = None, "its done.json cannot be read"
    else:
        why = "it records no artefact hashes" if files is None else verify_folder(workdir, files)
    if why is None:
        return True
    log.warning("the cache of [%s] (%s) cannot be reused: %s; the stage runs again", name, workdir, why)
    return False


# ----------------------------------------------------------------------------------------------
# running
# ----------------------------------------------------------------------------------------------
def copy_atomic(src: Path, dst: Path):
    """Copy a file so that ``dst`` is either the old file or the whole new one.

    Parameters
    ----------
    src : Path
        The file copied.
    dst : Path
        Where it goes (replaced when the copy is complete).
    """
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def copy_tree_atomic(src: Path, dst: Path):
    """Copy a folder so that ``dst`` is either the old folder or the whole new one.

    Parameters
    ----------
    src : Path
        The folder copied.
    dst : Path
        Where it goes (replaced when the copy is complete).
    """
    from ..io.atomic import atomic_dir

    with atomic_dir(dst) as tmp:
        shutil.copytree(src, tmp, dirs_exist_ok=True)
