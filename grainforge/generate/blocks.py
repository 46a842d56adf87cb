"""Blocked generation: one pack cut into blocks, the blocks that do not touch generated at the same time.

The grid is cut into a regular lattice of blocks (`plan_blocks`). Each block has a colour, its index's parity
along every cut axis, and the colours are generated one after the other (a phase each): two blocks of one
colour never touch, so a phase's blocks run in parallel. A block whose parity is odd along an axis comes after
its two neighbours along it, and its window reaches into both (up to a template, at most half a block). There it
makes again the neighbours' grains that end at its faces and lie whole in the window, with the pore space nearest
them (`_face_grains`): a block made first ends its grains flat at its faces, since it saw nothing beyond them. The
other voxels of the neighbours condition it, as the patches pasted before a patch do (`simulate` with them
``frozen``): the search matches them, the cut keeps them, the grains pasted across are merged with theirs, the
grains a seam cuts are re-simulated and smoothed. Slabs along z are the default (``block = "auto"``): two phases,
and for a cylinder every block of a phase the same size.

Labels are unique across blocks without a coordinator: block ``i`` numbers its new grains from
``(i + 1) * STRIDE``, and a grain continued from a neighbour keeps the neighbour's label; the assembled pack is
numbered 1..n again. Every block draws from its own stream (``numpy.random.SeedSequence(seed).spawn``), so the
pack does not depend on the number of workers or on the order they finish in.

The labels, seams and disagreement counts live in a zarr store chunked by block (`open_store`), which the
workers read and write themselves; a block's record (``records/<i>.json``) marks it finished, so a rerun of the same
pack reuses the blocks it finds there.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import GrainforgeError, InputError
from .cut import CUT_FRACTION, MERGE_FRACTION
from .options import GenerateOptions

__all__ = ["Block", "STRIDE", "plan_blocks", "generate_blocked", "run_block", "open_store", "check_assembly_memory"]

log = logging.getLogger(__name__)

#: block ``i`` numbers its new grains from ``(i + 1) * STRIDE`` (int32 labels: at most 2046 blocks)
STRIDE = 2**20
MAX_BLOCKS = 2**31 // STRIDE - 2
#: ``block = "auto"``: slabs along z of this many templates; y and x are cut only where longer than
#: `AUTO_CUT_FROM` templates, into blocks of `AUTO_SIDE` templates
AUTO_SLAB = 2
AUTO_CUT_FROM = 16
AUTO_SIDE = 8
#: fewer blocks than this: the grid is generated in one piece (no cluster)
MIN_BLOCKS = 4
#: bytes a voxel of the assembled pack in one process: labels (int32) and their renumbering, seams (float32),
#: disagreement counts, the container and the measurement after it (a 400^3 box in one piece peaks at 1.79 GiB,
#: 30 bytes a voxel, docs/benchmarks.md)
ASSEMBLED_BYTES_PER_VOXEL = 30


@dataclass(frozen=True)
class Block:
    """One block of a blocked generation, as (start, stop) per axis: its core (the voxels it makes) and its window
    (the core and the reach into the neighbours made before it, whose voxels condition it and whose grains at its
    faces it makes again); its phase; and the lattice's block size (``size``)."""

    index: int
    phase: int
    core: tuple
    window: tuple
    size: tuple = ()

    @property
    def core_slices(self) -> tuple:
        return tuple(slice(a, b) for a, b in self.core)

    @property
    def window_slices(self) -> tuple:
        return tuple(slice(a, b) for a, b in self.window)

    @property
    def core_in_window(self) -> tuple:
        return tuple(slice(a - w, b - w) for (a, b), (w, _) in zip(self.core, self.window))


