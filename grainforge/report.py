"""Report stage: pictures a person reads instead of tables.

The sample figure (a grey slice with the sample's region outlined, its labels with cut grains darker, the
grey histogram with the thresholds, the histograms of the shape descriptors), the pack and settled-pack
figures, the statistics and grain-shape plots, and the report page (`write_report`). matplotlib and
pyvista are imported here only (extra ``render``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import MissingDependencyError, require
from .io.atomic import atomic_path
from .io.images import is_binary

__all__ = [
    "plot_sample",
    "plot_pack",
    "plot_wall_profile",
    "plot_settled",
    "plot_statistics",
    "plot_grains",
    "plot_defects",
    "render_settled",
    "write_report",
    "scene_tradeoffs",
    "plot_tradeoffs",
    "TRADEOFF_AXES",
    "TRADEOFF_LABELS",
]


def _label_colours(n: int, rng=0) -> np.ndarray:
    """n + 1 RGB colours: black for void, then shuffled distinct hues so neighbours differ."""
    import matplotlib

    cmap = matplotlib.colormaps["hsv"]
    hues = np.random.default_rng(rng).permutation(n) / max(n, 1)
    colours = np.zeros((n + 1, 3))
    colours[1:] = cmap(hues)[:, :3] * 0.85 + 0.15
    return colours


def plot_sample(sample, path: str | os.PathLike, *, image=None, index: int | None = None, dpi: int = 110) -> Path:
    """Write a PNG: a slice (axis 0) of the scan and of its labels, and histograms of grain shape.

    Grains cut by the image border are drawn darker; histograms use the distribution's grains
    (border-cut ones left out unless the sample includes them).

    Parameters
    ----------
    sample : grainforge.sample.Sample
    path : path-like
        Where the PNG goes (written atomically).
    image : grainforge.io.Image or ndarray, optional
        The grey scan, shown beside the labels when given.
    index : int, optional
        Slice along axis 0 for 3D samples; the middle one by default.
    dpi : int

    Returns
    -------
    Path
    """
    require("matplotlib", "render")
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    labels = sample.labels
    grey = None if image is None else np.asarray(getattr(image, "data", image))
    if labels.ndim == 3:
        index = labels.shape[0] // 2 if index is None else int(index)
        if not 0 <= index < labels.shape[0]:
            from .errors import InputError

            raise InputError(f"[report] slice = {index} is outside the scan's slices 0..{labels.shape[0] - 1}")
        sl = labels[index]
        grey = None if grey is None else grey[index]
        where = f"slice z={index}"
    else:
        sl = labels
        where = "image"
    n = int(labels.max())
    colours = _label_colours(n)
    border = np.zeros(n + 1, bool)
    border[sample.table["label"]] = sample.table["border"]
    colours[border] *= 0.45
    rgb = colours[sl]

    panels = ["equivalent_diameter"] + [nm for nm in sample.shape_names if nm not in ("volume", "area")]
    region = getattr(sample, "region", None)
    region_sl = None if region is None else (region[index] if labels.ndim == 3 else region)
    thresholds = sample.meta.get("threshold")
    thresholds = [] if thresholds is None else list(np.atleast_1d(thresholds).astype(float))
    show_hist = image is not None and not is_binary(np.asarray(getattr(image, "data", image)))
    ncol = max(len(panels) + show_hist, 2)
    fig = plt.figure(figsize=(2.9 * ncol, 8.2), constrained_layout=True)
    grid = fig.add_gridspec(2, ncol, height_ratios=[1.9, 1])
    sp = sample.spacing[-2:]
    extent = (0, sl.shape[1] * sp[1], sl.shape[0] * sp[0], 0)
    half = ncol // 2
    if grey is not None:
        ax = fig.add_subplot(grid[0, :half])
        ax.imshow(grey, cmap="gray", interpolation="nearest", extent=extent)
        how = sample.meta.get("region", {}).get("how", "")
        ax.set_title(f"scan, {where}" + (f"\nregion: {how[:90]}" if region_sl is not None else ""), fontsize=9)
        _outline(ax, region_sl, sp)
        _wall_and_trend(ax, sample.meta, labels.shape, index if labels.ndim == 3 else None, sp)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax = fig.add_subplot(grid[0, half:])
    else:
        ax = fig.add_subplot(grid[0, :])
    ax.imshow(rgb, interpolation="nearest", extent=extent)
    ax.set_title(
        f"labels, {where}: {sample.n_grains} grains, {sample.border_grains} cut by the border"
        f"{' or the region (outlined)' if region_sl is not None else ''} (darker)",
        fontsize=10,
    )
    ax.set_xlabel("x")
    _outline(ax, region_sl, sp)
    rows = sample.distribution_rows
    if show_hist:
        ax = fig.add_subplot(grid[1, 0])
        g = np.asarray(getattr(image, "data", image))
        trend = _applied_trend(sample.meta)
        step = max(1, (int(region.sum()) if region is not None else g.size) // 2_000_000)
        inside = (g[region] if region is not None else g.ravel())[::step]
        if trend is not None:
            factor = trend.factor(g.shape)
            corrected = (g / factor)[region] if region is not None else (g / factor).ravel()
            ax.hist(inside, bins=128, color="#cccccc", log=True, label="as scanned")
            ax.hist(corrected[::step], bins=128, histtype="step", color="#333333", log=True, label="trend removed")
            ax.legend(fontsize=7, frameon=False)
        else:
            ax.hist(inside, bins=128, color="#777777", log=True)
        for t in thresholds:
            ax.axvline(t, color="#c0392b", lw=1.2)
        ax.set_title(
            f"grey values in the sample\nthreshold{'s' if len(thresholds) > 1 else ''} "
            + ", ".join(f"{t:.4g}" for t in thresholds)
            + (f"; trend {trend.amplitude:.0%} removed" if trend is not None else ""),
            fontsize=9,
        )
        ax.tick_params(labelsize=8)
    for j, name in enumerate(panels):
        ax = fig.add_subplot(grid[1, j + show_hist])
        v = np.asarray(sample.table[name], float)[rows]
        v = v[np.isfinite(v)]
        ax.hist(v, bins=min(30, max(5, len(v) // 6)), color="#4a7ab5", edgecolor="white", linewidth=0.5)
        ax.axvline(np.median(v), color="#c0392b", lw=1)
        ax.set_title(f"{name.replace('_', ' ')}\nmedian {np.median(v):.3g}, n={len(v)}", fontsize=9)
        ax.tick_params(labelsize=8)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    return Path(path)


def _applied_trend(meta: dict):
    """The intensity trend a sample's segmentation divided out (`grainforge.grey.Trend`), or None."""
    d = meta.get("trend")
    if not d or not d.get("applied"):
        return None
    from .grey import Trend

    return Trend.from_summary(d)


