"""Refine: repair the defective grains the mismatch stage found, without touching their neighbours.

1. **Fused grains are split** in two along their deepest waist (a watershed of the distance transform
   from the two lobes `grainforge.mismatch.lobes` finds); a lobe smaller than the scan's smallest grain is
   no grain and is trimmed (made void). **Fragments** are merged into the neighbour they share most faces
   with, or removed when they touch none.
2. **Each shape outlier is repaired on a spherical mesh.** An icosphere around the grain is shrunk onto
   it: every vertex moves along the normal with speed -phi (phi the grain's signed distance, a level-set
   step) and an umbrella-Laplacian step (rate 0.2) that keeps the sheet regular; the speed toward phi = 0
   outweighs its shrinkage except on arms under about 4 voxels across (a needle 3 voxels wide keeps 77 % of
   its volume before the offset below). The mesh moves along the
   level set's gradient, not along rays from the centroid, so grains that are not star-shaped about their
   centroid (dented, bent) fit too. Where the shrinking sheet would pass through itself (the mouth of a
   C-shaped grain), a balloon blown up from the grain's deepest point is tried; the fit is offset along
   its normals to the grain's volume. The sheet from outside is used when the voxels it holds cover the
   grain (Dice >= `FIT_DICE`), the balloon when it covers half of it (`BALLOON_DICE`: it starts a grain of
   the target's shape where the outlier was); otherwise the grain is left as it is and reported (``kept``).
   Then the mesh evolves toward target descriptors drawn from the scan's joint distribution conditioned on
   the grain's volume (`grainforge.sample.Sample.draw`; the first draw inside the scan's typical set, see
   `_target`): a volume-keeping affine step along the principal
   axes moves elongation and flatness, an umbrella-Laplacian step raises sphericity (and convexity), a
   step back toward the fitted surface (carried along by the same affine map) lowers it; the volume is
   rescaled to the grain's own at every step.
3. **Stability.** Every vertex's step is at most half the mesh's shortest edge; a step that flips a face
   (its normal turns by more than 90 degrees) is refused and the rates are halved; the volume drift per
   step is measured before the rescale and reported. Topology never changes, so the mesh stays a closed
   2-manifold; face flips are the self-intersections the check catches (not a full intersection test).
4. **Placed and written back**: the mesh is rasterised (`rasterize`: voxel centres inside it) and, while
   more than `PLACE_LOSS` of it falls on a neighbour, outside the container or off its box, stepped a voxel
   away from what it overlaps or shrunk toward its free part (`place`: a grain the wall cut becomes a whole,
   smaller grain); then written into the voxels that are void or the grain's own and inside the container,
   as its largest face-connected piece: neighbours keep every voxel, nothing leaves the mask. What placing cost
   it (the steps, the shrinking, the voxels a neighbour holds) it grows back into the void around it, to its
   voxel count (`regrow`, ``keep_volume``): else the repairs lose voxels and the pack's porosity rises
   (docs/benchmarks.md). A repair that
   would leave the grain under half its voxels is refused (the grain is kept), unless the container cut the
   grain (a slab under a flat end holds no whole grain of its volume): then the smaller whole grain stays
   when it is at least the scan's smallest grain (``shrunk``), else the piece is removed (``dropped``).
5. **Passes.** After the first, the grains a pass made or changed (split halves, grains a fragment joined,
   repaired grains) are judged again and repaired in turn; a pass's repairs run in worker processes, with
   targets drawn and results written back in order, so the pack does not depend on the number of workers.

The package: `evolve` (a grain's spherical mesh and its evolution toward a target), `repair` (splitting,
absorbing, placing and regrowing one grain), `passes` (`refine`: the passes over a pack, `refine_pack`).
"""

from __future__ import annotations

from .evolve import SHAPE_TARGETS, Evolution, evolve, fit_sphere_mesh
from .passes import TARGET_TRIES, RefineOptions, refine, refine_pack
from .repair import BALLOON_DICE, FIT_DICE, MARGIN, PLACE_LOSS, REGROW_SIGMA, Refined, place, regrow

__all__ = [
    "BALLOON_DICE",
    "FIT_DICE",
    "MARGIN",
    "PLACE_LOSS",
    "REGROW_SIGMA",
    "SHAPE_TARGETS",
    "TARGET_TRIES",
    "fit_sphere_mesh",
    "Evolution",
    "evolve",
    "Refined",
    "place",
    "regrow",
    "RefineOptions",
    "refine",
    "refine_pack",
]
