"""Reading and validating a scene file: `Scene`, `parse_scene`."""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

from .. import __version__
from ..errors import SceneError
from .outputs import OUTPUTS
from .stages import PLANNED, STAGES, TOP_KEYS, needed_stages
from .stages.report import tradeoffs_file
from .table import Param

__all__ = ["Scene", "parse_scene"]


# ----------------------------------------------------------------------------------------------
# scene parsing and validation
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scene:
    path: Path | None
    output: Path
    outputs: tuple[str, ...]
    params: dict[str, dict]  # stage -> full parameter dict (defaults filled in)

    @property
    def scene_dir(self) -> Path:
        return self.path.parent if self.path else Path.cwd()


def check_range(stage: str, key: str, value, spec: Param):
    check = spec.check
    if check is None or isinstance(value, (str, list, dict)) or value is None:
        return
    why = check(value)
    if why:
        raise SceneError(f"[{stage}] {key} = {value!r}: must be {why} ({spec.doc})")


def check_type(stage: str, key: str, value, spec: Param):
    ok = isinstance(value, spec.types) and not (isinstance(value, bool) and bool not in spec.types)
    if not ok:
        names = " or ".join(t.__name__ for t in spec.types)
        raise SceneError(f"[{stage}] {key} = {value!r}: expected {names} ({spec.doc})")


def parse_scene(source: str | os.PathLike | dict, *, output: str | os.PathLike | None = None) -> Scene:
    """Read and validate a scene (a TOML file path or an already parsed dict).

    Parameters
    ----------
    source : path-like or dict
        A scene file (TOML), or its table already parsed.
    output : path-like, optional
        Overrides the scene's ``output``.

    Returns
    -------
    Scene

    Raises
    ------
    SceneError
        Unknown top-level key, stage, parameter or output (the message names it and lists the allowed
        ones), a wrong value type, a missing input path or output folder.
    """
    if isinstance(source, dict):
        raw, path = source, None
    else:
        path = Path(source)
        try:
            raw = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise SceneError(f"{path}: no such scene file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise SceneError(f"{path}: cannot be read ({exc})") from exc
        except tomllib.TOMLDecodeError as exc:
            raise SceneError(f"{path}: not valid TOML ({exc})") from exc
    where = f"{path}: " if path else ""
    for key in raw:
        if key in PLANNED:
            raise SceneError(
                f"{where}stage [{key}] is not available in grainforge {__version__}; "
                f"available stages: {', '.join(STAGES)}"
            )
        if key not in TOP_KEYS:
            raise SceneError(f"{where}unknown key or stage {key!r}; allowed: {', '.join(sorted(TOP_KEYS))}")
    outputs = raw.get("outputs", ["summary"])
    if not isinstance(outputs, list) or not all(isinstance(o, str) for o in outputs):
        raise SceneError(f"{where}outputs must be a list of names, got {outputs!r}")
    for o in outputs:
        if o not in OUTPUTS:
            raise SceneError(f"{where}unknown output {o!r}; allowed: {', '.join(OUTPUTS)}")
    params: dict[str, dict] = {}
    for name, stage in STAGES.items():
        table = raw.get(name, {})
        if not isinstance(table, dict):
            raise SceneError(f"{where}[{name}] must be a table of keys, got {table!r}")
        for key, value in table.items():
            if key not in stage.params:
                raise SceneError(f"{where}unknown key {key!r} in [{name}]; allowed: {', '.join(stage.params)}")
            check_type(name, key, value, stage.params[key])
            check_range(name, key, value, stage.params[key])
        params[name] = {k: table.get(k, p.default) for k, p in stage.params.items()}
    from ..cluster import check_parallel

    params["parallel"] = check_parallel(raw.get("parallel", {}), where)
    needed = needed_stages(outputs, params)
    for stage in STAGES.values():
        if stage.check is not None:
            stage.check(params, outputs, needed, where)
    out = output if output is not None else raw.get("output")
    if not isinstance(out, (str, os.PathLike)):
        raise SceneError(f"{where}output (the output folder) is required, got {out!r}")
    if not str(out).strip():
        raise SceneError(
            f"{where}the output folder is an empty name ({out!r}), which would write into "
            f"{'the scene file' + chr(39) + 's folder' if path else 'the current folder'}: give a folder "
            f"(or '.' for that one)"
        )
    out = Path(out)
    if not out.is_absolute():
        out = (path.parent if path else Path.cwd()) / out
    out = out.resolve()
    scene = Scene(path=path, output=out, outputs=tuple(dict.fromkeys(outputs)), params=params)
    if "report" in scene.outputs:
        tradeoffs_file(scene)  # a missing curves file is said now, not after the run
    return scene
