"""Figures of the settled pack: its settling curves and slices, the wall profile, the bodies in 3D."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import require
from ..io.atomic import atomic_path
from .figure import pyplot, save_png
from .scan import label_colours

__all__ = ["plot_wall_profile", "plot_settled", "render_settled"]


def plot_wall_profile(profile: dict, path: str | os.PathLike, *, dpi: int = 110) -> Path:
    """Write a PNG of porosity against distance from the container's side wall (in mean equivalent
    diameters), settled and, when measured, as generated (`grainforge.settle.wall_profile`).

    Parameters
    ----------
    profile : dict
        ``distance_over_deq``, ``porosity_settled`` and optionally ``porosity_generated`` arrays.
    path : path-like
        Where the file is written (the old one stays whole until the new one is complete).
    dpi : int
        The PNG's resolution, dots per inch.

    Returns
    -------
    Path
    """
    plt = pyplot()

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
    return save_png(fig, path, dpi)


def plot_settled(
    voxels, container, spacing, path: str | os.PathLike, *, history=None, title: str = "", dpi: int = 110
) -> Path:
    """Write a PNG of a settled pack: a vertical slice through the container's axis and a horizontal
    one at a third of the pack's height (grains coloured, the container's walls drawn), and the
    engine's unbalanced force and kinetic energy against steps.

    Parameters
    ----------
    voxels : ndarray of int, (z, y, x)
        The settled pack as labels on the container's box.
    container : Container
        The container.
    spacing : sequence of 3 float
        Voxel size per axis (z, y, x).
    path : path-like
        Where the file is written (the old one stays whole until the new one is complete).
    history : dict, optional
        The engine's settled-test history.
    title : str
        The figure's title.
    dpi : int
        The PNG's resolution, dots per inch.

    Returns
    -------
    Path
    """
    plt = pyplot()

    sp = np.broadcast_to(np.asarray(spacing, float), (3,))
    lo = container.bounds[0]
    n = voxels.shape
    colours = label_colours(int(voxels.max()), rng=3)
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
    return save_png(fig, path, dpi)


def render_settled(bodies, container, path, *, window=(900, 900)) -> Path:
    """Write a PNG of the settled pack in 3D (pyvista off screen): every member sphere coloured by its
    body, the container's walls as a wireframe.

    Parameters
    ----------
    bodies : BodySet
        The DEM bodies.
    container : Container
        The container.
    path : path-like
        Where the file is written (the old one stays whole until the new one is complete).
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
