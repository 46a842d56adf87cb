"""Loops the libraries lack, compiled with numba on first use and cached on disk (``__pycache__``).

Each is the inner loop of an exact computation whose library form is much slower for grainforge's use:
the flood of `grainforge.segment.h_maxima` (skimage's reconstruction sorts the whole image), the
union-find sweep of `grainforge.mismatch.waist_depth` (a labelling of the grain per distance level),
the level-set steps of `grainforge.refine.fit_sphere_mesh` (numpy calls on a 642-vertex mesh sixty times
a grain), the sphere-union loss of `grainforge.bodies.optimise_clump` (a sum over tens of thousands of
sample points and their nearby spheres at every L-BFGS step), the Taubin iterations of
`grainforge.mesh.taubin` (two sparse products a step on every grain measured), and the mass sums and
capped step of `grainforge.refine.evolve` (numpy's gathers on a 1280-face mesh, about 0.6 ms a step,
tens of steps a grain). Each is tested against the slow form (the union loss against finite
differences). The kernels are module-level functions so that numba's cache finds them again in a new
process (a kernel built inside a function would be compiled anew at every call).
This module is imported only where a kernel is used, so numba loads only then.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = [
    "h_maxima_flood",
    "waist_sweep",
    "sphere_fit",
    "taubin_steps",
    "mesh_mass",
    "mesh_volume",
    "bounded_flip",
    "near_spheres",
    "union_loss",
]


@numba.njit(cache=True, nogil=True)
def _neighbours(p, shape, out):  # pragma: no cover - compiled
    nz, ny, nx = shape
    z, r = divmod(p, ny * nx)
    y, x = divmod(r, nx)
    c = 0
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
                if xx < 0 or xx >= nx or (dz == 0 and dy == 0 and dx == 0):
                    continue
                out[c] = (zz * ny + yy) * nx + xx
                c += 1
    return c


@numba.njit(cache=True, nogil=True)
def _h_maxima_flood_kernel(f, shifted, cand, h, shape, out):  # pragma: no cover - compiled
    near = np.empty(26, np.int64)
    stamp = np.full(f.size, -1, np.int32)
    decided = np.zeros(f.size, np.int8)  # 1: not an h-maximum, 2: one (from another voxel's flood)
    queue = np.empty(1024, np.int64)
    for ci in range(cand.size):
        x0 = cand[ci]
        if decided[x0]:
            out[x0] = decided[x0] == 2
            continue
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
            for m in range(_neighbours(p, shape, near)):
                q = near[m]
                if stamp[q] != ci and fv - f[q] < h:
                    stamp[q] = ci
                    if tail == queue.size:
                        grown = np.empty(2 * queue.size, np.int64)
                        grown[:tail] = queue[:tail]
                        queue = grown
                    queue[tail] = q
                    tail += 1
        out[x0] = marked
        # what the flood decides for the voxels it reached (so a plateau is flooded once, not once a
        # voxel): if x0 is beaten, so is every reached voxel no higher than x0 (its region holds x0's);
        # if x0 is a maximum, so is every reached voxel of its value (the same region), and a reached
        # voxel that x0 rises above is not
        for k in range(tail):
            q = queue[k]
            if not marked:
                if f[q] <= fv:
                    decided[q] = 1
            elif f[q] == fv:
                decided[q] = 2
            elif f[q] - shifted[x0] < h:
                decided[q] = 1


@numba.njit(cache=True, nogil=True)
def _find(parent, p):  # pragma: no cover - compiled
    root = p
    while parent[root] != root:
        root = parent[root]
    while parent[p] != root:
        nxt = parent[p]
        parent[p] = root
        p = nxt
    return root


@numba.njit(cache=True, nogil=True)
def _waist_sweep_kernel(dt, shape):  # pragma: no cover - compiled
    near = np.empty(26, np.int64)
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
            for m in range(_neighbours(p, shape, near)):
                q = near[m]
                if parent[q] < 0:
                    continue
                ra = _find(parent, p)
                rb = _find(parent, q)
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


@numba.njit(cache=True, nogil=True)
def _trilinear(phi, c0, c1, c2):  # pragma: no cover - compiled
    n0, n1, n2 = phi.shape
    f0, f1, f2 = np.floor(c0), np.floor(c1), np.floor(c2)
    t0, t1, t2 = c0 - f0, c1 - f1, c2 - f2
    i0, i1, i2 = int(f0), int(f1), int(f2)
    a0 = min(max(i0, 0), n0 - 1)
    b0 = min(max(i0 + 1, 0), n0 - 1)
    a1 = min(max(i1, 0), n1 - 1)
    b1 = min(max(i1 + 1, 0), n1 - 1)
    a2 = min(max(i2, 0), n2 - 1)
    b2 = min(max(i2 + 1, 0), n2 - 1)
    c00 = phi[a0, a1, a2] * (1 - t2) + phi[a0, a1, b2] * t2
    c01 = phi[a0, b1, a2] * (1 - t2) + phi[a0, b1, b2] * t2
    c10 = phi[b0, a1, a2] * (1 - t2) + phi[b0, a1, b2] * t2
    c11 = phi[b0, b1, a2] * (1 - t2) + phi[b0, b1, b2] * t2
    return (c00 * (1 - t1) + c01 * t1) * (1 - t0) + (c10 * (1 - t1) + c11 * t1) * t0


@numba.njit(cache=True, nogil=True)
def _sphere_fit_kernel(v, faces, edges, incidence, umbrella, phi, sp, rule):  # pragma: no cover - compiled
    inc_ptr, inc_idx = incidence
    w_ptr, w_idx, w_dat = umbrella
    lo, hi, smooth, steps, share, stop = rule
    nv, nf = v.shape[0], faces.shape[0]
    fn = np.empty((nf, 3))
    step = np.empty((nv, 3))
    for it in range(steps):
        for f in range(nf):
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            e1 = v[b] - v[a]
            e2 = v[c] - v[a]
            fn[f, 0] = e1[1] * e2[2] - e1[2] * e2[1]
            fn[f, 1] = e1[2] * e2[0] - e1[0] * e2[2]
            fn[f, 2] = e1[0] * e2[1] - e1[1] * e2[0]
        emin = np.inf
        for e in range(edges.shape[0]):
            d0 = v[edges[e, 0], 0] - v[edges[e, 1], 0]
            d1 = v[edges[e, 0], 1] - v[edges[e, 1], 1]
            d2 = v[edges[e, 0], 2] - v[edges[e, 1], 2]
            emin = min(emin, np.sqrt(d0 * d0 + d1 * d1 + d2 * d2))
        cap = share * emin
        total = 0.0
        for i in range(nv):
            n0 = n1 = n2 = 0.0
            for k in range(inc_ptr[i], inc_ptr[i + 1]):
                n0 += fn[inc_idx[k], 0]
                n1 += fn[inc_idx[k], 1]
                n2 += fn[inc_idx[k], 2]
            norm = max(np.sqrt(n0 * n0 + n1 * n1 + n2 * n2), 1e-12)
            d = _trilinear(phi, v[i, 0] / sp[0], v[i, 1] / sp[1], v[i, 2] / sp[2])
            total += abs(d)
            g = -min(max(d, lo), hi) / norm
            l0 = l1 = l2 = 0.0
            for k in range(w_ptr[i], w_ptr[i + 1]):
                j = w_idx[k]
                l0 += w_dat[k] * v[j, 0]
                l1 += w_dat[k] * v[j, 1]
                l2 += w_dat[k] * v[j, 2]
            step[i, 0] = g * n0 + smooth * (l0 - v[i, 0])
            step[i, 1] = g * n1 + smooth * (l1 - v[i, 1])
            step[i, 2] = g * n2 + smooth * (l2 - v[i, 2])
        for i in range(nv):
            s = np.sqrt(step[i, 0] ** 2 + step[i, 1] ** 2 + step[i, 2] ** 2)
            scale = min(1.0, cap / max(s, 1e-300))
            v[i, 0] += step[i, 0] * scale
            v[i, 1] += step[i, 1] * scale
            v[i, 2] += step[i, 2] * scale
        if total / nv < stop:
            return it + 1
    return steps


@numba.njit(cache=True, nogil=True)
def _taubin_kernel(v, w_ptr, w_idx, w_dat, lamb, nu, iterations):  # pragma: no cover - compiled
    n = v.shape[0]
    wv = np.empty((n, 3))
    for _ in range(iterations):
        for factor in (lamb, -nu):  # v - nu d is v + (-nu) d exactly
            for i in range(n):
                a0 = 0.0
                a1 = 0.0
                a2 = 0.0
                for jj in range(w_ptr[i], w_ptr[i + 1]):
                    j = w_idx[jj]
                    d = w_dat[jj]
                    a0 += d * v[j, 0]
                    a1 += d * v[j, 1]
                    a2 += d * v[j, 2]
                wv[i, 0] = a0
                wv[i, 1] = a1
                wv[i, 2] = a2
            for i in range(n):
                for k in range(3):
                    v[i, k] += factor * (wv[i, k] - v[i, k])


@numba.njit(cache=True, nogil=True)
def _vertex_mean(v):  # pragma: no cover - compiled
    o = np.zeros(3)
    for i in range(v.shape[0]):
        for k in range(3):
            o[k] += v[i, k]
    return o / v.shape[0]


@numba.njit(cache=True, nogil=True)
def _mesh_mass_kernel(v, faces):  # pragma: no cover - compiled
    o = _vertex_mean(v)
    vol6 = 0.0
    area2 = 0.0
    first = np.zeros(3)
    second = np.zeros((3, 3))
    p = np.empty((4, 3))
    for fi in range(faces.shape[0]):
        for c in range(3):
            for k in range(3):
                p[c, k] = v[faces[fi, c], k] - o[k]
        for k in range(3):
            p[3, k] = p[0, k] + p[1, k] + p[2, k]
        # det = a . (b x c): six times the signed volume of the tetrahedron (o, a, b, c)
        det = (
            p[0, 0] * (p[1, 1] * p[2, 2] - p[1, 2] * p[2, 1])
            + p[0, 1] * (p[1, 2] * p[2, 0] - p[1, 0] * p[2, 2])
            + p[0, 2] * (p[1, 0] * p[2, 1] - p[1, 1] * p[2, 0])
        )
        vol6 += det
        e0, e1, e2 = p[1, 0] - p[0, 0], p[1, 1] - p[0, 1], p[1, 2] - p[0, 2]
        f0, f1, f2 = p[2, 0] - p[0, 0], p[2, 1] - p[0, 1], p[2, 2] - p[0, 2]
        x, y, z = e1 * f2 - e2 * f1, e2 * f0 - e0 * f2, e0 * f1 - e1 * f0
        area2 += np.sqrt(x * x + y * y + z * z)
        for k in range(3):
            first[k] += det * p[3, k]
        for r in range(4):
            for k in range(3):
                for m in range(3):
                    second[k, m] += det * p[r, k] * p[r, m]
    return vol6 / 6.0, 0.5 * area2, o, first / 24.0, second / 120.0


@numba.njit(cache=True, nogil=True)
def _mesh_volume_kernel(v, faces):  # pragma: no cover - compiled
    o = _vertex_mean(v)
    total = 0.0
    for fi in range(faces.shape[0]):
        a, b, c = faces[fi, 0], faces[fi, 1], faces[fi, 2]
        a0, a1, a2 = v[a, 0] - o[0], v[a, 1] - o[1], v[a, 2] - o[2]
        b0, b1, b2 = v[b, 0] - o[0], v[b, 1] - o[1], v[b, 2] - o[2]
        c0, c1, c2 = v[c, 0] - o[0], v[c, 1] - o[1], v[c, 2] - o[2]
        total += a0 * (b1 * c2 - b2 * c1) + a1 * (b2 * c0 - b0 * c2) + a2 * (b0 * c1 - b1 * c0)
    return total / 6.0


@numba.njit(cache=True, nogil=True)
def _face_normal(v, a, b, c):  # pragma: no cover - compiled
    e0, e1, e2 = v[b, 0] - v[a, 0], v[b, 1] - v[a, 1], v[b, 2] - v[a, 2]
    f0, f1, f2 = v[c, 0] - v[a, 0], v[c, 1] - v[a, 1], v[c, 2] - v[a, 2]
    return e1 * f2 - e2 * f1, e2 * f0 - e0 * f2, e0 * f1 - e1 * f0


@numba.njit(cache=True, nogil=True)
def _bounded_flip_kernel(v, new, edges, faces, share):  # pragma: no cover - compiled
    n = v.shape[0]
    shortest = np.inf
    for e in range(edges.shape[0]):
        a, b = edges[e, 0], edges[e, 1]
        d0, d1, d2 = v[a, 0] - v[b, 0], v[a, 1] - v[b, 1], v[a, 2] - v[b, 2]
        length = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if length < shortest:
            shortest = length
    cap = share * shortest
    cand = np.empty_like(v)
    for i in range(n):
        s0, s1, s2 = new[i, 0] - v[i, 0], new[i, 1] - v[i, 1], new[i, 2] - v[i, 2]
        norm = np.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
        scale = min(1.0, cap / max(norm, 1e-300))
        cand[i, 0] = v[i, 0] + s0 * scale
        cand[i, 1] = v[i, 1] + s1 * scale
        cand[i, 2] = v[i, 2] + s2 * scale
    for fi in range(faces.shape[0]):
        a, b, c = faces[fi, 0], faces[fi, 1], faces[fi, 2]
        p0, p1, p2 = _face_normal(v, a, b, c)
        q0, q1, q2 = _face_normal(cand, a, b, c)
        if p0 * q0 + p1 * q1 + p2 * q2 <= 0.0:
            return cand, True
    return cand, False


@numba.njit(cache=True, nogil=True)
def _near_spheres_kernel(p, x, n, margin):  # pragma: no cover - compiled
    count = np.zeros(p.shape[0] + 1, np.int64)
    for j in range(p.shape[0]):
        for i in range(n):
            dx, dy, dz = p[j, 0] - x[3 * i], p[j, 1] - x[3 * i + 1], p[j, 2] - x[3 * i + 2]
            rr = x[3 * n + i] + margin
            if dx * dx + dy * dy + dz * dz < rr * rr:
                count[j + 1] += 1
    ptr = np.cumsum(count)
    idx = np.empty(ptr[-1], np.int64)
    for j in range(p.shape[0]):
        k = ptr[j]
        for i in range(n):
            dx, dy, dz = p[j, 0] - x[3 * i], p[j, 1] - x[3 * i + 1], p[j, 2] - x[3 * i + 2]
            rr = x[3 * n + i] + margin
            if dx * dx + dy * dy + dz * dz < rr * rr:
                idx[k] = i
                k += 1
    return ptr, idx


@numba.njit(cache=True, nogil=True)
def _union_loss_kernel(x, p, y, w, tau, n, ptr, idx, grad):  # pragma: no cover - compiled
    for k in range(grad.size):
        grad[k] = 0.0
    total = 0.0
    for j in range(p.shape[0]):
        px, py, pz = p[j, 0], p[j, 1], p[j, 2]
        best, zb, db = -1, -1e300, 1.0
        for q in range(ptr[j], ptr[j + 1]):
            i = idx[q]
            dx, dy, dz = px - x[3 * i], py - x[3 * i + 1], pz - x[3 * i + 2]
            d = math.sqrt(dx * dx + dy * dy + dz * dz) + 1e-12
            zi = (x[3 * n + i] - d) / tau
            if zi > zb:
                best, zb, db = i, zi, d
        if best < 0:
            total += w[j] * y[j] * y[j]
            continue
        o = 1.0 / (1.0 + math.exp(-zb)) if zb > -500.0 else 0.0
        e = o - y[j]
        total += w[j] * e * e
        g = 2.0 * w[j] * e * o * (1.0 - o) / tau
        if g == 0.0:
            continue
        i = best
        grad[3 * n + i] += g
        grad[3 * i] += g * (px - x[3 * i]) / db
        grad[3 * i + 1] += g * (py - x[3 * i + 1]) / db
        grad[3 * i + 2] += g * (pz - x[3 * i + 2]) / db
    return total


def near_spheres():
    """kernel(p, x, n, margin) -> (ptr, idx): for every point ``p[j]`` the spheres (centres ``x[3i:3i+3]``,
    radii ``x[3n + i]``) whose radius plus ``margin`` reaches it, as CSR arrays (``idx[ptr[j]:ptr[j+1]]``).

    Returns
    -------
    numba function
    """
    return _near_spheres_kernel


def union_loss():
    """kernel(x, p, y, w, tau, n, ptr, idx, grad) -> loss, writing its gradient into ``grad``: the sum over
    points j of ``w[j] (o_j - y[j])**2``, with o_j = sigmoid(max_i (r_i - |p_j - c_i|) / tau) the soft
    occupancy of the union of the spheres listed for j: the union's own boundary (the nearest sphere
    surface decides), blurred over ``tau``; a sum over spheres would move the blurred boundary out where
    spheres overlap and bias the fit inward. ``x`` holds the n centres then the n radii.

    Returns
    -------
    numba function
    """
    return _union_loss_kernel


def h_maxima_flood():
    """kernel(f, shifted, cand, h, shape, out): for each candidate voxel x0 (flat index into the C-order
    image of ``shape``, three axes), flood the voxels q reached through full connectivity with
    ``f[x0] - f[q] < h``; x0 is an h-maximum (``out[x0] = 1``) unless one of them has
    ``f[x0] - shifted[q] < h``. Those are the comparisons of skimage's reconstruction-based h-maxima.

    Returns
    -------
    numba function
    """
    return _h_maxima_flood_kernel


def waist_sweep():
    """kernel(dt, shape) -> (best, level): over the distinct positive values t of ``dt`` (flat, C order, of
    ``shape``, three axes) but the largest, the largest of (second-highest maximum among the components of
    {dt > t}, full connectivity) - t, and the lowest t that reaches it (NaN when no level has two
    components). One sweep down the values with a union-find: a component's maximum is the value of its
    first voxel, so of two components that join the later-born dies, and the two oldest alive are the
    two highest.

    Returns
    -------
    numba function
    """
    return _waist_sweep_kernel


def sphere_fit():
    """kernel(v, faces, edges, (inc_ptr, inc_idx), (w_ptr, w_idx, w_dat), phi, sp, (lo, hi, smooth, steps, share,
    stop)) -> steps taken, moving ``v`` in place: the level-set steps of `grainforge.refine.fit_sphere_mesh`
    (each vertex along its area-weighted normal by -clip(phi, lo, hi), phi trilinear with edge values
    repeated, plus ``smooth`` times the umbrella Laplacian; each displacement capped at ``share`` of the
    shortest edge), until the mean |phi| at the vertices is below ``stop``. The same steps as the numpy
    form, in one compiled loop: that form spent its time calling numpy on 642 vertices sixty times a grain.

    Returns
    -------
    numba function
    """
    return _sphere_fit_kernel


def taubin_steps():
    """kernel(v, w_ptr, w_idx, w_dat, lamb, nu, iterations), moving ``v`` ((V, 3), C order) in place: the
    iterations of `grainforge.mesh.taubin` (v += lamb (W v - v), then v -= nu (W v - v)) with the CSR
    arrays of the umbrella matrix W, each product summed in the CSR order as scipy's: the same vertices, bit
    for bit, without two sparse products and four temporaries per iteration on every grain measured.

    Returns
    -------
    numba function
    """
    return _taubin_kernel


def mesh_mass():
    """kernel(v, faces) -> (6 V / 6, area, o, first, second): the sums of `grainforge.mesh.mass_numpy` over
    the tetrahedra (o, a, b, c) of a closed mesh, o the vertices' mean, in one loop over the faces (volume,
    area, sum of 6V s / 24 and of 6V (a a^T + b b^T + c c^T + s s^T) / 120, s = a + b + c).

    Returns
    -------
    numba function
    """
    return _mesh_mass_kernel


def mesh_volume():
    """kernel(v, faces) -> the enclosed volume sum of a . (b x c) / 6 over the faces, relative to the vertices'
    mean (minus `grainforge.mesh.signed_volume`, the refine meshes' sign).

    Returns
    -------
    numba function
    """
    return _mesh_volume_kernel


def bounded_flip():
    """kernel(v, new, edges, faces, share) -> (cand, flipped): the step v -> new with each vertex's displacement
    capped at ``share`` of the mesh's shortest edge (`grainforge.mesh.bounded_step`), and whether a face of the
    result turned by more than 90 degrees against v's (the evolution's refusal test).

    Returns
    -------
    numba function
    """
    return _bounded_flip_kernel
