"""Figures of the scan and of a generated pack: the sample slice with its region, wall and trend; scan against pack."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..io.images import is_binary
from .figure import pyplot, save_png

__all__ = ["plot_sample", "plot_pack"]


def label_colours(n: int, rng=0) -> np.ndarray:
    """n + 1 RGB colours: black for void, then shuffled distinct hues so neighbours differ."""
    import matplotlib

    cmap = matplotlib.colormaps["hsv"]
    hues = np.random.default_rng(rng).permutation(n) / max(n, 1)
    colours = np.zeros((n + 1, 3))
    colours[1:] = cmap(hues)[:, :3] * 0.85 + 0.15
    return colours


def _grey_histogram(ax, sample, image, thresholds) -> None:
    """The grey values in the sample's region, as scanned and with the trend divided out, and the thresholds."""
    region = getattr(sample, "region", None)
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


def plot_sample(sample, path: str | os.PathLike, *, image=None, index: int | None = None, dpi: int = 110) -> Path:
    """Write a PNG: a slice (axis 0) of the scan and of its labels, and histograms of grain shape.

    Grains cut by the image border are drawn darker; histograms use the distribution's grains
    (border-cut ones left out unless the sample includes them).

    Parameters
    ----------
    sample : grainforge.sample.Sample
        The scan's grains and their joint shape distribution.
    path : path-like
        Where the PNG goes (written atomically).
    image : grainforge.io.Image or ndarray, optional
        The grey scan, shown beside the labels when given.
    index : int, optional
        Slice along axis 0 for 3D samples; the middle one by default.
    dpi : int
        The PNG's resolution, dots per inch.

    Returns
    -------
    Path
    """
    plt = pyplot()

    labels = sample.labels
    grey = None if image is None else np.asarray(getattr(image, "data", image))
    if labels.ndim == 3:
        index = labels.shape[0] // 2 if index is None else int(index)
        if not 0 <= index < labels.shape[0]:
            from ..errors import InputError

            raise InputError(f"[report] slice = {index} is outside the scan's slices 0..{labels.shape[0] - 1}")
        sl = labels[index]
        grey = None if grey is None else grey[index]
        where = f"slice z={index}"
    else:
        sl = labels
        where = "image"
    n = int(labels.max())
    colours = label_colours(n)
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
    if show_hist:
        _grey_histogram(fig.add_subplot(grid[1, 0]), sample, image, thresholds)
    rows = sample.distribution_rows
    for j, name in enumerate(panels):
        ax = fig.add_subplot(grid[1, j + show_hist])
        v = np.asarray(sample.table[name], float)[rows]
        v = v[np.isfinite(v)]
        ax.hist(v, bins=min(30, max(5, len(v) // 6)), color="#4a7ab5", edgecolor="white", linewidth=0.5)
        ax.axvline(np.median(v), color="#c0392b", lw=1)
        ax.set_title(f"{name.replace('_', ' ')}\nmedian {np.median(v):.3g}, n={len(v)}", fontsize=9)
        ax.tick_params(labelsize=8)
    return save_png(fig, path, dpi)


def _applied_trend(meta: dict):
    """The intensity trend a sample's segmentation divided out (`grainforge.grey.Trend`), or None."""
    d = meta.get("trend")
    if not d or not d.get("applied"):
        return None
    from ..grey import Trend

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
        The scan's grains and their joint shape distribution.
    pack : Pack
        The generated pack.
    path : path-like
        Where the file is written (the old one stays whole until the new one is complete).
    dpi : int
        The PNG's resolution, dots per inch.

    Returns
    -------
    Path
    """
    plt = pyplot()
    from skimage.segmentation import find_boundaries

    scan, lab = sample.labels, pack.labels
    if lab.ndim == 2:
        views = [("image", lambda a: a)]
    else:
        views = [("z = middle", lambda a: a[a.shape[0] // 2]), ("y = middle", lambda a: a[:, a.shape[1] // 2])]
    fig, axes = plt.subplots(len(views), 3, figsize=(14, 4.6 * len(views)), squeeze=False, constrained_layout=True)
    cs = label_colours(int(scan.max()), rng=1)
    cp = label_colours(int(lab.max()), rng=2)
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
    return save_png(fig, path, dpi)
