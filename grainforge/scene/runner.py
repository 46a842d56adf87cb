"""Running a scene: the output lock, the guard of a user's files, the stages in plan order, publishing."""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Any

from .. import __version__
from ..errors import DiskFullError, InputError
from ..io.atomic import disk_full, write_json
from .cache import copy_atomic, copy_tree_atomic
from .outputs import OUTPUTS
from .parse import Scene, parse_scene
from .plan import plan
from .stages import STAGES, stage_needs
from .stages.input import resolve_input
from .stages.report import tradeoffs_file
from .table import Context, scene_path

__all__ = ["run"]

log = logging.getLogger(__name__)


def run(scene: Scene | str | os.PathLike, *, progress: bool = False, output=None, page: bool = False) -> dict:
    """Run the stages a scene needs (cached ones are loaded, not rerun) and write its outputs.

    One run per output folder at a time (`grainforge.io.guard.OutputLock`); before any work, outputs that
    would overwrite an input or a file grainforge did not write stop the run; a cached stage whose
    artefacts are missing or changed runs again.

    Parameters
    ----------
    scene : Scene or path-like
        A parsed scene or a scene file.
    progress : bool
        Progress bars.
    output : path-like, optional
        The output folder instead of the scene's.
    page : bool
        Write the report page even when every stage was cached and the page is there (``grainforge report``).

    Returns
    -------
    dict
        The summary also written to ``OUTPUT/summary.json``.
    """
    from ..io.guard import OutputLock

    if not isinstance(scene, Scene):
        scene = parse_scene(scene, output=output)
    with OutputLock(scene.output):
        return _run_locked(scene, progress, page)


def _input_files(scene: Scene) -> list[Path]:
    """Every file or folder the scene reads."""
    ctx = Context(scene.scene_dir, params=scene.params)
    out = [resolve_input(scene.params["input"], ctx)]
    region = scene.params["input"].get("region")
    from ..region import KINDS

    if isinstance(region, str) and region not in KINDS:
        out.append(scene_path(region, ctx))
    for stage, key in (("generate", "mask"), ("generate", "hard"), ("settle", "mesh")):
        f = scene.params[stage].get(key)
        if isinstance(f, str):
            out.append(scene_path(f, ctx))
    return out


def _destinations(scene: Scene) -> list[str]:
    """The names (relative to the output folder) a run of ``scene`` writes."""
    names = [OUTPUTS[o][1] for o in scene.outputs if OUTPUTS[o][0]]
    if "report" in scene.outputs:
        names += ["report.md", "report"]
    return names + ["summary.json"]


def _guard_outputs(scene: Scene):
    """Before any work: no output may overwrite an input, no file grainforge did not write may be replaced
    (the output folder's manifest lists what it wrote; in a deck folder such files are the deck runs'
    results, kept), and no file it wrote that the user has changed since. Returns the manifest."""
    from ..io.guard import DECK_SUFFIX, Manifest, check_outputs_clear_of_inputs

    names = _destinations(scene)
    check_outputs_clear_of_inputs([scene.output / n for n in names] + [scene.output / ".cache"], _input_files(scene))
    manifest = Manifest(scene.output)

    def shown(files):
        return ", ".join(str(scene.output / f) for f in files[:5]) + (" ..." if len(files) > 5 else "")

    foreign = [f for n in names if not n.endswith(DECK_SUFFIX) for f in manifest.foreign(n)]
    if foreign:
        raise InputError(
            f"{len(foreign)} file(s) in the way of this run's outputs were not written by grainforge: "
            f"{shown(foreign)}. Move them away or give another output folder; nothing was run or replaced"
        )
    changed = [f for n in names if n != "summary.json" for f in manifest.changed(n)]
    if changed:
        raise InputError(
            f"{len(changed)} file(s) grainforge wrote have been changed since: {shown(changed)}. This run "
            f"would replace them: move (or rename) them to keep your edit, or delete them to have them "
            f"written again; nothing was run or replaced"
        )
    return manifest


