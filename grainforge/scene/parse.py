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
from .stages.export import EXPORT_OUTPUTS
from .stages.report import tradeoffs_file
from .stages.segment import check_segment_words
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
    check_segment_words(params["segment"])
    fmts = params["export"]["formats"]
    asked = [EXPORT_OUTPUTS[o] for o in outputs if o in EXPORT_OUTPUTS]
    if fmts == "auto":
        params["export"]["formats"] = asked or ["yade", "liggghts", "vtk"]
    else:
        from ..export import FORMATS

        if isinstance(fmts, str) or not fmts or any(f not in FORMATS for f in fmts):
            raise SceneError(f"{where}[export] formats must be 'auto' or a list of {', '.join(FORMATS)}, got {fmts!r}")
        missing = [
            f"{o} (format {EXPORT_OUTPUTS[o]!r})"
            for o in outputs
            if o in EXPORT_OUTPUTS and EXPORT_OUTPUTS[o] not in fmts
        ]
        if missing:
            raise SceneError(f"{where}outputs ask for {', '.join(missing)} that [export] formats = {fmts!r} leaves out")
    if params["flow"]["unit"] == "settle":
        params["flow"]["unit"] = params["settle"]["unit"]
    elif isinstance(params["flow"]["unit"], str):
        raise SceneError(f"{where}[flow] unit must be a number (metres) or 'settle', got {params['flow']['unit']!r}")
    if params["export"]["study"] not in ("settle", "compression"):
        raise SceneError(f"{where}[export] study must be 'settle' or 'compression', got {params['export']['study']!r}")
    needed = needed_stages(outputs, params)
    if "settle" in needed:
        from ..settle import check_steps

        check_steps(params["settle"]["max_steps"], params["settle"]["check_every"], where)
    if params["bodies"]["spheres"] == 1:
        multi = [o for o in ("templates", "liggghts_deck", "lammps_deck") if o in outputs]
        if "settle" in needed and params["settle"]["engine"] in ("liggghts", "lammps"):
            multi.append(f"[settle] engine = {params['settle']['engine']!r}")
        if multi:
            raise SceneError(
                f"{where}[bodies] spheres = 1 with {', '.join(multi)}: LIGGGHTS' multisphere templates and "
                f"LAMMPS' rigid bodies need at least 2 spheres per body; give spheres = 2 or more, or leave "
                f"them out (YADE takes one-sphere bodies)"
            )
    for key in ("threads", "ranks"):
        if isinstance(params["settle"][key], str) and params["settle"][key] != "auto":
            raise SceneError(f"{where}[settle] {key} must be a number or 'auto', got {params['settle'][key]!r}")
    if params["report"]["realizations"] < 1:
        raise SceneError(
            f"{where}[report] realizations must be at least 1 (the generate stage's pack), "
            f"got {params['report']['realizations']!r}"
        )
    if params["input"]["path"] is None:
        raise SceneError(f"{where}[input] path is required (a file, a folder, or 'grainforge:snow')")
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