def _wall_and_trend(ax, meta: dict, shape, index, spacing):
    """On the scan's panel: the container wall's outer edge (cyan, the region's outline is its inner edge)
    and the removed intensity trend as labelled contours of its factor."""
    region = meta.get("region", {})
    wall = region.get("wall")
    if wall:
        from matplotlib.patches import Circle

        cy, cx = region["centre"]
        ax.add_patch(
            Circle(
                ((cx + 0.5) * spacing[1], (cy + 0.5) * spacing[0]),
                wall[1] * spacing[1],
                fill=False,
                color="#00bcd4",
                lw=1.0,
                ls="--",
            )
        )
    trend = _applied_trend(meta)
    if trend is not None:
        f = trend.factor(shape, index=index).astype(float)
        ny, nx = f.shape
        yy, xx = np.indices(f.shape)
        f[np.hypot(yy - trend.centre[0], xx - trend.centre[1]) > trend.radius] = np.nan  # the fit's domain only
        x = (np.arange(nx) + 0.5) * spacing[1]
        y = (np.arange(ny) + 0.5) * spacing[0]
        cs = ax.contour(x, y, f, levels=6, colors="#e67e22", linewidths=0.7)
        ax.clabel(cs, fmt="%.2f", fontsize=6)


def _outline(ax, mask2d, spacing):
    """Draw the boundary of a 2D region mask (image coordinates scaled by ``spacing``) on ``ax``."""
    if mask2d is None or mask2d.all():
        return
    ny, nx = mask2d.shape
    x = (np.arange(nx) + 0.5) * spacing[1]
    y = (np.arange(ny) + 0.5) * spacing[0]
    ax.contour(x, y, mask2d.astype(float), levels=[0.5], colors="#f1c40f", linewidths=1.2)