def _publish(manifest, name: str, src: Path, digests: dict, folder: bool) -> bool:
    """Copy a stage's output ``src`` to output ``name`` unless it holds that already; in a deck folder the
    deck runs' results are moved to ``deck_runs/`` first (said). Returns whether anything was written."""
    from ..io.guard import DECK_SUFFIX

    if manifest.holds(name, digests):
        return False
    dest = manifest.folder / name
    if folder:
        if name.endswith(DECK_SUFFIX):
            moved = manifest.move_deck_runs(name)
            if moved is not None:
                log.warning("%s changed: the results of running the earlier deck are in %s", dest, moved)
        copy_tree_atomic(src, dest)
    else:
        copy_atomic(src, dest)
    manifest.record(name)
    return True


def _digests(done: dict, rel: str, src: Path, folder: bool) -> dict:
    """What publishing ``src`` (``rel`` in its stage's folder) writes: ``{path under the output: [size,
    sha256]}``, from the stage's record where it has one."""
    from ..io.guard import digest_file, digest_folder

    files = done.get("files") or {}
    if folder:
        out = {k[len(rel) + 1 :]: v for k, v in files.items() if k.startswith(rel + "/")}
        return out or digest_folder(src)
    return {"": files[rel] if rel in files else digest_file(src)}


class _Run:
    """One run of a scene's plan: its steps by stage, the stages' artefacts (in memory once made or loaded)
    and their done records."""

    def __init__(self, scene: Scene, steps, ctx: Context):
        self.scene, self.steps, self.ctx = scene, steps, ctx
        self.by_name = {s.stage: s for s in steps}
        self.artefacts: dict[str, Any] = {}
        self.dones: dict[str, dict] = {}

    def get(self, name: str):
        """The artefact of stage ``name``, loaded from its cache when this run did not make it."""
        if name not in self.artefacts:
            self.artefacts[name] = STAGES[name].load(self.by_name[name].workdir, self.scene.params[name], self.ctx)
        return self.artefacts[name]

    def ran(self, name: str):
        """Stage ``name``'s artefact when the plan has it, else None."""
        return self.get(name) if name in self.by_name else None


def _run_stage(run: _Run, step) -> dict:
    """Run one stage into ``WORKDIR.partial`` and move it into place whole; its done record."""
    scene, stage = run.scene, STAGES[step.stage]
    inputs = {d: run.get(d) for d in stage_needs(step.stage, scene.outputs, scene.params)}
    tmpdir = step.workdir.with_name(step.workdir.name + ".partial")
    shutil.rmtree(tmpdir, ignore_errors=True)
    tmpdir.mkdir(parents=True)
    t0 = time.perf_counter()
    try:
        metrics, value = stage.run(scene.params[step.stage], inputs, tmpdir, run.ctx)
    except DiskFullError:
        shutil.rmtree(tmpdir, ignore_errors=True)  # the space it took back
        raise
    except OSError as exc:
        full = disk_full(exc, exc.filename or tmpdir)
        if full is None:
            raise
        shutil.rmtree(tmpdir, ignore_errors=True)
        raise full from exc
    seconds = time.perf_counter() - t0
    from ..io.guard import digest_folder

    done = {
        "stage": step.stage,
        "key": step.key,
        "seconds": seconds,
        "metrics": metrics,
        "params": scene.params[step.stage],
        "grainforge": __version__,
    }
    done["files"] = digest_folder(tmpdir)
    write_json(tmpdir / "done.json", done)
    shutil.rmtree(step.workdir, ignore_errors=True)
    os.replace(tmpdir, step.workdir)  # the whole stage appears at once, or not at all
    run.artefacts[step.stage] = value  # in memory: a later stage need not read it back
    log.info("%s: %.2f s", step.stage, seconds)
    return done


def _run_steps(run: _Run, summary: dict, progress: bool) -> None:
    """Every step of the plan in order, cached ones read; each stage's seconds and metrics into ``summary``."""
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(run.steps), desc="grainforge", unit="stage")
    try:
        for step in run.steps:
            if bar is not None:
                bar.set_postfix_str(f"{step.stage} ({'cached' if step.cached else 'running'})")
            if step.cached:
                done = json.loads((step.workdir / "done.json").read_text())
            else:
                done = _run_stage(run, step)
            run.dones[step.stage] = done
            summary[step.stage] = {"seconds": done["seconds"], "cached": step.cached, "key": step.key[:16]}
            for group, values in done["metrics"].items():
                summary.setdefault(group, {}).update(values)
            if bar is not None:
                bar.update()
    finally:
        if bar is not None:
            bar.close()


