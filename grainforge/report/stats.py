"""The pack against the scan in figures: statistics (S2, lineal path, chords), grain sizes and shapes, defects."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .figure import pyplot, save_png

__all__ = ["plot_statistics", "plot_grains", "plot_defects"]

# ----------------------------------------------------------------------------------------------
# the report page
# ----------------------------------------------------------------------------------------------
#: per stage: the summary keys shown as its error in the report's table (group, key, label)
STAGE_ERRORS = {
    "segment": [("sample", "grains", "grains"), ("sample", "solid_fraction", "solid fraction")],
    "generate": [
        ("pack", "grains", "grains"),
        ("pack", "s2_max_abs_error", "largest S2 difference"),
        ("pack", "ks", "KS volume / sphericity"),
    ],
    "bodies": [
        ("bodies", "precision_median", "clump precision (median)"),
        ("bodies", "yade_inertia_error_p95", "YADE inertia error p95"),
    ],
    "settle": [
        ("settle", "start", "start"),
        ("settle", "settled", "settled"),
        ("settle", "escaped", "escaped"),
        ("settle", "porosity_interior", "interior porosity"),
    ],
    "check": [
        ("check", "pairs_over_tolerance", "pairs over tolerance"),
        ("check", "max_penetration_over_deq", "deepest overlap / d_eq"),
    ],
    "study": [
        ("study", "test", "test"),
        ("study", "friction_angle_peak", "peak friction angle (deg)"),
        ("study", "friction_angle_critical", "critical (deg)"),
        ("study", "e50", "E50 (Pa)"),
        ("study", "compression_index", "Cc"),
        ("study", "inertial_number", "largest I"),
    ],
    "mismatch": [
        ("mismatch", "defective", "defective share"),
        ("mismatch", "shape", "shape"),
        ("mismatch", "fused", "fused"),
        ("mismatch", "fragment", "fragments"),
    ],
    "refine": [
        ("refine", "defective_before", "defective before"),
        ("refine", "defective_after", "after"),
        ("refine", "ks_after", "KS after"),
        ("refine", "ks_met", "KS below the scan's halves"),
        ("refine", "converged", "repairs converged"),
    ],
    "flow": [("flow", "k_rel_error", "k_pack / k_scan - 1:")],
    "export": [("export", "files", "files")],
}


def format_value(v) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, dict):
        if v and all(isinstance(x, bool) for x in v.values()):  # per descriptor, met or not
            return "all" if all(v.values()) else "not " + ", ".join(k for k, x in v.items() if not x)
        if "volume" in v and "sphericity" in v:
            return f"{v['volume']:.3f} / {v['sphericity']:.3f}"
        if set(v) <= {"z", "y", "x"}:  # per axis, in the arrays' order whatever order a JSON file kept
            return ", ".join(f"{a} {format_value(v[a])}" for a in ("z", "y", "x") if a in v)
        return ", ".join(format_value(x) for x in v.values())
    return str(v)


def plot_statistics(sample, packs, path, *, dpi: int = 100) -> Path:
    """Write a PNG of the scan's and the packs' two-point probability S2(r) of the solid, lineal path L(r)
    of the void and chord-length distributions of both phases, along each axis averaged; with several
    packs, their band (min to max) and mean.

    Parameters
    ----------
    sample : Sample
        The scan's grains and their joint shape distribution.
    packs : sequence of Pack
        Generated packs (realisations of the same scene).
    path : path-like
        Where the file is written (the old one stays whole until the new one is complete).
    dpi : int
        The PNG's resolution, dots per inch.

    Returns
    -------
    Path
    """
    plt = pyplot()

    from ..metrics import chord_lengths, lineal_path, two_point

    scan = sample.labels > 0
    d_med = float(np.median(sample.values("equivalent_diameter"))) / min(sample.spacing)
    lag = int(min(np.ceil(3 * d_med), min(min(scan.shape), *[min(p.labels.shape) for p in packs]) - 1))
    axes = range(scan.ndim)

    def curves(binary, mask=None):
        s2 = np.nanmean([two_point(binary, axis=a, max_lag=lag, mask=mask) for a in axes], axis=0)
        lp = np.nanmean([lineal_path(binary, axis=a, max_length=lag, mask=mask) for a in axes], axis=0)
        ch = [
            np.concatenate([chord_lengths(binary, axis=a, phase=ph, mask=mask) for a in axes]) for ph in (True, False)
        ]
        return s2, lp, ch

    ref = curves(scan, getattr(sample, "region", None))
    got = [curves(p.labels > 0, p.mask) for p in packs]
    fig, ax = plt.subplots(1, 4, figsize=(18, 4.2), constrained_layout=True)
    r = np.arange(lag + 1)
    for k, (name, x) in enumerate((("S2(r), solid", r), ("L(r), void", r[1:]))):
        ax[k].plot(x, ref[k], "k-", lw=2, label="scan")
        if got:
            vals = np.array([g[k][: x.size] for g in got])
            if len(got) > 1:
                ax[k].fill_between(x, vals.min(0), vals.max(0), color="C1", alpha=0.3, label=f"{len(got)} packs")
            ax[k].plot(x, vals.mean(0), "-", color="C1", lw=1.5, label="pack" if len(got) == 1 else "packs' mean")
        ax[k].set_xlabel("r, voxels")
        ax[k].set_title(name, fontsize=10)
        ax[k].legend(fontsize=8)
    for k, phase in ((2, "solid"), (3, "void")):
        i = 0 if phase == "solid" else 1
        top = max([ref[2][i].max(initial=1)] + [g[2][i].max(initial=1) for g in got])
        bins = np.arange(1, top + 2) - 0.5
        ax[k].hist(ref[2][i], bins=bins, density=True, histtype="step", color="k", lw=2, label="scan")
        for j, g in enumerate(got):
            ax[k].hist(
                g[2][i], bins=bins, density=True, histtype="step", color="C1", lw=1, label="pack" if j == 0 else None
            )
        ax[k].set_xlabel("chord length, voxels")
        ax[k].set_title(f"chord lengths, {phase}", fontsize=10)
        ax[k].legend(fontsize=8)
    return save_png(fig, path, dpi)


def plot_grains(sample, packs, path, *, refined=None, tables=None, dpi: int = 100) -> Path:
    """Write a PNG of histograms of each shape descriptor: the scan's distribution grains against the
    packs' grains away from the container wall, and the ``refined`` pack's when given. ``tables``: the
    `grainforge.mismatch.Defects` of the first pack and of the refined one (either may be None), whose
    descriptor tables are used instead of measuring those packs again.

    Parameters
    ----------
    sample : Sample
        The scan's grains and their joint shape distribution.
    packs : sequence of Pack
        Generated packs (realisations of the same scene).
    path : path-like
        Where the file is written (the old one stays whole until the new one is complete).
    refined : Pack, optional
        The refined pack, when the refine stage ran.
    tables : sequence of GrainTable, optional
        The packs' descriptors, if measured.
    dpi : int
        The PNG's resolution, dots per inch.

    Returns
    -------
    Path
    """
    plt = pyplot()

    from ..descriptors import describe

    names = sample.shape_names
    known = list(tables) if tables is not None else [None, None]

    def measured(p, d):
        if d is not None and getattr(d, "table", None) is not None:
            return d.table, ~np.asarray(d.wall)
        return describe(p.labels, spacing=p.spacing), ~p.wall_cut

    tables = [measured(p, known[0] if i == 0 else None) for i, p in enumerate(packs)]
    after = measured(refined, known[1]) if refined is not None else None
    fig, ax = plt.subplots(1, len(names), figsize=(3.6 * len(names), 3.4), constrained_layout=True)
    for a, name in zip(np.atleast_1d(ax), names):
        ref = sample.values(name)
        vals = [t[name][inner] for t, inner in tables]
        extra = [after[0][name][after[1]]] if after is not None else []
        lo = min([ref.min()] + [v.min() for v in vals + extra if v.size])
        hi = max([ref.max()] + [v.max() for v in vals + extra if v.size])
        bins = np.linspace(lo, hi, 25)
        a.hist(ref, bins=bins, density=True, histtype="stepfilled", color="0.75", label=f"scan ({ref.size})")
        for j, v in enumerate(vals):
            a.hist(
                v,
                bins=bins,
                density=True,
                histtype="step",
                color="C1",
                lw=1.5,
                label=f"pack ({v.size})" if j == 0 else None,
            )
        for v in extra:
            a.hist(v, bins=bins, density=True, histtype="step", color="C2", lw=1.5, label=f"refined ({v.size})")
        a.set_title(name, fontsize=10)
        a.legend(fontsize=8)
    return save_png(fig, path, dpi)


def plot_defects(pack, defects, path, *, dpi: int = 100) -> Path:
    """Write a PNG: middle slices of the pack with its defective grains coloured by reason (shape: red,
    fused: blue, fragment: yellow; the others grey) beside the mismatch error map.

    Parameters
    ----------
    pack : Pack
        The generated pack.
    defects : Defects
        The pack's defective grains and error map.
    path : path-like
        Where the file is written (the old one stays whole until the new one is complete).
    dpi : int
        The PNG's resolution, dots per inch.

    Returns
    -------
    Path
    """
    plt = pyplot()

    lab = pack.labels
    colour = np.full((int(lab.max()) + 1, 3), 0.72)
    colour[0] = 1.0
    for name, rgb in (("fragment", (0.95, 0.8, 0.1)), ("fused", (0.15, 0.35, 0.9)), ("shape", (0.85, 0.15, 0.1))):
        colour[defects.labels[getattr(defects, name)]] = rgb
    views = [("z = middle", lambda a: a[a.shape[0] // 2]), ("y = middle", lambda a: a[:, a.shape[1] // 2])]
    fig, ax = plt.subplots(2, 2, figsize=(10, 9.5), constrained_layout=True)
    s = defects.summary()
    for row, (name, cut) in enumerate(views):
        rgb = colour[cut(lab)]
        rgb[~cut(pack.mask)] = 0.93
        ax[row, 0].imshow(rgb, interpolation="nearest")
        ax[row, 0].set_title(
            f"{name}: shape (red) {s['shape']}, fused (blue) {s['fused']}, fragments (yellow) "
            f"{s['fragment']} of {s['grains']}",
            fontsize=9,
        )
        im = ax[row, 1].imshow(cut(defects.error_map), cmap="magma", vmin=0, vmax=1, interpolation="nearest")
        ax[row, 1].set_title(f"{name}: error map (seam cost, disagreeing pastes)", fontsize=9)
        for a in ax[row]:
            a.set_xticks([])
            a.set_yticks([])
    fig.colorbar(im, ax=ax[:, 1], shrink=0.6)
    return save_png(fig, path, dpi)
