"""Loops the libraries lack, compiled with numba on first use (and cached on disk next to this file).

Each is the inner loop of an exact computation whose library form is much slower for grainforge's use:
the flood of `grainforge.segment.h_maxima` (skimage's reconstruction sorts the whole image), and the
union-find sweep of `grainforge.mismatch.waist_depth` (a labelling of the grain per distance level). Both
are tested equal to the slow form. numba compiles a kernel the first time it is asked for (a few seconds,
once per machine, then read from the cache).
"""

from __future__ import annotations

import numpy as np

_COMPILED: dict = {}


def _njit():
    import numba

    return numba.njit(cache=True, nogil=True)


def h_maxima_flood():
    """kernel(f, shifted, cand, h, shape, out): for each candidate voxel x0 (flat index into the C-order
    image of ``shape``, three axes), flood the voxels q reached through full connectivity with
    ``f[x0] - f[q] < h``; x0 is an h-maximum (``out[x0] = 1``) unless one of them has
    ``f[x0] - shifted[q] < h``. Those are the comparisons of skimage's reconstruction-based h-maxima."""
    if "hmax" not in _COMPILED:

        @_njit()
        def kernel(f, shifted, cand, h, shape, out):  # pragma: no cover - compiled
            nz, ny, nx = shape
            stamp = np.full(f.size, -1, np.int32)
            queue = np.empty(1024, np.int64)
            for ci in range(cand.size):
                x0 = cand[ci]
                fv = f[x0]
                queue[0] = x0
                stamp[x0] = ci
                head, tail = 0, 1
                marked = True
                while head < tail:
                    p = queue[head]
                    head += 1
                    if fv - shifted[p] < h:  # reached above the saddle and rises higher: not a maximum
                        marked = False
                        break
                    z, r = divmod(p, ny * nx)
                    y, x = divmod(r, nx)
                    for dz in range(-1, 2):
                        zz = z + dz
                        if zz < 0 or zz >= nz:
                            continue
                        for dy in range(-1, 2):
                            yy = y + dy
                            if yy < 0 or yy >= ny:
                                continue
                            for dx in range(-1, 2):
                                xx = x + dx
                                if xx < 0 or xx >= nx:
                                    continue
                                q = (zz * ny + yy) * nx + xx
                                if stamp[q] != ci and fv - f[q] < h:
                                    stamp[q] = ci
                                    if tail == queue.size:
                                        grown = np.empty(2 * queue.size, np.int64)
                                        grown[:tail] = queue[:tail]
                                        queue = grown
                                    queue[tail] = q
                                    tail += 1
                out[x0] = marked

        _COMPILED["hmax"] = kernel
    return _COMPILED["hmax"]


def waist_sweep():
    """kernel(dt, shape) -> (best, level): over the distinct positive values t of ``dt`` (flat, C order, of
    ``shape``, three axes) but the largest, the largest of (second-highest maximum among the components of
    {dt > t}, full connectivity) - t, and the lowest t that reaches it (NaN when no level has two
    components). One sweep down the values with a union-find: a component's maximum is the value of its
    first voxel, so of two components that join the later-born dies, and the two oldest alive are the
    two highest."""
    if "waist" not in _COMPILED:

        @_njit()
        def find(parent, p):  # pragma: no cover - compiled
            root = p
            while parent[root] != root:
                root = parent[root]
            while parent[p] != root:
                nxt = parent[p]
                parent[p] = root
                p = nxt
            return root

        @_njit()
        def kernel(dt, shape):  # pragma: no cover - compiled
            nz, ny, nx = shape
            count = 0
            for i in range(dt.size):
                if dt[i] > 0:
                    count += 1
            pos = np.empty(count, np.int64)
            c = 0
            for i in range(dt.size):
                if dt[i] > 0:
                    pos[c] = i
                    c += 1
            vals = dt[pos]
            order = np.argsort(-vals, kind="mergesort")
            parent = np.full(dt.size, -1, np.int64)
            entry = np.zeros(dt.size, np.int64)  # a root's birth index
            peak = np.empty(count, np.float64)  # by birth: the component's maximum
            alive = np.zeros(count, np.bool_)
            born, ncomp, i1, i2 = 0, 0, 0, 1
            best, level = 0.0, np.nan
            j = 0
            while j < count:
                v = vals[order[j]]
                k = j
                while k < count and vals[order[k]] == v:
                    k += 1
                for t in range(j, k):
                    p = pos[order[t]]
                    parent[p] = p
                    entry[p] = born
                    peak[born] = v
                    alive[born] = True
                    born += 1
                    ncomp += 1
                    z, r = divmod(p, ny * nx)
                    y, x = divmod(r, nx)
                    for dz in range(-1, 2):
                        zz = z + dz
                        if zz < 0 or zz >= nz:
                            continue
                        for dy in range(-1, 2):
                            yy = y + dy
                            if yy < 0 or yy >= ny:
                                continue
                            for dx in range(-1, 2):
                                xx = x + dx
                                if xx < 0 or xx >= nx:
                                    continue
                                q = (zz * ny + yy) * nx + xx
                                if parent[q] < 0:
                                    continue
                                ra = find(parent, p)
                                rb = find(parent, q)
                                if ra == rb:
                                    continue
                                if entry[ra] < entry[rb]:
                                    keep, die = ra, rb
                                else:
                                    keep, die = rb, ra
                                alive[entry[die]] = False
                                ncomp -= 1
                                parent[die] = keep
                # the components are those of {dt > the next lower value}
                if k < count and ncomp > 1:
                    while not alive[i1]:
                        i1 += 1
                    if i2 <= i1:
                        i2 = i1 + 1
                    while not alive[i2]:
                        i2 += 1
                    t_level = vals[order[k]]
                    cand = peak[i2] - t_level
                    if cand >= best:  # the lowest level of the largest value, as a sweep upward with '>'
                        best = cand
                        level = t_level
                j = k
            return best, level

        _COMPILED["waist"] = kernel
    return _COMPILED["waist"]
