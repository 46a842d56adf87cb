"""The part of a scan that is sample: the whole image, a box, a cylinder along axis 0, or a mask.

A lab CT scan rarely is sample to its edges: a core or a tube of material sits in a square field of
view with background (and often a container wall) around it, and crops leave blank frames. Grains that
touch the region's boundary are cut grains (out of the shape distribution, like grains the image faces
cut), and every statistic of the scan (solid fraction, S2, the training windows of the generation, the
flow stage's sub-volume) is taken inside it.

``find_region`` ("auto") finds the sample from its texture: inside, grains and pores alternate, so a
voxel's grey values vary along the cylinder's axis (3D: the standard deviation of each column along
axis 0) or across a small window (2D); outside, background and a container wall hold one grey value
up to noise. The low-texture part that touches the image's edges is the outside. It is accepted as a
blank frame (whole rows, columns or slices at the edges) or as a cylinder (the inside fits a disk,
whose radius is refined on the radial profile of the texture to a fraction of a voxel); anything else
leaves the whole image as sample, and the summary says what was seen.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi

from .errors import InputError

log = logging.getLogger(__name__)

__all__ = ["Region", "find_region", "make_region", "cut_flags", "KINDS"]

#: the region specifications a scene accepts (besides a mask file and the box / cylinder tables)
KINDS = ("all", "auto")
#: grains with a voxel this close (voxels) to the region's outside are cut by it
CUT_REACH = 2
#: auto: texture outside over texture inside below this ratio is background
CONTRAST = 0.35
#: auto: the inside must cover a disk this well (intersection over union) to be a cylinder
DISK_IOU = 0.9
#: auto: a texture ratio up to this is background too where the inside fits a disk this well
CONTRAST_DISK, DISK_IOU_WEAK = 0.6, 0.97


@dataclass(frozen=True, repr=False, eq=False)
class Region:
    """The sample's part of an image.

    Attributes
    ----------
    mask : ndarray of bool, the image's shape
        True inside the sample.
    kind : {"all", "box", "cylinder", "mask"}
        How the region is described.
    how : str
        One sentence on how it was found or given (for the summary and the sample figure).
    params : dict
        ``box``: ``lo`` and ``hi`` per axis (voxels, ``hi`` exclusive); ``cylinder``: ``centre`` (y, x, in
        voxels), ``radius`` (voxels), ``z`` (first and last-plus-one slice, 3D), and ``wall`` (the inner
        and outer radius of a bright ring around it) when one was seen.
    """

    mask: np.ndarray
    kind: str
    how: str
    params: dict = field(default_factory=dict)

    @property
    def fraction(self) -> float:
        """Share of the image's voxels inside the region."""
        return float(self.mask.mean())

    @property
    def is_all(self) -> bool:
        return self.kind == "all"

    def summary(self) -> dict:
        """JSON-ready description: kind, how, the share of the image, and the shape's parameters."""
        out = {"kind": self.kind, "how": self.how, "fraction": self.fraction}
        out.update(
            {
                k: (np.asarray(v).tolist() if isinstance(v, (tuple, list, np.ndarray)) else v)
                for k, v in self.params.items()
            }
        )
        return out

    def __repr__(self) -> str:
        return f"Region(kind={self.kind!r}, fraction={self.fraction:.3f}, {self.params})"


def _everything(shape, how="the whole image") -> Region:
    return Region(np.ones(shape, bool), "all", how)


def disk_mask(shape, centre, radius) -> np.ndarray:
    """Boolean 2D image: pixel centres within ``radius`` of ``centre`` (y, x)."""
    yy, xx = np.ogrid[: shape[0], : shape[1]]
    return (yy - centre[0]) ** 2 + (xx - centre[1]) ** 2 <= radius**2