def plan_blocks(shape, template, overlap, block="auto") -> list[Block]:
    """The blocks of a grid, in phase order; an empty list when the grid is too small for blocks.

    A block odd along an axis reaches into its two neighbours there (made before it) by a template, at most half
    the block and at least the overlap, so that the grains they ended at its faces fit whole in its window (and
    two windows of a phase never overlap). With the neighbours' grains frozen there instead, about 90 grains
    ended flat at each face of the snow's 3000-grain cylinder, against one or two at the same planes in one piece
    (docs/benchmarks.md).

    Parameters
    ----------
    shape : sequence of int
        The grid, voxels.
    template, overlap : sequence of int
        The patch size and overlap (voxels per axis).
    block : "auto", "none" or sequence of int
        The block size per axis; "auto": slabs along axis 0 of `AUTO_SLAB` templates
        (the other axes cut only where longer than `AUTO_CUT_FROM` templates); "none": no blocks.

    Returns
    -------
    list of Block
        Fewer than `MIN_BLOCKS` blocks (``block = "auto"``) or one block give an empty list.
    """
    shape, template, overlap = (tuple(int(v) for v in x) for x in (shape, template, overlap))
    ndim = len(shape)
    if isinstance(block, str):
        if block == "none":
            return []
        if block != "auto":
            raise InputError(f"[parallel] block must be 'auto', 'none' or {ndim} sizes in voxels, got {block!r}")
        size = [AUTO_SLAB * template[0]] + [
            AUTO_SIDE * t if n > AUTO_CUT_FROM * t else n for n, t in zip(shape[1:], template[1:])
        ]
    else:
        size = [int(v) for v in np.atleast_1d(block)]
        if len(size) != ndim:
            raise InputError(f"[parallel] block must give {ndim} sizes (one per axis), got {block!r}")
        for s, t, o in zip(size, template, overlap):
            if s < t or s < 2 * o + 1:
                raise InputError(
                    f"[parallel] block {block!r}: each side must be at least the template {template} and more "
                    f"than twice the overlap {overlap}; give larger blocks"
                )
    counts = [max(1, n // s) for n, s in zip(shape, size)]
    total = int(np.prod(counts))
    if total == 1 or (block == "auto" and total < MIN_BLOCKS):
        return []
    if total > MAX_BLOCKS:
        raise InputError(f"{total} blocks is more than {MAX_BLOCKS}: give larger blocks ([parallel] block)")
    cut_axes = [a for a in range(ndim) if counts[a] > 1]
    reach = [max(o, min(t, s // 2)) if c > 1 else 0 for o, t, s, c in zip(overlap, template, size, counts)]
    blocks = []
    for idx in itertools.product(*(range(c) for c in counts)):
        core = tuple(
            (i * s, n if i == c - 1 else (i + 1) * s) for i, s, c, n in zip(idx, size, counts, shape)
        )  # the last block of an axis takes the rest
        odd = [idx[a] % 2 for a in range(ndim)]
        phase = sum(odd[a] << r for r, a in enumerate(cut_axes))
        window = tuple(
            (max(0, a - e), min(n, b + e)) if odd[ax] else (a, b)
            for ax, ((a, b), e, n) in enumerate(zip(core, reach, shape))
        )
        blocks.append((phase, core, window))
    blocks.sort(key=lambda b: b[0])
    return [Block(i, p, c, w, tuple(size)) for i, (p, c, w) in enumerate(blocks)]


def check_assembly_memory(shape) -> None:
    """`InputError` when a pack on this grid would not fit this machine's available memory.

    Blocks are made and stored by block, but the pack is read back whole for the stages after generate
    (`ASSEMBLED_BYTES_PER_VOXEL`), as a pack made in one piece is: said before the grid is made.

    Parameters
    ----------
    shape : sequence of int
        The grid.
    """
    import psutil

    need = float(np.prod([int(v) for v in shape])) * ASSEMBLED_BYTES_PER_VOXEL
    have = float(psutil.virtual_memory().available)
    if need > 0.8 * have:
        raise InputError(
            f"the pack's grid {tuple(int(v) for v in shape)} needs about {need / 2**30:.1f} GiB in one process (its "
            f"labels, seams and flags, read whole by the stages after generate, {ASSEMBLED_BYTES_PER_VOXEL} bytes a "
            f"voxel), and this machine has {have / 2**30:.1f} GiB available: give a smaller grid, or run on a machine "
            f"with more memory"
        )


def chunk_shape(blocks: list[Block], shape) -> tuple:
    """The store's chunks: the blocks' size (a block writes its window under a lock on a cluster, `_write_lock`)."""
    return tuple(min(s, n) for s, n in zip(blocks[0].size, shape))


def open_store(path, shape, chunks, key: str, mask):
    """The zarr group of a blocked pack: ``labels`` (int32), ``seam`` (float32), ``disagreement`` (uint8),
    ``done`` (bool: made), ``mask`` (bool), chunked by block; made anew (its finished blocks forgotten) when
    ``key`` differs.

    Parameters
    ----------
    path : path-like
        The store's folder.
    shape, chunks : tuple of int
        The grid and the chunks.
    key : str
        What the pack depends on (`pack_key`).
    mask : ndarray of bool
        The container, written when the store is made.

    Returns
    -------
    zarr.Group
    """
    import shutil

    import zarr

    path = Path(path)
    if path.exists():
        try:
            root = zarr.open_group(str(path), mode="r+")
            if root.attrs.get("key") == key:
                return root
        except Exception:  # noqa: BLE001 - a store of another version or a half-made one: made again
            pass
        shutil.rmtree(path)
    root = zarr.open_group(str(path), mode="w")
    arrays = (("labels", "int32"), ("seam", "float32"), ("disagreement", "uint8"), ("done", "bool"), ("mask", "bool"))
    for name, dtype in arrays:
        root.create_array(name, shape=tuple(shape), chunks=tuple(chunks), dtype=dtype, fill_value=0)
    root["mask"][...] = mask
    (path / "records").mkdir(exist_ok=True)
    root.attrs["key"] = key
    return root


def pack_key(training, mask, opts: GenerateOptions, seed: int, blocks: list[Block]) -> str:
    """A hash of everything a blocked pack depends on: the scan's labels, the container, the options, the
    seed and the blocks."""
    from ..generate.search import training_labels

    h = hashlib.sha256()
    h.update(np.ascontiguousarray(training_labels(training)).tobytes())
    h.update(np.packbits(np.asarray(mask, bool)).tobytes())
    h.update(repr((sorted(vars(opts).items()), int(seed), [(b.core, b.window) for b in blocks])).encode())
    return h.hexdigest()[:20]


def _done_path(store, index: int) -> Path:
    return Path(store) / "records" / f"{index}.json"


def run_block(block: Block, training, opts: GenerateOptions, seed, store, spacing, min_size: int) -> dict:
    """Generate one block into the store: read its window, free the neighbours' grains at its faces
    (`_face_grains`), simulate it with the neighbours' other voxels frozen, give its grains their pack-wide labels,
    write its core, the freed voxels and its record.

    Parameters
    ----------
    block : Block
        The block.
    training : Sample or ndarray of int
        The scan.
    opts : GenerateOptions
        The options, template and overlap resolved.
    seed : numpy.random.SeedSequence
        The block's own stream.
    store : path-like
        The zarr store (`open_store`).
    spacing : tuple of float
        The pack's voxel size.
    min_size : int
        The scan's smallest grain, voxels: smaller pieces of the block's new grains become void.

    Returns
    -------
    dict
        The block's record: ``index``, ``cut`` (the pack-wide labels of the grains a seam cut), ``patches``,
        ``resimulated``, ``smoothed``, ``relabel``, ``grains`` (its new grains).
    """
    import time

    import zarr

    from .paste import make_problem
    from .run import simulate

    t0, c0 = time.perf_counter(), time.process_time()
    root = zarr.open_group(str(store), mode="r+")
    win = block.window_slices
    result = _result_path(store, block.index)
    if result.exists():  # made, and stopped before its record: written again as it was made
        record = _apply_result(root, win, result, store)
    else:
        record = dict(index=block.index, cut=[], patches=0, resimulated=0, smoothed=0, relabel="", grains=0)
        mask = np.asarray(root["mask"][win])
        done = np.asarray(root["done"][win])
        prev = np.asarray(root["labels"][win]).astype(np.int64)
        frozen, todo = done & mask, mask & ~done
        freed = _face_grains(block, prev, frozen, root["labels"].shape)
        frozen, todo = frozen & ~freed, todo | freed
        prev = np.where(freed, 0, prev)
        if todo.any():
            hard = np.full(mask.shape, -1, np.int8)
            hard[frozen] = prev[frozen] > 0
            problem = make_problem(training, mask, opts, hard if frozen.any() else None, spacing)
            if frozen.any():
                problem = replace(problem, frozen=frozen, prefill=np.where(frozen, prev, 0))
            from ..parallel import one_process

            with one_process():  # beside the other workers: no pool of its own
                sim = simulate(problem, opts, training, np.random.default_rng(seed))
            out, keep, cut_ids = _global_labels(block, sim.labels, sim.cut, prev, frozen, todo, min_size)
            made = np.unique(out[keep])
            record.update(
                cut=sorted(int(v) for v in cut_ids),
                patches=int(sim.canvas.patches),
                resimulated=int(sim.resimulated),
                smoothed=int(sim.smoothed),
                relabel=sim.relabel,
                grains=int(np.count_nonzero(made >= (block.index + 1) * STRIDE)),
            )
            # the block's voxels to a file of their own first, then into the arrays: a block stopped part way
            # through its writes is written again from the file, not made again on what it half changed
            _save_result(result, keep, out[keep], sim.canvas.seam[keep], sim.canvas.disagreement[keep], record)
            record = _apply_result(root, win, result, store)
    from ..io.atomic import write_json

    record["seconds"] = time.perf_counter() - t0
    record["cpu_seconds"] = time.process_time() - c0
    import resource

    record["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # this process's, so far
    record["pid"] = os.getpid()
    write_json(_done_path(store, block.index), record)
    return record


def _result_path(store, index: int) -> Path:
    return Path(store) / "records" / f"{index}.npz"


def _save_result(path: Path, keep, labels, seam, disagreement, record) -> None:
    """A block's voxels (``keep`` in its window) and its record, written whole or not at all."""
    from ..io.atomic import atomic_path

    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, keep=np.packbits(keep.ravel()), shape=np.asarray(keep.shape), labels=labels,
                            seam=seam, disagreement=disagreement, record=np.asarray(json.dumps(record)))  # fmt: skip


def _apply_result(root, win, path: Path, store) -> dict:
    """Write a block's saved voxels into the store's arrays; its record."""
    with np.load(path) as z:
        shape = tuple(int(v) for v in z["shape"])
        keep = np.unpackbits(z["keep"], count=int(np.prod(shape))).reshape(shape).astype(bool)
        with _write_lock(store):  # the window's voxels are this block's alone in its phase, but not their chunks
            arrays = (("labels", z["labels"], np.int32), ("seam", z["seam"], np.float32),
                      ("disagreement", z["disagreement"], np.uint8), ("done", True, bool))  # fmt: skip
            for name, values, dtype in arrays:
                arr = np.asarray(root[name][win])
                arr[keep] = values
                root[name][win] = arr.astype(dtype)
        return json.loads(str(z["record"]))


def _face_grains(block: Block, prev, frozen, grid):
    """The voxels of the neighbours' grains at the block's core faces that lie whole inside its window: the block
    makes them again (they ended at a face of the block that made them, which saw nothing beyond it), with the pore
    voxels nearer them than any other grain.

    A grain at a face has a voxel in the layer next to the core; it lies whole inside the window when it has no
    voxel on a face of the window inside the grid (where it could go on)."""
    ndim = prev.ndim
    core = block.core_in_window
    at_face, on_edge = [], []
    for axis in range(ndim):
        c = core[axis]
        for outside in (c.start - 1, c.stop):
            if 0 <= outside < prev.shape[axis]:
                sl = list(core)
                sl[axis] = outside
                at_face.append(prev[tuple(sl)][frozen[tuple(sl)]])
        wlo, whi = block.window[axis]
        for edge, inside in ((0, wlo > 0), (-1, whi < grid[axis])):
            if inside:
                sl = [slice(None)] * ndim
                sl[axis] = edge
                on_edge.append(prev[tuple(sl)].ravel())
    if not at_face:
        return np.zeros(prev.shape, bool)
    ids = np.unique(np.concatenate(at_face))
    ids = np.setdiff1d(ids[ids > 0], np.concatenate(on_edge) if on_edge else [])
    if ids.size == 0:
        return np.zeros(prev.shape, bool)
    # and the pore space nearest them: a grain's voxels alone, made again, could only hold less solid
    from scipy import ndimage as ndi

    nearest = np.empty((ndim, *prev.shape), np.int32)
    ndi.distance_transform_edt(prev == 0, return_distances=False, return_indices=True, indices=nearest)
    owner = prev[tuple(nearest)]
    return frozen & np.isin(owner, ids)


def _write_lock(store):
    """A lock around a block's writes on a Dask worker (chunks that two blocks of a phase write parts of); none in
    one process."""
    import contextlib

    try:
        from distributed import Lock, get_worker

        get_worker()
    except (ImportError, ValueError):
        return contextlib.nullcontext()
    return Lock(f"grainforge-store-{Path(store).resolve()}")


def _global_labels(block: Block, lab, cut, prev, frozen, todo, min_size: int):
    """A block's window labels (1..n) as pack-wide labels, the voxels it makes, and the pack-wide labels a seam cut.

    It makes every voxel of ``todo`` (its core and the freed grains). A window grain
    whose voxels among the neighbours' are mostly one neighbour's grain, and hold most of that grain's voxels there
    (`MERGE_FRACTION`, mutual), continues it and takes its label; the others are new. A new grain that gave up at
    least `CUT_FRACTION` of itself to the neighbours' voxels (which stay as they were) is cut, and so is a
    neighbour's grain whose face on the plane of the block's core meets other grains or void more than itself (it
    ended at that plane and was not continued)."""
    n = int(lab.max())
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    both = frozen & (lab > 0) & (prev > 0)
    glob = np.zeros(n + 1, np.int64)
    cut_ids = set()
    in_frozen = np.bincount(lab[frozen], minlength=n + 1)
    if both.any():
        pairs, counts = np.unique(np.stack([lab[both], prev[both]]), axis=1, return_counts=True)
        g_ids, g_counts = np.unique(prev[frozen & (prev > 0)], return_counts=True)
        g_size = dict(zip(g_ids.tolist(), g_counts.tolist()))
        best = {}
        for (a, g), c in zip(pairs.T.tolist(), counts.tolist()):
            if c > best.get(a, (0, 0))[1]:
                best[a] = (g, c)
        for a, (g, c) in best.items():
            if c >= MERGE_FRACTION * in_frozen[a] and c >= MERGE_FRACTION * g_size[g]:
                glob[a] = g
                if a - 1 < cut.size and cut[a - 1]:
                    cut_ids.add(g)
    keep = todo
    in_kept = np.bincount(lab[keep], minlength=n + 1)
    fresh = np.flatnonzero((glob == 0) & (in_kept > 0))
    fresh = fresh[fresh > 0]
    small = fresh[in_kept[fresh] < min_size]  # a sliver of a grain that lies mostly among the neighbours'
    fresh = fresh[in_kept[fresh] >= min_size]
    glob[fresh] = (block.index + 1) * STRIDE + np.arange(1, fresh.size + 1)
    glob[small] = 0
    for a in fresh.tolist():
        lost = in_frozen[a] >= max(3, CUT_FRACTION * sizes[a])
        if lost or (a - 1 < cut.size and cut[a - 1]):
            cut_ids.add(int(glob[a]))
    out = glob[lab]
    # a neighbour's grain that ends at the plane of the block's core: its voxels there meet other grains or void
    full = np.where(keep, out, np.where(frozen, prev, -1))
    shared = {}
    core = block.core_in_window
    for axis in range(lab.ndim):
        c = core[axis]
        for outside, inside in ((c.start - 1, c.start), (c.stop, c.stop - 1)):
            if not (0 <= outside < lab.shape[axis]):
                continue
            a_sl, b_sl = list(core), list(core)
            a_sl[axis], b_sl[axis] = outside, inside
            a_sl, b_sl = tuple(a_sl), tuple(b_sl)
            face = frozen[a_sl] & (prev[a_sl] > 0) & (full[b_sl] >= 0)
            if not face.any():
                continue
            mine = prev[a_sl][face]
            for g, same in zip(mine.tolist(), (mine == full[b_sl][face]).tolist()):
                s = shared.setdefault(g, [0, 0])
                s[0 if same else 1] += 1
    g_in = np.unique(prev[frozen & (prev > 0)], return_counts=True)
    g_window = dict(zip(g_in[0].tolist(), g_in[1].tolist()))
    for g, (same, other) in shared.items():
        if other >= max(3, CUT_FRACTION * g_window.get(g, 0)) and other > same:
            cut_ids.add(int(g))
    return out, keep, cut_ids


def generate_blocked(
    training, mask, opts: GenerateOptions, blocks: list[Block], *, seed: int, store, client=None, spacing=None,
    progress: bool = False, info: dict | None = None,
):  # fmt: skip
    """Generate a pack block by block (`run_block`), the blocks of a phase at the same time on a Dask client.

    Parameters
    ----------
    training : Sample or ndarray of int
        The scan.
    mask : ndarray of bool
        The container on the grid.
    opts : GenerateOptions
        The options (template and overlap resolved, `GenerateOptions` with numbers).
    blocks : list of Block
        `plan_blocks`' blocks.
    seed : int
        The pack's seed: block ``i`` draws from ``SeedSequence(seed).spawn(len(blocks))[i]``.
    store : path-like
        The zarr store's folder (made, or reused when it holds this pack's finished blocks).
    client : distributed.Client, optional
        Where the blocks run; in this process when None.
    spacing : tuple of float, optional
        The pack's voxel size (the scan's by default).
    progress : bool
        A progress bar over the blocks.
    info : dict, optional
        Filled with ``blocks``, ``reused`` (blocks found finished in the store) and ``block_seconds`` (each
        block's, in block order).

    Returns
    -------
    Pack
        Its labels read back from the store, numbered 1..n.
    """
    from .paste import make_problem
    from .relabel import choose_relabel, min_grain_size

    if not blocks:
        raise InputError("no blocks to generate: the grid is too small for blocks (plan_blocks); use generate")
    check_assembly_memory(mask.shape)
    problem = make_problem(training, mask, opts, None, spacing)
    opts = replace(opts, template=problem.template, overlap=problem.overlap)
    judged = opts.relabel == "auto" and hasattr(training, "shape_names")
    if opts.relabel == "auto" and not judged:
        opts = replace(opts, relabel=choose_relabel(problem, opts))
    min_size = min_grain_size(problem)
    key = pack_key(training, mask, opts, seed, blocks)
    open_store(store, mask.shape, chunk_shape(blocks, mask.shape), key, mask)
    streams = np.random.SeedSequence(int(seed)).spawn(len(blocks))
    records = {}
    for b in blocks:
        p = _done_path(store, b.index)
        if p.exists():
            records[b.index] = json.loads(p.read_text())
    reused = len(records)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(blocks), initial=reused, desc="generate", unit="block")
    remote = None
    try:
        if client is not None:
            remote = client.scatter(training, broadcast=True)
        for phase in sorted({b.phase for b in blocks}):
            todo = [b for b in blocks if b.phase == phase and b.index not in records]
            if phase > 0 and judged:  # "auto" judged by phase 0's blocks: the majority names the rest
                chosen = [r["relabel"] for r in records.values() if r["relabel"]]
                if chosen:
                    way = max(("resegment", "pasted"), key=chosen.count)
                    opts = replace(opts, relabel=way)
            for rec in _run_phase(todo, remote if client is not None else training, opts, streams, store,
                                  problem.spacing, min_size, client, bar):  # fmt: skip
                records[rec["index"]] = rec
    finally:
        if bar is not None:
            bar.close()
    if info is not None:
        info.update(blocks=len(blocks), reused=reused, block_seconds=[records[b.index]["seconds"] for b in blocks])
    return _assemble(store, mask, problem, opts, records, blocks, reused)


def _run_phase(todo, training, opts, streams, store, spacing, min_size, client, bar):
    """The blocks of one phase, in this process or on the client; their records as they finish."""
    if client is None:
        for b in todo:
            rec = run_block(b, training, opts, streams[b.index], store, spacing, min_size)
            if bar is not None:
                bar.update()
            yield rec
        return
    from distributed import as_completed

    futures = [
        client.submit(run_block, b, training, opts, streams[b.index], str(store), spacing, min_size,
                      key=f"grainforge-block-{b.index}-{os.getpid()}-{id(todo)}", pure=False, retries=2)
        for b in todo
    ]  # fmt: skip
    try:
        for fut in as_completed(futures):
            try:
                rec = fut.result()
            except Exception as exc:
                if type(exc).__name__ == "KilledWorker":
                    raise InputError(
                        f"the workers running a block of the pack died {exc.args[-1] if exc.args else ''} times "
                        f"(out of memory?): give smaller blocks ([parallel] block) or fewer workers with more "
                        f"memory each; the finished blocks are kept and a rerun reuses them"
                    ) from None
                raise
            if bar is not None:
                bar.update()
            yield rec
    finally:
        for fut in futures:
            fut.cancel()


def _assemble(store, mask, problem, opts, records, blocks, reused):
    """The finished store as one in-memory Pack: labels 1..n, the seam and wall flags, the counts."""
    import zarr
    from skimage.segmentation import relabel_sequential

    from .grains import one_piece_per_label
    from .pack import Pack
    from .wall import wall_rule

    root = zarr.open_group(str(store), mode="r")
    labels = np.asarray(root["labels"][...])
    undone = int(np.count_nonzero(mask & ~np.asarray(root["done"][...])))
    if undone:
        raise GrainforgeError(
            f"{undone} voxels of the pack were left undone by its blocks ({store}); this is a bug in grainforge: "
            f'run with [parallel] block = "none" and report it'
        )
    labels[~mask] = 0
    final, fw, _ = relabel_sequential(labels)
    cut = np.zeros(int(final.max()), bool)
    cut_ids = np.asarray(sorted({g for r in records.values() for g in r["cut"]}), np.int64)
    if cut_ids.size:
        mapped = np.asarray(fw[cut_ids])
        cut[mapped[mapped > 0] - 1] = True
    final, cut = one_piece_per_label(final, cut)
    final, cut, wall_cut = wall_rule(final, mask, cut, opts.wall)
    if not final.any():
        raise InputError(
            f"the pack holds no grain: its container holds {int(mask.sum())} voxels and no scan grain of at least "
            f"the segmentation's min_size fits in it whole; give a larger container (grid shape or mask)"
        )
    ways = [r["relabel"] for r in records.values() if r["relabel"]]
    pack = Pack(
        labels=final.astype(np.int32),
        mask=mask,
        spacing=problem.spacing,
        seam=np.asarray(root["seam"][...]),
        disagreement=np.asarray(root["disagreement"][...]),
        seam_cut=cut,
        wall_cut=wall_cut,
        patches=sum(r["patches"] for r in records.values()),
        resimulated=sum(r["resimulated"] for r in records.values()),
        smoothed=sum(r["smoothed"] for r in records.values()),
        template=problem.template,
        overlap=problem.overlap,
        relabel=max(set(ways), key=ways.count) if ways else opts.relabel,
    )
    log.info("generated %s from %d blocks (%d reused)", pack, len(blocks), reused)
    return pack
