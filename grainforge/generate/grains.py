"""Grains of a pack: their contacts, the contact limit of a scan, the union-find of provisional ids."""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

__all__ = ["contacts", "contact_limit"]


# ----------------------------------------------------------------------------------------------
# contacts between grains
# ----------------------------------------------------------------------------------------------
def contacts(labels: np.ndarray):
    """Pairs of touching grains (a < b) and the number of voxel faces they share.

    Parameters
    ----------
    labels : ndarray of int
        Grain labels, 0 for void.

    Returns
    -------
    pairs : ndarray of int, (k, 2)
    faces : ndarray of int, (k,)
    """
    found = []
    for axis in range(labels.ndim):
        a = np.moveaxis(labels, axis, 0)
        x, y = a[:-1].ravel(), a[1:].ravel()
        sel = (x != y) & (x > 0) & (y > 0)
        found.append(np.stack([np.minimum(x[sel], y[sel]), np.maximum(x[sel], y[sel])], axis=1))
    allp = np.concatenate(found)
    if not len(allp):
        return np.zeros((0, 2), np.int64), np.zeros(0, np.int64)
    pairs, counts = np.unique(allp, axis=0, return_counts=True)
    return pairs.astype(np.int64), counts


def contact_limit(labels: np.ndarray, *, quantile: float = 0.95) -> float:
    """The ``quantile`` of relative contact size between touching grains of a labelled image:
    shared faces over the smaller grain's voxel count^((d-1)/d). Grains split by a straight cut share
    a whole cross-section, wider than most real contacts (which the watershed placed at necks).

    Parameters
    ----------
    labels : ndarray of int
        Grain labels, 0 for void.
    quantile : float
        The false-alarm rate on the scan's own grains.

    Returns
    -------
    float
    """
    pairs, faces = contacts(labels)
    if not len(pairs):
        return np.inf
    size = np.bincount(labels.ravel())
    rel = faces / np.minimum(size[pairs[:, 0]], size[pairs[:, 1]]) ** ((labels.ndim - 1) / labels.ndim)
    return float(np.quantile(rel, quantile))


# ----------------------------------------------------------------------------------------------
# union-find over provisional grain ids
# ----------------------------------------------------------------------------------------------
class GrainIds:
    def __init__(self):
        self.parent = [0]

    def new(self, k: int) -> np.ndarray:
        start = len(self.parent)
        self.parent.extend(range(start, start + k))
        return np.arange(start, start + k)

    def find(self, i: int) -> int:
        p = self.parent
        root = i
        while p[root] != root:
            root = p[root]
        while p[i] != root:
            p[i], i = root, p[i]
        return root

    def union(self, a: int, b: int):
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)

    def roots(self) -> np.ndarray:
        return np.array([self.find(i) for i in range(len(self.parent))], np.int64)


def one_piece_per_label(labels: np.ndarray, flags: np.ndarray):
    """Give every disconnected piece of a label its own label; the pieces split off a grain (all but
    its largest) are flagged like cut grains. Returns new labels and flags."""
    out = labels.copy()
    flags = list(flags)
    nxt = int(labels.max()) + 1
    struct = ndi.generate_binary_structure(labels.ndim, 1)
    for g, sl in enumerate(ndi.find_objects(labels), start=1):
        if sl is None:
            continue
        pieces, k = ndi.label(labels[sl] == g, structure=struct)
        if k < 2:
            continue
        sizes = np.bincount(pieces.ravel())[1:]
        keep = int(np.argmax(sizes)) + 1
        view = out[sl]
        flags[g - 1] = True
        for piece in range(1, k + 1):
            if piece != keep:
                view[pieces == piece] = nxt
                flags.append(True)
                nxt += 1
    return out, np.asarray(flags, bool)
