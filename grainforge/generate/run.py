"""`generate`: the steps in order; `measure`: a pack against the scan."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .options import GenerateOptions
from .pack import Pack
from .paste import Pasted, Problem, make_problem, paste_patches
from .relabel import choose_relabel, drop_specks, min_grain_size, name_grains, name_grains_auto
from .resimulate import resimulate_seam_grains
from .smooth import smooth_seams
from .wall import wall_rule

__all__ = ["generate", "measure", "simulate", "Simulated"]

log = logging.getLogger(__name__)


def generate(
    training,
    grid,
    options: GenerateOptions | None = None,
    *,
    hard=None,
    spacing=None,
    rng=None,
    progress: bool = False,
    **kwargs,
) -> Pack:
    """Simulate a new labelled pack from a training image on a grid of any shape.

    The steps, in order: search and paste the patches (`paste_patches`), name the grains (`name_grains`),
    re-simulate the grains seams cross or cut (`resimulate_seam_grains`), smooth the seams (`smooth_seams`),
    drop the specks smaller than the scan's smallest grain (`drop_specks`), the wall rule (`wall_rule`).

    Parameters
    ----------
    training : Sample or ndarray of int
        The segmented scan: grain labels, 0 for void. Its spacing is the pack's unless given.
    grid : tuple of int or ndarray of bool
        The grid's shape (a full box), or a boolean mask of the container (True: inside).
    options : GenerateOptions, optional
        The simulation's options; keywords of `GenerateOptions` given here override its fields.
    hard : ndarray of int8, optional
        Hard data on the grid: 1 solid, 0 void, -1 unknown. Matched with ``hard_weight`` per voxel.
    spacing : float or sequence of float, optional
        Voxel size of the pack; the training Sample's by default.
    rng : None, int or numpy.random.Generator
        Same seed, same pack, bit for bit.
    progress : bool
        A progress bar over the patches.
    **kwargs
        Fields of `GenerateOptions` (``template``, ``overlap``, ``k``, ...).

    Returns
    -------
    Pack
    """
    from dataclasses import replace

    t_start = time.perf_counter()
    opts = GenerateOptions(**kwargs) if options is None else replace(options, **kwargs)
    rng = np.random.default_rng(rng)
    problem = make_problem(training, grid, opts, hard, spacing)
    sim = simulate(problem, opts, training, rng, progress)
    final, cut, wall_cut = wall_rule(sim.labels, problem.mask, sim.cut, opts.wall)
    if not final.any():
        raise InputError(
            f"the pack holds no grain: its container holds {int(problem.mask.sum())} voxels and no scan grain of "
            f"at least the segmentation's min_size fits in it whole; give a larger container (grid shape "
            f"or mask)"
        )
    canvas = sim.canvas
    pack = Pack(
        labels=final.astype(np.int32),
        mask=problem.mask,
        spacing=problem.spacing,
        seam=canvas.seam,
        disagreement=canvas.disagreement,
        seam_cut=cut,
        wall_cut=wall_cut,
        patches=canvas.patches,
        hard_mismatch=sim.hard_mismatch,
        resimulated=sim.resimulated,
        smoothed=sim.smoothed,
        template=problem.template,
        overlap=problem.overlap,
        relabel=sim.relabel,
    )
    log.info("generated %s in %.1f s", pack, time.perf_counter() - t_start)
    return pack


@dataclass
class Simulated:
    """What `simulate` returns: the named grains and what the steps did."""

    labels: np.ndarray
    cut: np.ndarray
    canvas: Pasted
    relabel: str
    hard_mismatch: float | None
    resimulated: int
    smoothed: int


def simulate(problem: Problem, opts: GenerateOptions, training, rng, progress: bool = False) -> Simulated:
    """The steps of `generate` between the set-up and the wall rule, on one grid (a whole pack, or a block of one).

    Parameters
    ----------
    problem : Problem
        `make_problem`'s set-up (a block's carries its neighbours' voxels, ``frozen`` and ``prefill``).
    opts : GenerateOptions
        The options.
    training : Sample or ndarray of int
        The scan (a Sample lets ``relabel = "auto"`` judge by its shapes).
    rng : numpy.random.Generator
        The random stream.
    progress : bool
        A progress bar over the patches.

    Returns
    -------
    Simulated
    """
    from dataclasses import replace

    judged = opts.relabel == "auto" and hasattr(training, "shape_names")  # a Sample: judged by its shapes
    if not judged:  # resolved before the pasting, which records the pieces' joins for "pasted"
        opts = replace(opts, relabel=choose_relabel(problem, opts))
    canvas = paste_patches(problem, opts, rng, progress)
    if judged:
        relabel, (final, cut, hard_mismatch), _ = name_grains_auto(problem, canvas, opts, training)
    else:
        relabel = opts.relabel
        final, cut, hard_mismatch = name_grains(problem, canvas, opts, relabel)
    # pieces a cut split off a grain, smaller than the scan's smallest grain, are no grains (before the
    # re-simulation, whose refill restores the training image's porosity)
    final, cut = drop_specks(final, cut, min_grain_size(problem), problem.hard)
    resimulated = 0
    if opts.resimulate and final.any():
        final, cut, resimulated = resimulate_seam_grains(problem, canvas, opts, final, cut, rng)
    smoothed = 0
    if opts.smooth > 0 and cut.any():
        fixed = problem.hard >= 0 if problem.hard is not None else None
        smoothed = smooth_seams(
            final, problem.mask, canvas.seam, np.flatnonzero(cut) + 1, sigma=opts.smooth, fixed=fixed
        )
    return Simulated(final, cut, canvas, relabel, hard_mismatch, resimulated, smoothed)


def measure(sample, pack: Pack, *, progress: bool = False) -> tuple[Pack, dict]:
    """A generated pack's grains measured and its error against the scan.

    Parameters
    ----------
    sample : Sample
        The scan the pack was generated from.
    pack : Pack
        The generated pack.
    progress : bool
        A progress bar over the pack's grains.

    Returns
    -------
    pack : Pack
        With its descriptor table (``pack.table``), which the mismatch stage reads.
    summary : dict
        `grainforge.metrics.pack_errors`, the scan's own halves' KS distances, the grains, and the grains
        cut by seams and by the wall.
    """
    from dataclasses import replace

    from .. import metrics
    from ..descriptors import describe

    pack = replace(pack, table=describe(pack.labels, spacing=pack.spacing, progress=progress))
    summary = {
        "grains": pack.n_grains,
        **metrics.pack_errors(sample, pack, table=pack.table),
        "ks_scan_halves": metrics.ks_between_halves(sample.table, sample.shape_names, rows=sample.distribution_rows),
        "seam_cut": int(pack.seam_cut.sum()),
        "wall_cut": int(pack.wall_cut.sum()),
        "hard_mismatch": pack.hard_mismatch,
    }
    return pack, summary
