"""Report stage: pictures a person reads instead of tables.

For now: one figure of a segmented sample (the grey slice's labels, border grains marked, and the
histograms of the shape descriptors). matplotlib is imported here only (extra ``render``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import require
from .io.atomic import atomic_path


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
            raise ValueError(f"slice index {index} outside 0..{labels.shape[0] - 1}")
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
    ncol = max(len(panels), 2)
    fig = plt.figure(figsize=(2.9 * ncol, 8.2), constrained_layout=True)
    grid = fig.add_gridspec(2, ncol, height_ratios=[1.9, 1])
    sp = sample.spacing[-2:]
    extent = (0, sl.shape[1] * sp[1], sl.shape[0] * sp[0], 0)
    half = ncol // 2
    if grey is not None:
        ax = fig.add_subplot(grid[0, :half])
        ax.imshow(grey, cmap="gray", interpolation="nearest", extent=extent)
        ax.set_title(f"scan, {where}", fontsize=10)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax = fig.add_subplot(grid[0, half:])
    else:
        ax = fig.add_subplot(grid[0, :])
    ax.imshow(rgb, interpolation="nearest", extent=extent)
    ax.set_title(f"labels, {where}: {sample.n_grains} grains, "
                 f"{sample.border_grains} cut by the border (darker)", fontsize=10)
    ax.set_xlabel("x")
    rows = sample.distribution_rows
    for j, name in enumerate(panels):
        ax = fig.add_subplot(grid[1, j])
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


def plot_pack(sample, pack, path: str | os.PathLike, *, dpi: int = 110) -> Path:
    """Write a PNG: slices of the scan and of the generated pack side by side (horizontal and
    vertical), and the pack's seam map with the grains cut by seams or the wall outlined."""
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
        a[2].set_title(f"seam cost; cut grains outlined ({int(pack.seam_cut.sum())} by seams, "
                       f"{int(pack.wall_cut.sum())} by the wall)", fontsize=9)
        for ax in a:
            ax.set_xticks([])
            ax.set_yticks([])
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    return Path(path)


def plot_settled(voxels, container, spacing, path: str | os.PathLike, *, history=None, title: str = "",
                 dpi: int = 110) -> Path:
    """Write a PNG of a settled pack: a vertical slice through the container's axis and a horizontal
    one at a third of the pack's height (grains coloured, the container's walls drawn), and the
    engine's unbalanced force and kinetic energy against steps."""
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
        ax[1].plot(container.origin[0] + container.size[0] * np.cos(t), container.origin[1] + container.size[0] * np.sin(t),
                   "w-", lw=1.5)
    ax[1].set_title(f"horizontal slice at z = {lo[2] + (k + 0.5) * sp[0]:.3g}", fontsize=10)
    ax[1].set_aspect("equal")
    if history:
        steps = np.asarray(history.get("step", []), float)
        for key, style in (("unbalanced", "-"), ("kinetic", "--")):
            vals = np.array([np.nan if v is None else v for v in history.get(key, [])], float)
            if vals.size:
                ax[2].semilogy(steps[:vals.size], vals, style, label=key)
        ax[2].set_xlabel("step")
        ax[2].set_title("settling: unbalanced force, kinetic energy / (M g d)", fontsize=10)
        ax[2].legend(fontsize=9)
    if title:
        fig.suptitle(title, fontsize=11)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    return Path(path)
