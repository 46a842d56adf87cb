"""Generate stage: pattern-based conditional simulation of a large pack from a segmented scan.

The simulation grid (a box, or a boolean mask of any shape: a cylinder, a voxelised STL) is visited
patch by patch along a path. For each patch, the voxels already simulated in its window are the
data; the masked sum of squared differences between those data and every window of the training
image is computed at once as an FFT cross-correlation; one of the best candidates is picked at
random and pasted through a minimum-error graph cut of the overlap. Whole grains come with their
neighbours and contacts, because patches are pieces of the real arrangement.

Cost per patch: one real FFT of the kernel and one inverse FFT per training-image transform at the
coarsest search level (the training image's spectra are computed once), plus a max-flow on the
overlap voxels (PyMaxflow). Memory: provisional labels (int64), solid and filled masks, the seam map
(float32) and the disagreement counts (uint8) over the grid.

Re-simulation (``resimulate=True``, the default): once the patches are pasted and the grains named, each
grain a seam crosses is searched for again, alone: a window around it is matched against the training
image with everything but the grain known (the same FFT search), and the whole training grains found
where it lies replace it if they fit among its neighbours (which stay as they are) and put back about
its solid. A seam leaves a grain half of one pattern and half of another; a whole grain of the scan is
a grain's shape. Cost: one coarse search per such grain, about a fifth of the patches' time.

Labels: each pasted training grain gets a new id; where a new grain and an old one occupy mostly the
same voxels of the overlap they are the same grain and are merged (union-find), so a grain assembled
from two patches has one label. A grain that loses part of itself to the cut without being continued
is flagged as cut by a seam; one that touches the container wall, as cut by the wall.

The package: `options`, `search`, `cut`, `grains`, `wall`, `smooth`, `resimulate`, `paste`, `relabel`, `pack`, `run`;
`generate` and `measure` are the API.
"""

from __future__ import annotations

from .cut import CUT_FRACTION, CUT_SOLID_COST, MERGE_FRACTION, min_cut, seam_cut, seam_flags
from .grains import contact_limit, contacts
from .options import TEMPLATE_OVER_D90, GenerateOptions, auto_sizes
from .pack import Pack, with_labels
from .resimulate import REFILL_CLIP, REFILL_IOU, RESIM_CLIP, RESIM_FILL, RESIM_IOU, RESIM_MARGIN, RESIM_SOFT
from .run import generate, measure
from .search import ssd_brute_force, transforms, window_clear
from .smooth import SMOOTH_REACH, blur_order, fill_notches, smooth_seams
from .wall import cylinder_mask, near_wall, wall_flags

__all__ = [
    "CUT_FRACTION",
    "CUT_SOLID_COST",
    "MERGE_FRACTION",
    "REFILL_CLIP",
    "REFILL_IOU",
    "RESIM_CLIP",
    "RESIM_FILL",
    "RESIM_IOU",
    "RESIM_MARGIN",
    "RESIM_SOFT",
    "SMOOTH_REACH",
    "TEMPLATE_OVER_D90",
    "Pack",
    "transforms",
    "window_clear",
    "ssd_brute_force",
    "min_cut",
    "contacts",
    "contact_limit",
    "near_wall",
    "wall_flags",
    "with_labels",
    "seam_cut",
    "seam_flags",
    "fill_notches",
    "blur_order",
    "smooth_seams",
    "cylinder_mask",
    "auto_sizes",
    "GenerateOptions",
    "generate",
    "measure",
]