def plot_pack(sample, pack, path: str | os.PathLike, *, dpi: int = 110) -> Path:
    """Write a PNG: slices of the scan and of the generated pack side by side (horizontal and
    vertical), and the pack's seam map with the grains cut by seams or the wall outlined.

    Parameters
    ----------
    sample : Sample
    pack : Pack
    path : path-like
    dpi : int

    Returns
    -------
    Path
    """
    require("matplotlib", "render")
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    from skimage.segmentation import find_boundaries

    scan, lab = sample.labels, pack.labels
    if lab.ndim == 2:
        views = [("image", lambda a: a)]
    else:
        views = [("z = middle", lambda a: a[a.shape[0] // 2]), ("y = middle", lambda a: a[:, a.shape[1] // 2])]
    fig, axes = plt.subplots(len(views), 3, figsize=(14, 4.6 * len(views)), squeeze=False, constrained_layout=True)
    cs = _label_colours(int(scan.max()), rng=1)
    cp = _label_colours(int(lab.max()), rng=2)
    flagged = np.concatenate([[False], pack.seam_cut | pack.wall_cut])
    for row, (name, cut) in enumerate(views):
        a = axes[row]
        a[0].imshow(cs[cut(scan)], interpolation="nearest")
        a[0].set_title(f"scan {scan.shape}, {name}", fontsize=10)
        sl = cut(lab)
        rgb = cp[sl]
        outside = ~cut(pack.mask)
        rgb[outside] = (0.93, 0.93, 0.93)
        a[1].imshow(rgb, interpolation="nearest")
        a[1].set_title(f"pack {lab.shape}, {name}: {pack.n_grains} grains", fontsize=10)
        seam = cut(pack.seam).astype(float)
        a[2].imshow(seam, cmap="magma", interpolation="nearest", vmin=0, vmax=max(float(pack.seam.max()), 1e-9))
        edges = find_boundaries(np.where(flagged[sl], sl, 0), mode="inner")
        over = np.zeros(sl.shape + (4,))
        over[edges] = (0.2, 0.8, 1.0, 1.0)
        a[2].imshow(over, interpolation="nearest")
        a[2].set_title(
            f"seam cost; cut grains outlined ({int(pack.seam_cut.sum())} by seams, "
            f"{int(pack.wall_cut.sum())} by the wall)",
            fontsize=9,
        )
        for ax in a:
            ax.set_xticks([])
            ax.set_yticks([])
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    return Path(path)


def plot_wall_profile(profile: dict, path: str | os.PathLike, *, dpi: int = 110) -> Path:
    """Write a PNG of porosity against distance from the container's side wall (in mean equivalent
    diameters), settled and, when measured, as generated (`grainforge.settle.wall_profile`).

    Parameters
    ----------
    profile : dict
        ``distance_over_deq``, ``porosity_settled`` and optionally ``porosity_generated`` arrays.
    path : path-like
    dpi : int

    Returns
    -------
    Path
    """
    require("matplotlib", "render")
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), constrained_layout=True)
    x = np.asarray(profile["distance_over_deq"])
    ax.plot(x, profile["porosity_settled"], "-", color="C0", label="settled")
    if "porosity_generated" in profile:
        ax.plot(x, profile["porosity_generated"], "--", color="C1", label="as generated")
    ax.axvline(1.0, color="0.6", lw=0.8)
    ax.set_xlabel("distance from the side wall / mean d_eq")
    ax.set_ylabel("porosity")
    ax.set_ylim(0, 1)
    ax.set_title("porosity against distance from the wall (left of the grey line: the wall zone)", fontsize=10)
    ax.legend()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return path


def plot_settled(
    voxels, container, spacing, path: str | os.PathLike, *, history=None, title: str = "", dpi: int = 110
) -> Path:
    """Write a PNG of a settled pack: a vertical slice through the container's axis and a horizontal
    one at a third of the pack's height (grains coloured, the container's walls drawn), and the
    engine's unbalanced force and kinetic energy against steps.

    Parameters
    ----------
    voxels : ndarray of int, (z, y, x)
    container : Container
    spacing : sequence of 3 float
    path : path-like
    history : dict, optional
        The engine's settled-test history.
    title : str
    dpi : int

    Returns
    -------
    Path
    """
    require("matplotlib", "render")
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    sp = np.broadcast_to(np.asarray(spacing, float), (3,))
    lo = container.bounds[0]
    n = voxels.shape
    colours = _label_colours(int(voxels.max()), rng=3)
    filled = np.flatnonzero(voxels.any(axis=(1, 2)))
    z_top = (filled.max() + 1) * sp[0] if filled.size else sp[0]
    ncols = 3 if history else 2
    fig, ax = plt.subplots(1, ncols, figsize=(5.2 * ncols, 5.6), constrained_layout=True)
    ext_v = (lo[0], lo[0] + n[2] * sp[2], lo[2], lo[2] + n[0] * sp[0])
    ax[0].imshow(colours[voxels[:, n[1] // 2, :]], origin="lower", extent=ext_v, interpolation="nearest")
    h = container.height
    if container.kind == "cylinder":
        cx, r = container.origin[0], container.size[0]
        ax[0].plot([cx - r, cx - r, cx + r, cx + r], [lo[2] + h, lo[2], lo[2], lo[2] + h], "w-", lw=1.5)
    else:
        b = container.bounds
        ax[0].plot([b[0, 0], b[0, 0], b[1, 0], b[1, 0]], [b[1, 2], b[0, 2], b[0, 2], b[1, 2]], "w-", lw=1.5)
    ax[0].set_ylim(lo[2] - 0.02 * h, max(lo[2] + h, lo[2] + z_top) * 1.05)
    ax[0].set_title("vertical slice through the axis", fontsize=10)
    ax[0].set_xlabel("x")
    ax[0].set_ylabel("z")
    k = int(min(n[0] - 1, max(0, min(z_top, container.height) / 3 / sp[0])))
    ext_h = (lo[0], lo[0] + n[2] * sp[2], lo[1], lo[1] + n[1] * sp[1])
    ax[1].imshow(colours[voxels[k]], origin="lower", extent=ext_h, interpolation="nearest")
    if container.kind == "cylinder":
        t = np.linspace(0, 2 * np.pi, 200)
        ax[1].plot(
            container.origin[0] + container.size[0] * np.cos(t),
            container.origin[1] + container.size[0] * np.sin(t),
            "w-",
            lw=1.5,
        )
    ax[1].set_title(f"horizontal slice at z = {lo[2] + (k + 0.5) * sp[0]:.3g}", fontsize=10)
    ax[1].set_aspect("equal")
    if history:
        steps = np.asarray(history.get("step", []), float)
        for key, style in (("unbalanced", "-"), ("kinetic", "--")):
            vals = np.array([np.nan if v is None else v for v in history.get(key, [])], float)
            if vals.size:
                ax[2].semilogy(steps[: vals.size], vals, style, label=key)
        ax[2].set_xlabel("step")
        ax[2].set_title("settling: unbalanced force, kinetic energy / (M g d)", fontsize=10)
        ax[2].legend(fontsize=9)
    if title:
        fig.suptitle(title, fontsize=11)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    return Path(path)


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


def _fmt(v) -> str:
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
            return ", ".join(f"{a} {_fmt(v[a])}" for a in ("z", "y", "x") if a in v)
        return ", ".join(_fmt(x) for x in v.values())
    return str(v)


def plot_statistics(sample, packs, path, *, dpi: int = 100) -> Path:
    """Write a PNG of the scan's and the packs' two-point probability S2(r) of the solid, lineal path L(r)
    of the void and chord-length distributions of both phases, along each axis averaged; with several
    packs, their band (min to max) and mean.

    Parameters
    ----------
    sample : Sample
    packs : sequence of Pack
    path : path-like
    dpi : int

    Returns
    -------
    Path
    """
    require("matplotlib", "render")
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    from .metrics import chord_lengths, lineal_path, two_point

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
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    return Path(path)


def plot_grains(sample, packs, path, *, refined=None, tables=None, dpi: int = 100) -> Path:
    """Write a PNG of histograms of each shape descriptor: the scan's distribution grains against the
    packs' grains away from the container wall, and the ``refined`` pack's when given. ``tables``: the
    `grainforge.mismatch.Defects` of the first pack and of the refined one (either may be None), whose
    descriptor tables are used instead of measuring those packs again.

    Parameters
    ----------
    sample : Sample
    packs : sequence of Pack
    path : path-like
    refined : Pack, optional
    tables : sequence of GrainTable, optional
        The packs' descriptors, if measured.
    dpi : int

    Returns
    -------
    Path
    """
    require("matplotlib", "render")
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    from .descriptors import describe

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
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    return Path(path)


def plot_defects(pack, defects, path, *, dpi: int = 100) -> Path:
    """Write a PNG: middle slices of the pack with its defective grains coloured by reason (shape: red,
    fused: blue, fragment: yellow; the others grey) beside the mismatch error map.

    Parameters
    ----------
    pack : Pack
    defects : Defects
    path : path-like
    dpi : int

    Returns
    -------
    Path
    """
    require("matplotlib", "render")
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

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
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    return Path(path)


def render_settled(bodies, container, path, *, window=(900, 900)) -> Path:
    """Write a PNG of the settled pack in 3D (pyvista off screen): every member sphere coloured by its
    body, the container's walls as a wireframe.

    Parameters
    ----------
    bodies : BodySet
    container : Container
    path : path-like
    window : (int, int)
        Pixels.

    Returns
    -------
    Path
    """
    pv = require("pyvista", "render")
    pts = pv.PolyData(np.asarray(bodies.centers, float))
    pts["radius"] = np.asarray(bodies.radii, float)
    rng = np.random.default_rng(5)
    pts["body"] = rng.permutation(len(bodies))[np.asarray(bodies.sphere_body)].astype(float)
    glyphs = pts.glyph(scale="radius", geom=pv.Sphere(radius=1.0, theta_resolution=12, phi_resolution=12), orient=False)
    faces = np.hstack([np.full((len(container.faces), 1), 3), container.faces]).ravel()
    walls = pv.PolyData(np.asarray(container.vertices, float), faces)
    plot = pv.Plotter(off_screen=True, window_size=window)
    plot.set_background("white")
    plot.add_mesh(glyphs, scalars="body", cmap="tab20", show_scalar_bar=False, smooth_shading=True)
    plot.add_mesh(walls, style="wireframe", color="gray", opacity=0.25)
    plot.camera_position = "xz"
    plot.camera.elevation = 20
    plot.camera.azimuth = 30
    plot.reset_camera()
    with atomic_path(path) as tmp:
        plot.screenshot(str(tmp) + ".png")
        os.replace(str(tmp) + ".png", tmp)
    plot.close()
    return Path(path)


def _warnings(summary: dict) -> list[str]:
    """What the page must say first: a run that did not settle, bodies outside, a porosity target missed, the
    segment stage's warnings."""
    out = list(summary.get("sample", {}).get("warnings", []))
    st = summary.get("settle", {})
    if st and not st.get("settled", True):
        out.append(f"the pack did NOT settle: {st.get('steps')} steps reached [settle] max_steps")
    if st and st.get("escaped"):
        out.append(f"{st['escaped']} bodies ended outside the container")
    if st and st.get("porosity_target") is not None and not st.get("porosity_reachable", True):
        out.append(
            f"the porosity target {st['porosity_target']:.4f} was not reached: the interior stands at "
            f"{st.get('porosity_reached', float('nan')):.4f}"
        )
    ck = summary.get("check", {})
    if ck and ck.get("pairs_over_tolerance"):
        out.append(f"{ck['pairs_over_tolerance']} body pairs overlap by more than the check's tolerance")
    return out


def write_report(
    folder,
    summary: dict,
    *,
    sample=None,
    packs=(),
    settled=None,
    flow=None,
    defects=None,
    refined=None,
    tradeoffs=None,
) -> Path:
    """Write ``folder/report.md`` and its pictures in ``folder/report/``: what the scene ran, every stage's
    error and seconds, statistics and grain shapes of scan and packs, the error map, permeability, the
    settled pack in 3D. Parts whose stage did not run are left out (the page says so). Returns the page.

    Parameters
    ----------
    folder : path-like
    summary : dict
        The run's summary.
    sample : Sample, optional
    packs : sequence of Pack
    settled : tuple, optional
        (bodies, container): the bodies at rest and their container.
    flow : dict, optional
    defects : Defects, optional
    refined : Pack, optional
    tradeoffs : path-like or dict, optional
        ``benchmarks/tradeoffs.py``'s JSON: the section "Error against run time" places this run on its curves.

    Returns
    -------
    Path
    """
    from .io.atomic import atomic_dir, write_text

    folder = Path(folder)
    figs: list[tuple[str, str, str]] = []  # (title, file, caption)
    with atomic_dir(folder / "report") as tmp:
        if sample is not None and sample.labels.ndim == 3:
            if packs:
                plot_statistics(sample, packs, tmp / "statistics.png")
                figs.append(
                    (
                        "Statistics of scan and pack",
                        "statistics.png",
                        "Two-point probability of the solid, lineal path of the void and chord lengths of both "
                        "phases, averaged over the three axes, up to three median grain diameters."
                        + (
                            f" {len(packs)} realizations of the pack (the generate stage's seed and the next "
                            f"ones): their range (band) and mean."
                            if len(packs) > 1
                            else ""
                        ),
                    )
                )
                plot_grains(
                    sample,
                    packs,
                    tmp / "grains.png",
                    refined=refined[0] if refined is not None else None,
                    tables=(defects, refined[1] if refined is not None else None),
                )
                figs.append(
                    (
                        "Grain sizes and shapes",
                        "grains.png",
                        "The scan's distribution grains (grey) against the pack's grains away from the wall"
                        + (", as generated (orange) and refined (green)." if refined is not None else "."),
                    )
                )
                plot_pack(sample, packs[0], tmp / "pack.png")
                figs.append(
                    (
                        "Scan and pack",
                        "pack.png",
                        "Scan, pack and the seam cost of the pack (where patches disagreed), grains cut by a "
                        "seam or the wall outlined.",
                    )
                )
                if defects is not None:
                    plot_defects(packs[0], defects, tmp / "error_map.png")
                    figs.append(
                        (
                            "Error map and defective grains",
                            "error_map.png",
                            "The mismatch stage's defective grains by reason and its error map, before "
                            "refinement." + ("" if refined else " No refine stage ran: no 'after' map."),
                        )
                    )
                if refined is not None:
                    plot_defects(refined[0], refined[1], tmp / "error_map_after.png")
                    figs.append(
                        (
                            "After refinement",
                            "error_map_after.png",
                            "The refined pack's defective grains by reason (the same tests as before).",
                        )
                    )
        if settled is not None:
            bodies, container = settled
            try:
                render_settled(bodies, container, tmp / "settled_3d.png")
                figs.append(
                    (
                        "The settled pack",
                        "settled_3d.png",
                        f"{len(bodies)} bodies as their member spheres, in the container (wireframe).",
                    )
                )
            except (RuntimeError, OSError, MissingDependencyError) as exc:  # no off-screen OpenGL, or no pyvista
                figs.append(("The settled pack", "", f"not rendered: {type(exc).__name__}: {exc}"))
        gen = summary.get("generate", {})
        if packs and "container_voxels" not in gen:  # a generate stage cached without it: its pack says it
            gen = {**gen, "container_voxels": int(packs[0].mask.sum()), "ndim": int(packs[0].labels.ndim)}
        time_lines = _tradeoff_section({**summary, "generate": gen} if gen else summary, tradeoffs, tmp)
    lines = [
        f"# grainforge report: {Path(summary.get('scene') or 'scene').name}",
        "",
        f"grainforge {summary.get('grainforge')}; stages run: {', '.join(summary.get('plan', []))}.",
        "",
    ]
    warnings = _warnings(summary)
    if warnings:
        lines += ["## Warnings", ""] + [f"- **{w}**" for w in warnings] + [""]
    region = summary.get("sample", {}).get("region")
    if region:
        lines += [f"The sample's region: {region['how']} ({region['fraction']:.1%} of the image).", ""]
    lines += [
        "## Every stage: its error and its seconds",
        "",
        "| stage | seconds | cached | error |",
        "|---|---|---|---|",
    ]
    for stage in summary.get("plan", []):
        s = summary.get(stage, {})
        errs = [
            f"{label} {_fmt(summary.get(g, {}).get(k))}"
            for g, k, label in STAGE_ERRORS.get(stage, [])
            if k in summary.get(g, {})
        ]
        lines.append(f"| {stage} | {s.get('seconds', float('nan')):.1f} | {s.get('cached')} | {'; '.join(errs)} |")
    st = summary.get("settle", {})
    if "porosity_interior" in st:
        rows = [
            ("porosity, interior", "porosity_interior", "porosity_interior_generated"),
            ("porosity, wall zone (one d_eq)", "porosity_wall", "porosity_wall_generated"),
            ("coordination number, interior (voxel faces)", "coordination_voxel_faces", "coordination_generated"),
            ("coordination number, interior (sphere overlaps)", "coordination", None),
            ("fabric anisotropy, interior", "fabric_anisotropy", "fabric_anisotropy_generated"),
        ]
        lines += [
            "",
            "## The DEM sample",
            "",
            f"Settled from the {st.get('start', '?')} start in {st.get('steps')} steps "
            f"({'settled' if st.get('settled') else 'NOT settled'}); the interior is the largest box inside the "
            "container, one mean d_eq above the floor to one below the pack's top; contacts: grains sharing a voxel "
            "face (both packs as voxels), or bodies whose member spheres overlap (the engine's contacts).",
            "",
            "| measure | settled | as generated |",
            "|---|---|---|",
        ]

        def f(key):
            return "-" if st.get(key) is None else _fmt(st.get(key))

        lines += [f"| {label} | {f(a)} | {f(b)} |" for label, a, b in rows]
        lines += [
            f"| S2 error of the interior against the scan | {f('s2_max_abs_error')} | |",
            f"| move from the generated pose / d_eq (median, p95) | {f('displacement_median_over_deq')}, "
            f"{f('displacement_p95_over_deq')} | |",
            f"| deepest overlap / d_eq (at the start, settled) | {f('initial_penetration_over_deq')}, "
            f"{f('final_penetration_over_deq')} | |",
        ]
        if st.get("porosity_target") is not None:
            lines += [
                "",
                f"Porosity target {st['porosity_target']:.4f}: the interior reached {st['porosity_reached']:.4f} "
                f"({'within' if st.get('porosity_reachable') else 'NOT within'} the tolerance) with deposition "
                f"friction {st['deposition_friction']:.3g}, the material's restored after; pours (deposition "
                "friction: interior porosity): "
                + ", ".join(f"{mu:.3g}: {q:.4f}" for mu, q in st.get("porosity_tries", [])),
            ]
    if flow is not None:
        which = {"refined": "refined ", "pack": "generated "}.get(flow.get("source"), "")
        lines += [
            "",
            "## Permeability",
            "",
            f"Method: {flow['method']}; voxels of {flow['unit_m']:g} m; the {which}pack's "
            f"largest box inside its container, {' x '.join(map(str, flow['pack_box']))} voxels, against the "
            f"scan's largest box inside its region, "
            f"{' x '.join(map(str, flow.get('scan_box', flow['scan_shape'])))}.",
            "",
            "| axis | k scan, m^2 | k pack, m^2 | pack / scan - 1 | spread of the scan's sub-volumes (cv) |",
            "|---|---|---|---|---|",
        ]
        for a in [a for a in ("z", "y", "x") if a in flow["k_scan"]]:
            cv = flow.get("k_scan_cv", {}).get(a)
            lines.append(
                f"| {a} | {flow['k_scan'][a]:.3g} | {flow['k_pack'][a]:.3g} | "
                f"{_fmt(flow['k_rel_error'][a])} | {'' if cv is None else f'{cv:.3f}'} |"
            )
        if flow.get("k_settled"):
            k, rel = flow["k_settled"], flow["k_settled_rel_error"]
            lines += [
                "",
                f"The settled pack's interior ({' x '.join(map(str, flow['settled_box']))} voxels, porosity "
                f"{_fmt(flow.get('porosity_settled'))}): k "
                + ", ".join(f"{a} {k[a]:.3g} m^2 ({_fmt(rel[a])} against the scan)" for a in ("z", "y", "x") if a in k)
                + ".",
            ]
    lines += time_lines
    for title, name, caption in figs:
        lines += ["", f"## {title}", ""]
        if name:
            lines.append(f"![{title}](report/{name})")
            lines.append("")
        lines.append(caption)
    return write_text(folder / "report.md", "\n".join(lines) + "\n")


# ----------------------------------------------------------------------------------------------
# error against run time
# ----------------------------------------------------------------------------------------------
#: Per stage, the error and the cost the tradeoff curves plot (`benchmarks/tradeoffs.py` writes the curves):
#: (error key, error label, cost label). The cost is normalised by the stage's work so that a scene of
#: another size can be placed on the curve; ``scene_tradeoffs`` reads the same two numbers from a summary.
TRADEOFF_AXES = {
    "generate": ("s2_max_abs_error", "largest S2 difference", "seconds per million container voxels"),
    "generate_2d": ("s2_max_abs_error", "largest S2 difference", "seconds per million container pixels"),
    "refine": ("defective_after", "defective share after", "seconds per grain of the pack"),
    "bodies": ("imprecision_median", "1 - clump precision (median)", "seconds per grain"),
    "settle": ("max_penetration_over_deq", "deepest overlap / d_eq", "steps"),
    "flow": ("k_error", "|k / k(finest) - 1| or k spread (cv)", "seconds"),
}


def scene_tradeoffs(summary: dict) -> dict:
    """Where a scene's run sits on the tradeoff curves: per stage that ran, its normalised cost and its error
    (the axes of `TRADEOFF_AXES`; the flow stage gives no error against a finer method, so none is placed).

    Parameters
    ----------
    summary : dict
        A run's ``summary.json``.

    Returns
    -------
    dict
        ``{stage: {"cost": float, "error": float, "seconds": float}}`` for the stages whose figures are present.
    """

    def point(seconds, work, error):
        return {"cost": seconds / work, "error": error, "seconds": seconds}

    out = {}
    gen, pack = summary.get("generate", {}), summary.get("pack", {})
    if gen.get("container_voxels") and "s2_max_abs_error" in pack and "simulation_seconds" in gen:
        name = "generate_2d" if gen.get("ndim") == 2 else "generate"
        out[name] = point(gen["simulation_seconds"], gen["container_voxels"] / 1e6, pack["s2_max_abs_error"])
    ref = summary.get("refine", {})
    if ref.get("grains_before") and "defective_after" in ref and "refine_seconds" in ref:
        out["refine"] = point(ref["refine_seconds"], ref["grains_before"], ref["defective_after"])
    bod = summary.get("bodies", {})
    if bod.get("count") and "precision_median" in bod and "seconds" in bod:
        out["bodies"] = point(bod["seconds"], bod["count"], 1.0 - bod["precision_median"])
    st, ck = summary.get("settle", {}), summary.get("check", {})
    if "steps" in st and "max_penetration_over_deq" in ck:  # the cost is the steps themselves
        out["settle"] = {
            "cost": float(st["steps"]),
            "error": ck["max_penetration_over_deq"],
            "seconds": st.get("seconds"),
        }
    return {k: v for k, v in out.items() if all(np.isfinite(float(x)) for x in (v["cost"], v["error"]))}


#: Labels of the errors the tradeoff points hold (`benchmarks/tradeoffs.py`).
TRADEOFF_LABELS = {
    "porosity_error": "|porosity - the scan's|",
    "ks_sphericity": "KS sphericity",
    "ks_volume": "KS volume",
    "ks_circularity": "KS circularity",
    "ks_area": "KS area",
    "imprecision_p05": "1 - clump precision (5th percentile)",
    "inertia_error_p95": "inertia error (95th percentile)",
    "dem_cost": "DEM cost: spheres per grain / (r_min / r_eq)",
    "porosity_change": "|porosity - the most careful setting's|",
    "steps": "steps",
}


def _tradeoff_section(summary: dict, tradeoffs, folder: Path) -> list[str]:
    """The page's "Error against run time": each stage's seconds and error, and the figure of this run on the
    benchmark's curves (``folder/tradeoffs.png``) when ``tradeoffs`` is given."""
    import json

    here = scene_tradeoffs(summary)
    if not here:
        return []
    lines = [
        "",
        "## Error against run time",
        "",
        "| stage | seconds | cost | error |",
        "|---|---|---|---|",
    ]
    for stage, p in here.items():
        _, err_label, cost_label = TRADEOFF_AXES[stage]
        lines.append(
            f"| {stage} | {_fmt(p['seconds'])} | {p['cost']:.4g} {cost_label} | {p['error']:.4g} ({err_label}) |"
        )
    curves = tradeoffs
    if curves is not None and not isinstance(curves, dict):
        curves = json.loads(Path(curves).read_text())
    drawn = [s for s in here if curves and curves.get("stages", {}).get(s, {}).get("knobs")]
    if not drawn:
        lines += ["", "No benchmark curves to place this run on: run `python benchmarks/tradeoffs.py` in a checkout."]
        return lines
    plot_tradeoffs(curves, folder / "tradeoffs.png", stages=drawn, scene=here, x="cost")
    lines += [
        "",
        "![error against run time](report/tradeoffs.png)",
        "",
        f"This run (red star) on the curves of `{curves.get('command', 'benchmarks/tradeoffs.py')}` "
        f"({curves.get('date', '?')}, {curves.get('machine', '?')}; on the bundled scan, each stage's knob swept, "
        "the default ringed). Costs are normalised by each stage's work so that a pack of another size can be "
        "placed (settle: steps, which grow with the pack's height); a machine of another speed shifts the star "
        "sideways.",
    ]
    return lines


def plot_tradeoffs(
    curves: dict, path, *, stages=None, errors=None, scene=None, x: str = "seconds", dpi: int = 100
) -> Path:
    """Error against run time: one panel per stage and error, one line per knob, each point labelled by its
    setting, the default ringed; with ``scene``, the scene's own run as a red star.

    Parameters
    ----------
    curves : dict
        ``benchmarks/tradeoffs.py``'s JSON: ``{"stages": {stage: {"knobs": [{"knob", "default", "points":
        [{"setting", "seconds", "cost", "errors"}]}]}}}``.
    path : path-like
        The PNG.
    stages : sequence of str, optional
        The stages to draw (default: all in ``curves`` with points).
    errors : dict, optional
        ``{stage: [error key, ...]}``: a panel each (default: the stage's error of `TRADEOFF_AXES`).
    scene : dict, optional
        `scene_tradeoffs` of a run: placed on its stage's panel of the `TRADEOFF_AXES` error.
    x : {"seconds", "cost"}
        The horizontal axis: the benchmark's seconds, or the cost normalised by the stage's work.
    dpi : int

    Returns
    -------
    Path
    """
    require("matplotlib", "render")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    all_stages = curves.get("stages", {})
    names = [s for s in (stages or all_stages) if s in all_stages and all_stages[s].get("knobs")]
    panels = [(st, k) for st in names for k in (errors or {}).get(st, [TRADEOFF_AXES[st][0]])]
    if not panels:
        raise ValueError("no stage with tradeoff points to draw")
    cols = min(len(panels), 3)
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.8 * rows), squeeze=False)
    for ax in axes.flat[len(panels) :]:
        ax.set_visible(False)
    for ax, (stage, err_key) in zip(axes.flat, panels):
        primary, primary_label, cost_label = TRADEOFF_AXES[stage]
        for knob in all_stages[stage]["knobs"]:
            pts = [p for p in knob["points"] if np.isfinite(p["errors"].get(err_key, np.nan))]
            if not pts:
                continue
            xs = np.array([p[x] for p in pts], float)
            ys = np.array([p["errors"][err_key] for p in pts], float)
            order = np.argsort(xs)
            (line,) = ax.plot(xs[order], ys[order], "o-", ms=4, label=knob["knob"])
            for p, xv, yv in zip(pts, xs, ys):
                ax.annotate(str(p["setting"]), (xv, yv), textcoords="offset points", xytext=(3, 3), fontsize=7)
                if p.get("default"):
                    ax.plot([xv], [yv], "o", ms=11, mfc="none", mec=line.get_color(), mew=1.5)
        if scene and stage in scene and err_key == primary:
            s = scene[stage]
            ax.plot([s["cost"]], [s["error"]], "r*", ms=14, label="this scene")
        ax.set_title(stage, fontsize=10)
        ax.set_xlabel(cost_label if x == "cost" else "seconds (this benchmark)")
        ax.set_ylabel(primary_label if err_key == primary else TRADEOFF_LABELS.get(err_key, err_key))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("error against run time (ringed: the default)", fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return Path(path)