def _cylinder(shape, centre, radius, z=None, how="", wall=None) -> Region:
    disk = disk_mask(shape[-2:], centre, radius)
    if len(shape) == 3:
        z = (0, shape[0]) if z is None else (int(z[0]), int(z[1]))
        mask = np.zeros(shape, bool)
        mask[z[0] : z[1]] = disk
    else:
        mask = disk
    params = {"centre": [float(centre[0]), float(centre[1])], "radius": float(radius)}
    if len(shape) == 3:
        params["z"] = list(z)
    if wall is not None:
        params["wall"] = [float(wall[0]), float(wall[1])]
    if not mask.any():
        raise InputError(
            f"region: the cylinder (centre {tuple(params['centre'])}, radius {radius}) holds no voxel "
            f"of the {shape} image: give a centre (y, x) and radius in voxels inside the image"
        )
    return Region(mask, "cylinder", how, params)


def _box(shape, lo, hi, how="") -> Region:
    mask = np.zeros(shape, bool)
    mask[tuple(slice(a, b) for a, b in zip(lo, hi))] = True
    return Region(mask, "box", how, {"lo": [int(v) for v in lo], "hi": [int(v) for v in hi]})


# ----------------------------------------------------------------------------------------------
# auto
# ----------------------------------------------------------------------------------------------
def texture(image: np.ndarray, window: int = 3) -> np.ndarray:
    """The texture map the region is found on, float64 of the image's last two axes.

    3D: the standard deviation of each column along axis 0; 2D: the standard deviation in a square window.

    Parameters
    ----------
    image : ndarray, 2D or 3D
        The scan.
    window : int
        2D: the window's side, pixels.

    Returns
    -------
    ndarray of float64
    """
    g = np.asarray(image, np.float64)
    if g.ndim == 3:
        return g.std(axis=0)
    m = ndi.uniform_filter(g, window, mode="reflect")
    m2 = ndi.uniform_filter(g * g, window, mode="reflect")
    return np.sqrt(np.maximum(m2 - m * m, 0.0))


