"""What a stage and a scene parameter are (`Stage`, `Param`, `Context`) and the range checks a parameter carries."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

__all__ = [
    "Param",
    "Stage",
    "Context",
    "BUNDLED",
    "NUM",
    "between",
    "POSITIVE",
    "NONNEGATIVE",
    "COUNT",
    "SHARE",
    "scene_path",
]

BUNDLED = {"grainforge:snow": "snow"}


# ----------------------------------------------------------------------------------------------
# stage definitions
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Param:
    """One scene key: its default, the types it takes, what it means, and its range check (or None)."""

    default: Any
    types: tuple[type, ...]
    doc: str
    check: Callable | None = None  # value -> None when inside the range, else what it must be


@dataclass(frozen=True)
class Stage:
    """One stage: what it reads, its parameters, how to run it and how to load what it made."""

    name: str
    needs: tuple[str, ...]
    params: dict[str, Param]
    run: Callable  # (params, inputs: {stage: artefact}, workdir, ctx) -> (metrics, artefact)
    load: Callable | None  # (workdir, params, ctx) -> artefact, for a cached stage another one reads
    version: str = "1"  # bump when the stage's results change: the cache key includes it
    files: dict[str, str] = field(default_factory=dict)  # output name -> file name in workdir
    optional: dict[str, str] = field(default_factory=dict)  # output name -> extra stage it needs
    needs_from: Callable | None = None  # (scene params) -> extra stages chosen by parameters
    folders: tuple[str, ...] = ()  # outputs that are folders
    # (params of every stage, outputs, stages needed, message prefix) -> None: the checks across keys, made
    # when the scene is read; it may resolve its own table's words ('auto' formats, a unit of another stage)
    check: Callable | None = None


@dataclass(frozen=True)
class Context:
    scene_dir: Path
    progress: bool = False
    params: dict = field(default_factory=dict)  # every stage's parameters (the container of 'auto' reads them)


NUM = (int, float)


def scene_path(p: str, ctx: Context) -> Path:
    """A path written in a scene file.

    Parameters
    ----------
    p : str
        The path as written.
    ctx : Context
        The scene's folder.

    Returns
    -------
    Path
        ``p`` itself when absolute, else relative to the scene's folder.
    """
    path = Path(p)
    return path if path.is_absolute() else (ctx.scene_dir / path)


def between(lo, hi, *, lo_open=False, hi_open=False, whole=False):
    """A range check for a `Param`.

    Parameters
    ----------
    lo, hi : float or None
        The bounds (None: unbounded on that side).
    lo_open, hi_open : bool
        Whether each bound is excluded.
    whole : bool
        Only whole numbers.

    Returns
    -------
    callable
        ``check(v)``: None when ``v`` is inside, else what it must be (for the error message).
    """

    def check(v):
        """Whether a scene value is inside the range.

        Parameters
        ----------
        v : int or float
            The value.

        Returns
        -------
        str or None
            None when inside, else what the value must be ("at least 1", "a whole number").
        """
        import math

        if whole and not isinstance(v, int):
            return "a whole number"
        if not math.isfinite(v):
            return "finite"
        bad = (v <= lo if lo_open else v < lo) if lo is not None else False
        bad |= (v >= hi if hi_open else v > hi) if hi is not None else False
        if bad:
            left = "" if lo is None else ("more than " if lo_open else "at least ") + f"{lo:g}"
            right = "" if hi is None else ("less than " if hi_open else "at most ") + f"{hi:g}"
            return " and ".join(p for p in (left, right) if p)
        return None

    return check


POSITIVE = between(0, None, lo_open=True)
NONNEGATIVE = between(0, None)
COUNT = between(1, None, whole=True)
SHARE = between(0, 1, lo_open=True)