def _publish_outputs(run: _Run, manifest) -> tuple[list, list]:
    """Copy the scene's outputs from the cache into the output folder: (names written, names changed)."""
    written, published = [], []
    for name in run.scene.outputs:
        stage_name, filename = OUTPUTS[name]
        if not stage_name:
            continue
        stage = STAGES[stage_name]
        src = run.by_name[stage_name].workdir / stage.files[name]
        folder = name in stage.folders
        digests = _digests(run.dones[stage_name], stage.files[name], src, folder)
        if _publish(manifest, filename, src, digests, folder):
            published.append(filename)
        written.append(filename + "/" if folder else filename)
    return written, published


def _write_page(run: _Run, summary: dict) -> Path:
    """The report page from what the run has: the pack and its realizations, the settled pack, flow, defects."""
    from ..report import write_report

    by_name, scene = run.by_name, run.scene
    flow = None
    if "flow" in by_name:
        flow = run.artefacts.get("flow") or json.loads((by_name["flow"].workdir / "flow.json").read_text())
    refined = None
    if "refine" in by_name:
        from ..mismatch import Defects

        refined = (run.get("refine"), Defects.load(by_name["refine"].workdir / "defects_after.npz"))
    packs = [run.get("generate")] if "generate" in by_name else []
    if packs and "report" in by_name:  # the report stage's further realizations, if it made any
        from ..generate import Pack

        extra = by_name["report"].workdir
        packs += [
            Pack.load(extra / f"pack_{i}.npz")
            for i in range(1, scene.params["report"]["realizations"])
            if (extra / f"pack_{i}.npz").exists()
        ]
    settled = run.ran("settle")
    study = None
    if "study" in by_name:
        folder = by_name["study"].workdir
        study = (json.loads((folder / "study.json").read_text()), folder / "study.png")
    return write_report(
        scene.output,
        summary,
        tradeoffs=tradeoffs_file(scene),
        sample=run.ran("segment"),
        packs=packs,
        settled=(settled.bodies, settled.container) if settled is not None else None,
        flow=flow,
        defects=run.ran("mismatch"),
        refined=refined,
        study=study,
    )


def _run_locked(scene: Scene, progress: bool, page: bool = False) -> dict:
    """The run under the output lock: the plan, its stages, the outputs published, the page, the summary."""
    steps = plan(scene)
    ctx = Context(scene.scene_dir, progress=progress, params=scene.params)
    scene.output.mkdir(parents=True, exist_ok=True)
    manifest = _guard_outputs(scene)
    summary: dict[str, Any] = {
        "grainforge": __version__,
        "scene": str(scene.path.resolve()) if scene.path else None,
        "output": str(scene.output),
        "plan": [s.stage for s in steps],
    }
    run = _Run(scene, steps, ctx)
    _run_steps(run, summary, progress)
    written, published = _publish_outputs(run, manifest)
    report_current = (
        not page
        and all(s.cached for s in steps)
        and not published
        and all((scene.output / n).exists() and not manifest.foreign(n) for n in ("report.md", "report"))
    )
    if "report" in scene.outputs and report_current:
        written += ["report.md", "report/"]
    elif "report" in scene.outputs:
        t0 = time.perf_counter()
        page = _write_page(run, summary)
        summary.setdefault("report", {}).update({"path": str(page), "page_seconds": time.perf_counter() - t0})
        written += ["report.md", "report/"]
        manifest.record("report.md")
        manifest.record("report")
        published += ["report.md", "report/"]
    summary["published"] = published
    summary["files"] = written + ["summary.json"]
    write_json(scene.output / "summary.json", summary)
    manifest.record("summary.json")
    manifest.save()
    return summary