def _chord(g: np.ndarray) -> int:
    """The mean chord of the image's Otsu phases along its rows and columns, pixels (odd, 5 to 31)."""
    from skimage.filters import threshold_otsu

    b = g > threshold_otsu(g)
    runs = [b.size / max(np.count_nonzero(np.diff(a.astype(np.int8), axis=1)), 1) for a in (b, b.T)]
    return int(min(max(2 * (int(np.mean(runs)) // 2) + 1, 5), 31))


def _disk_fit(mask: np.ndarray):
    """The disk of a 2D mask's area about its centroid: (centre, radius, disk, intersection over union)."""
    c = ndi.center_of_mass(mask)
    r = float(np.sqrt(mask.sum() / np.pi))
    disk = disk_mask(mask.shape, c, r)
    return c, r, disk, float((mask & disk).sum() / max((mask | disk).sum(), 1))


def _disk_like(outside: np.ndarray) -> bool:
    """Whether the inside of ``outside`` (holes filled, largest part) is a disk to `DISK_IOU_WEAK`."""
    inside = _largest(ndi.binary_fill_holes(~outside))
    return bool(inside.any()) and _disk_fit(inside)[3] >= DISK_IOU_WEAK


def _outside_low(tex: np.ndarray) -> tuple[np.ndarray, float]:
    """Low-texture pixels connected to the image's edges, and the outside/inside texture ratio."""
    from skimage.filters import threshold_otsu

    if np.ptp(tex) == 0:
        return np.zeros(tex.shape, bool), 1.0
    t = float(threshold_otsu(tex))
    low = tex <= t
    low = ndi.binary_opening(low, iterations=1)
    lab, n = ndi.label(low)
    edge = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    outside = np.isin(lab, edge[edge > 0])
    if not outside.any() or outside.all():
        return outside, 1.0
    ratio = float(np.median(tex[outside]) / max(np.median(tex[~outside]), 1e-300))
    return outside, ratio


def _edge_run(rows: np.ndarray) -> tuple[int, int]:
    """First and last-plus-one index of the False run between the leading and trailing True runs."""
    idx = np.flatnonzero(~rows)
    if idx.size == 0:
        return 0, 0
    return int(idx[0]), int(idx[-1]) + 1


def _radial_radius(tex: np.ndarray, centre, r0: float) -> float:
    """The radius where the radial mean profile of ``tex`` about ``centre`` crosses halfway between its
    inside and outside levels, searched near ``r0`` (linear interpolation between unit bins)."""
    prof = _radial_profile(tex, centre)
    n = len(prof)
    inside = float(np.median(prof[: max(int(0.8 * r0), 1)]))
    out_bins = prof[min(int(r0) + 3, n - 1) : min(int(r0) + 12, n)]
    outside = float(np.median(out_bins)) if out_bins.size else float(prof[-1])
    half = 0.5 * (inside + outside)
    lo = max(int(r0 - 6), 1)
    hi = min(int(r0 + 6), n - 1)
    for r in range(hi, lo - 1, -1):  # the outermost bin above half, then interpolate to the next
        if prof[r] > half:
            nxt = prof[r + 1] if r + 1 < n else outside
            frac = (prof[r] - half) / max(prof[r] - nxt, 1e-300)
            # a bin whose centre lies on the edge holds half inside: the edge is where the profile,
            # interpolated between bin centres, crosses half
            return float(r + min(frac, 1.0))
    return float(r0)


def _constant_crop(g: np.ndarray) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Per axis, the first and last-plus-one index between the leading and trailing hyperplanes that
    hold one value (a blank frame: crop padding, an empty border)."""
    lo, hi = [], []
    for ax in range(g.ndim):
        moved = np.moveaxis(g, ax, 0).reshape(g.shape[ax], -1)
        constant = moved.min(axis=1) == moved.max(axis=1)
        a, b = _edge_run(constant)
        lo.append(a)
        hi.append(b)
    return tuple(lo), tuple(hi)


def find_region(image) -> Region:
    """Find the sample's part of an image: a blank frame, a cylindrical field of view or the whole image.

    First the blank frame: whole rows, columns and slices at the image's edges that hold one value.
    Inside it, the texture (`texture`): flat slices at the ends of axis 0, then a flat background at the
    edges of the cross-section, accepted as a frame (whole rows and columns) or as a cylinder (a disk fit).

    Parameters
    ----------
    image : ndarray, 2D or 3D
        The scan (grey or binary). A cylinder is searched for along axis 0.

    Returns
    -------
    Region
        ``kind`` is "all", "box" or "cylinder"; ``how`` says what was seen.
    """
    data = np.asarray(image)
    shape = data.shape
    if data.ndim not in (2, 3):
        raise InputError(f"region: the image must be 2D or 3D, got shape {shape}")
    lo, hi = _constant_crop(data)
    if any(b - a < 2 for a, b in zip(lo, hi)):
        return _everything(shape, "the whole image (it holds no part that is not one grey value)")
    cropped = tuple(lo) != (0,) * data.ndim or tuple(hi) != shape
    sub = data[tuple(slice(a, b) for a, b in zip(lo, hi))].astype(np.float64)
    frame = (
        (
            "a blank frame (one grey value) outside "
            + ", ".join(f"{a}..{b - 1}" for a, b in zip(lo, hi))
            + " along the axes"
        )
        if cropped
        else ""
    )
    kind, params, how = _find(sub, lo)
    if kind == "all":
        if cropped:
            return _box(shape, lo, hi, frame)
        return _everything(shape, how)
    how = how + (f"; inside {frame}" if cropped else "")
    if kind == "box":
        return _box(shape, params["lo"], params["hi"], how)
    return _cylinder(shape, params["centre"], params["radius"], params.get("z"), how, params.get("wall"))


def _find_cylinder(g, inside, tex, off, z: tuple, ratio: float):
    """A cylindrical field of view along axis 0 in the block ``g`` (its inside a disk), with the container
    wall left out where there is one: (kind, parameters in image voxels, how), or None when the inside is not
    a disk. ``z``: the slices' range in the image and the words saying it."""
    zfull, zinfo = z
    (cy, cx), r0, disk0, iou = _disk_fit(inside)
    if iou < DISK_IOU or (~disk0).mean() <= 0.01:
        return None
    cy, cx = _outer_centre(g, (cy, cx), r0)
    wall = _wall(g, (cy, cx), r0)
    if wall is not None:
        r = wall[0]
    elif g.ndim == 3:
        r = _radial_radius(tex, (cy, cx), r0)
    else:
        # 2D: a window's texture spills a voxel past the edge; the share of bright (grain) pixels
        # per radius does not (grains inside, background outside)
        from skimage.filters import threshold_otsu

        bright = (g > threshold_otsu(g[inside])).astype(np.float64)
        r = _radial_radius(bright, (cy, cx), r0)
    cy, cx = cy + off[-2], cx + off[-1]
    how = (
        f"a cylindrical field of view along axis 0: centre (y, x) = ({cy:.1f}, {cx:.1f}), radius {r:.1f} "
        f"voxels{zinfo} (flat background outside, texture ratio {ratio:.2f}; disk fit {iou:.3f})"
    )
    if wall is not None:
        how += (
            f"; a container wall ({_wall_word(g, (cy - off[-2], cx - off[-1]), r0, wall[2])}) from radius "
            f"{wall[0]:.1f} to {wall[1]:.1f} left out"
        )
        wall = wall[:2]
    return "cylinder", {"centre": (cy, cx), "radius": r, "z": zfull, "wall": wall}, how


def _find(g: np.ndarray, offset) -> tuple[str, dict, str]:
    """`find_region` on a block with no blank frame whose first voxel is ``offset`` in the image:
    (kind, parameters in image voxels, how)."""
    shape = g.shape
    off = np.asarray(offset)
    # whole slices along axis 0 that are flat (3D): a frame in z
    z = None
    if g.ndim == 3:
        per_slice = g.reshape(shape[0], -1).std(axis=1)
        ref = float(np.median(per_slice))
        flat = per_slice <= CONTRAST * ref if ref > 0 else np.zeros(shape[0], bool)
        z = _edge_run(flat)
        if z[1] - z[0] < 2:
            return "all", {}, "the whole image (no textured slice along axis 0 stands out)"
        g = g[z[0] : z[1]]
    zfull = None if z is None else (int(z[0] + off[0]), int(z[1] + off[0]))
    zcut = z is not None and z != (0, shape[0])
    zinfo = f", slices {zfull[0]}..{zfull[1] - 1} along axis 0" if zcut else ""
    ends = tuple(off + np.asarray(shape))

    def zbox(how):
        return "box", {"lo": [zfull[0], *off[1:]], "hi": [zfull[1], *ends[1:]]}, how

    tex = texture(g)
    # 2D: a window's texture is noisy (pores are flat too): the outside is found on a smoothed copy
    outside, ratio = _outside_low(tex if g.ndim == 3 else ndi.gaussian_filter(tex, 2.0))
    share = float(outside.mean())
    if CONTRAST < ratio <= CONTRAST_DISK and share >= 0.005 and _disk_like(outside):
        # a weaker contrast is accepted where the inside is a disk to within a few per cent (a tube: flat
        # grain and pore interiors lower the inside's texture in 2D; an uncontained sample's edge pores do
        # not make a disk)
        ratio = min(ratio, CONTRAST)
    if g.ndim == 2 and ratio > CONTRAST:
        # a noisy 2D scan: the 3 x 3 texture of the background's noise rivals the grains' interiors; the
        # standard deviation over a window a grain's chord wide sees grains and pores inside, noise outside
        wide = texture(g, window=_chord(g))
        out2, ratio2 = _outside_low(wide)
        if ratio2 <= CONTRAST and out2.mean() >= 0.005:
            outside, ratio, share = out2, ratio2, float(out2.mean())
    if share < 0.005 or ratio > CONTRAST:
        if zcut:
            return zbox(f"flat slices outside {zfull[0]}..{zfull[1] - 1} along axis 0")
        return (
            "all",
            {},
            (
                f"the whole image (no flat background at its edges: texture ratio {ratio:.2f}, "
                f"{share:.1%} of the cross-section)"
            ),
        )
    inside = _largest(ndi.binary_fill_holes(~outside))
    # a frame of flat background: whole rows and columns of the cross-section outside
    rows = outside.mean(axis=1) > 0.95
    cols = outside.mean(axis=0) > 0.95
    (y0, y1), (x0, x1) = _edge_run(rows), _edge_run(cols)
    framed = np.zeros(tex.shape, bool)
    framed[y0:y1, x0:x1] = True
    if y1 > y0 and x1 > x0 and (inside & framed).sum() / max((inside | framed).sum(), 1) > 0.97:
        oy, ox = off[-2:]
        lo = [oy + y0, ox + x0]
        hi = [oy + y1, ox + x1]
        if g.ndim == 3:
            lo, hi = [zfull[0], *lo], [zfull[1], *hi]
        return (
            "box",
            {"lo": lo, "hi": hi},
            (
                f"a frame of flat background outside rows {lo[-2]}..{hi[-2] - 1} and "
                f"columns {lo[-1]}..{hi[-1] - 1}{zinfo} (texture outside / inside "
                f"{ratio:.2f})"
            ),
        )
    found = _find_cylinder(g, inside, tex, off, (zfull, zinfo), ratio)
    if found is not None:
        return found
    if zcut:
        return zbox(f"flat slices outside {zfull[0]}..{zfull[1] - 1} along axis 0")
    return (
        "all",
        {},
        (
            f"the whole image (a flat outside of {share:.1%} was seen, neither a frame nor a cylinder: "
            f"give region = a box, a cylinder or a mask file)"
        ),
    )


def _outer_centre(g: np.ndarray, centre, r0: float):
    """The axis from the outer edge of what stands out of the background (a wall's outer edge, a clean
    circle), or ``centre`` as it is when that is not a disk.

    The texture's inside has a ragged edge where pores meet the rim (more so in 3D, where a column of pore
    is as flat as the wall), which moves its centroid by a voxel or so; a wall's radial bins are flat only
    about the true axis. The background is read in the image's corners beyond the search's reach."""
    img = g.mean(axis=0) if g.ndim == 3 else g
    yy, xx = np.indices(img.shape)
    d = np.hypot(yy - centre[0], xx - centre[1])
    far = d > 1.25 * r0 + 8
    if far.sum() < 0.01 * img.size:
        return centre
    back, noise = float(np.median(img[far])), float(np.std(img[far]))
    obj = _largest(ndi.binary_fill_holes(np.abs(img - back) > 4 * max(noise, 1e-12)))
    obj = ndi.binary_opening(obj, iterations=1)
    if not obj.any():
        return centre
    c, _, _, iou = _disk_fit(obj)
    if iou < DISK_IOU_WEAK or np.hypot(*np.subtract(c, centre)) > 0.1 * r0:
        return centre
    return float(c[0]), float(c[1])


def _wall_word(g, centre, r0, level) -> str:
    """How a wall's grey value stands against the sample's (its 2nd and 98th percentiles well inside)."""
    yy, xx = np.indices(g.shape[-2:])
    core = np.hypot(yy - centre[0], xx - centre[1]) <= 0.7 * r0
    lo, hi = np.percentile(g[..., core], [2, 98])
    if level > hi:
        return "brighter than the grains"
    if level < lo:
        return "darker than the pores"
    return "grey, between the sample's phases"


def _largest(mask: np.ndarray) -> np.ndarray:
    """The largest connected part of a mask."""
    lab, n = ndi.label(mask)
    if n <= 1:
        return mask
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return lab == sizes.argmax()


def _radial_profile(img: np.ndarray, centre) -> np.ndarray:
    """Mean of ``img`` over unit bins of distance from ``centre`` (bin k: distances k - 0.5 .. k + 0.5)."""
    yy, xx = np.indices(img.shape)
    k = np.rint(np.hypot(yy - centre[0], xx - centre[1])).astype(int)
    return np.bincount(k.ravel(), img.ravel()) / np.maximum(np.bincount(k.ravel()), 1)


#: wall: a radial bin whose grey values vary around the circle by less than this share of the sample's
#: variation (above the noise) is flat, as a wall, a gap or the background is
WALL_FLAT = 0.3
#: wall: a flat bin whose median grey differs from the background's by this many noise levels is wall
WALL_CONTRAST = 2.0
#: wall: the region ends this many voxels inside the wall's inner edge, so no voxel of the wall's partial
#: volume is sample (the grains there are cut by the region either way)
WALL_MARGIN = 0.5


def _wall(g: np.ndarray, centre, r0: float):
    """(inner, outer) radius and grey level of a container wall near radius ``r0``, or None.

    A wall, and any gap in it, is the same grey value all around the axis up to noise; inside the
    sample grains and pores alternate. Each voxel's grey value is compared with the radial median profile
    at its own distance from the axis (bins of a quarter voxel; all slices in 3D), and per unit radial bin
    the root mean square residual measures how much the grey value varies around the circle (a few grains
    in a bin of pore near the wall raise it). Searched from outside inwards (down to a fifth of the radius
    inside ``r0``), the run of flat bins (below
    `WALL_FLAT` of the way from the noise to the sample's variation, through steps of one or two bins
    that are not: the edges of the wall and its gaps) is the wall with its gaps and the
    background beyond (the search reaches a quarter of the radius past ``r0``: walls up to a fifth of the
    radius thick); it holds a wall when some of its bins' median grey stands `WALL_CONTRAST` noise levels
    from the background's (the run's outermost bins), whatever the sign (brighter or darker than the
    grains, or between the phases). The inner edge lies in the last bin that is not flat, at the sample's
    share of that bin (from its residual variance between the noise's and the sample's in the three bins
    inside it); the region is the inside of a radius `WALL_MARGIN` less.

    Returns
    -------
    None, or (inner, outer, level): radii in voxels and the wall's median grey value.
    """
    cross = g.shape[-2:]
    yy, xx = np.indices(cross)
    d = np.hypot(yy - centre[0], xx - centre[1])
    lo_r = max(0.8 * r0 - 6, 0.3 * r0)
    hi_r = min(1.25 * r0 + 8, float(d.max()) - 1)
    ann = (d >= 0.35 * r0) & (d <= hi_r)
    dd = d[ann]
    vals = g[..., ann].reshape(-1, dd.size) if g.ndim == 3 else g[ann][None]
    fine = np.broadcast_to(np.floor(dd * 4).astype(np.int64), vals.shape).ravel()
    v = vals.astype(np.float64).ravel()
    idx = np.unique(fine)
    med = np.asarray(ndi.median(v, fine, idx))
    profile = np.zeros(idx.max() + 1)
    profile[idx] = med
    res = v - profile[fine]
    unit = np.broadcast_to(np.rint(dd).astype(np.int64), vals.shape).ravel()
    bins = np.arange(int(np.ceil(0.35 * r0)), int(hi_r) + 1)
    spread = np.sqrt(np.asarray(ndi.mean(res * res, unit, bins)))
    level = np.asarray(ndi.median(v, unit, bins))
    where = {int(b): i for i, b in enumerate(bins)}
    core = [where[b] for b in bins if 0.4 * r0 <= b <= 0.7 * r0]
    if not core:
        return None
    s_in = float(np.median(spread[core]))
    search = [b for b in bins if lo_r <= b <= hi_r]
    if len(search) < 3:
        return None
    noise = float(min(spread[where[b]] for b in search))
    if s_in < 4 * noise:
        return None  # the sample's grey varies no more than the noise: no wall can be told from it
    cut = noise + WALL_FLAT * (s_in - noise)
    flat = [spread[where[b]] <= cut for b in search]
    if not flat[-1]:
        return None
    k = len(search) - 1
    while k > 0:
        j = k - 1
        while j >= 0 and not flat[j]:
            j -= 1
        # a step between two flat levels (the wall's edges, a gap's) leaves a bin or two that are not flat
        # about an axis known to a fraction of a voxel; inside the sample no bin all round is flat
        if j >= 0 and k - 1 - j <= 2:
            k = j
            continue
        break
    run = search[k:]
    if len(run) < 2:
        return None
    # the background: the outermost flat bins, beyond the wall
    back = float(np.median(level[[where[b] for b in run[-3:]]]))
    walls = [b for b in run if abs(level[where[b]] - back) > WALL_CONTRAST * max(noise, 1e-12)]
    if not walls:
        return None
    # the last bin that is not flat holds the edge: its residual variance is the sample's share of it times
    # the sample's variance plus the rest times the noise's (bin k spans k - 0.5 .. k + 0.5)
    last = run[0] - 1
    var = spread[where[last]] ** 2 if last in where else s_in**2
    # the sample's variance next to the wall (often more porous than the core: the wall effect)
    rim = [spread[where[b]] ** 2 for b in range(last - 3, last) if b in where]
    s_rim2 = float(np.median(rim)) if rim else s_in**2
    share = (var - noise**2) / max(s_rim2 - noise**2, 1e-300)
    inner = float(last - 0.5 + min(max(share, 0.0), 1.0)) - WALL_MARGIN
    wall_level = float(max((level[where[b]] for b in walls), key=lambda v: abs(v - back)))
    return inner, float(walls[-1] + 0.5), wall_level


# ----------------------------------------------------------------------------------------------
# from a specification
# ----------------------------------------------------------------------------------------------
def make_region(spec, image, *, base: Path | None = None) -> Region:
    """The region an ``[input] region`` specification names, for this image.

    Parameters
    ----------
    spec : str, dict, ndarray or Region
        ``"all"``, ``"auto"`` (`find_region`), a mask file (.tif, .npy; nonzero inside; relative to
        ``base``), a boolean array of the image's shape, ``{"box": [[lo, hi], ...]}`` (voxels per axis,
        ``hi`` exclusive) or ``{"cylinder": {"centre": [y, x], "radius": r, "z": [lo, hi]}}`` (voxels; ``z``
        optional), or a `Region`.
    image : ndarray
        The scan (its shape; its grey values for ``"auto"``).
    base : Path, optional
        Folder relative mask paths are read from.

    Returns
    -------
    Region
    """
    data = np.asarray(image)
    shape = data.shape
    if isinstance(spec, Region):
        if spec.mask.shape != shape:
            raise InputError(f"region: its mask is {spec.mask.shape}, the image {shape}")
        return spec
    if spec is None or (isinstance(spec, str) and spec == "all"):
        return _everything(shape)
    if isinstance(spec, str) and spec == "auto":
        return find_region(data)
    if isinstance(spec, np.ndarray):
        return _from_mask(spec, shape, "a mask array")
    if isinstance(spec, (str, Path)):
        path = Path(spec)
        if base is not None and not path.is_absolute():
            path = base / path
        if not path.exists():
            raise InputError(
                f"region: {spec!r} is not 'all', 'auto' or an existing mask file ({path} is not "
                "there); give region = 'auto', 'all', a mask file, {box = ...} or {cylinder = ...}"
            )
        if path.suffix.lower() == ".npy":
            m = np.load(path, allow_pickle=False)
        else:
            from .io.images import read_image

            m = read_image(path).data
        return _from_mask(m, shape, f"the mask file {path.name}")
    if isinstance(spec, dict):
        if set(spec) == {"box"}:
            return _box_spec(spec["box"], shape)
        if set(spec) == {"cylinder"}:
            return _cylinder_spec(spec["cylinder"], shape)
        raise InputError(
            f"region: a table must be {{box = [[lo, hi], ...]}} or {{cylinder = {{centre = [y, x], "
            f"radius = r}}}}, got keys {sorted(spec)}"
        )
    raise InputError(f"region must be 'auto', 'all', a mask file, a box or a cylinder table, got {spec!r}")


def _from_mask(m, shape, what) -> Region:
    m = np.asarray(m)
    if m.shape != shape:
        raise InputError(f"region: {what} has shape {m.shape}, the image {shape}: the mask must be the scan's shape")
    mask = m.astype(bool)
    if not mask.any():
        raise InputError(f"region: {what} has no nonzero voxel: nonzero marks the sample")
    return Region(mask, "mask" if not mask.all() else "all", f"given as {what} ({mask.mean():.1%} of the image)")


def _box_spec(box, shape) -> Region:
    try:
        b = np.asarray(box, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"region box must be [[lo, hi], ...] per axis, got {box!r}") from exc
    if b.shape != (len(shape), 2) or not np.all(np.isfinite(b)) or np.any(b != np.round(b)):
        raise InputError(
            f"region box must be {len(shape)} integer pairs [lo, hi] (voxels, hi exclusive) for a "
            f"{shape} image, got {box!r}"
        )
    lo, hi = b[:, 0].astype(int), b[:, 1].astype(int)
    if np.any(lo < 0) or np.any(hi > np.asarray(shape)) or np.any(hi - lo < 2):
        raise InputError(f"region box {box!r} must lie inside the {shape} image with at least 2 voxels per axis")
    return _box(shape, lo, hi, f"given as a box {b.astype(int).tolist()}")


def _cylinder_spec(cyl, shape) -> Region:
    if not isinstance(cyl, dict) or not {"centre", "radius"} <= set(cyl) or set(cyl) - {"centre", "radius", "z"}:
        raise InputError(
            f"region cylinder must be {{centre = [y, x], radius = r, z = [lo, hi] (optional)}}, got {cyl!r}"
        )
    c = np.asarray(cyl["centre"], dtype=float)
    r = cyl["radius"]
    if (
        c.shape != (2,)
        or not np.all(np.isfinite(c))
        or not isinstance(r, (int, float))
        or not (np.isfinite(r) and r > 0)
    ):
        raise InputError(f"region cylinder needs centre = [y, x] and a positive radius (voxels), got {cyl!r}")
    if len(shape) == 2 and "z" in cyl:
        raise InputError("region cylinder: z is for 3D scans; a 2D scan's cylinder is a disk")
    z = cyl.get("z")
    if z is not None:
        if not (
            isinstance(z, list) and len(z) == 2 and all(isinstance(v, int) for v in z) and 0 <= z[0] < z[1] <= shape[0]
        ):
            raise InputError(f"region cylinder z must be [lo, hi] slices within 0..{shape[0]}, got {z!r}")
    return _cylinder(shape, c, float(r), z, f"given as a cylinder, centre {c.tolist()}, radius {r}")


def cut_flags(labels: np.ndarray, region: Region | np.ndarray | None) -> np.ndarray:
    """Boolean per grain (index = label - 1): True when the grain touches a face of the image or comes
    within `CUT_REACH` voxels of the region's outside (it is cut by the sample's boundary).

    Parameters
    ----------
    labels : ndarray of int
        Grain labels, 0 for void.
    region : Region, ndarray of bool or None
        None is the whole image.

    Returns
    -------
    ndarray of bool, shape (labels.max(),)
    """
    n = int(labels.max())
    flags = np.zeros(n + 1, dtype=bool)
    for axis in range(labels.ndim):
        for end in (0, -1):
            flags[np.unique(np.take(labels, end, axis=axis))] = True
    mask = getattr(region, "mask", region)
    if mask is not None and not np.all(mask):
        near = ndi.binary_dilation(~np.asarray(mask, bool), iterations=CUT_REACH)
        flags[np.unique(labels[near])] = True
    return flags[1:]
