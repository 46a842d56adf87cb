"""The demo's pack, refined pack and bodies as content hashes: the same code gives the same bytes.

Runs the demo scene (`examples/snow.toml`) up to its bodies (labels, pack, refined pack, clumps, templates,
meshes; no settle) into OUT, then prints one SHA-256 per output: a TIFF's pixels with their shape and dtype, an
npz's arrays, a text or STL file's bytes. With ``--save FILE`` the hashes are written as JSON; with ``--against
FILE`` they are compared with a saved set and the script exits 1 on any difference, naming the outputs.

A refactoring that must not change results is run once before (``--save``) and once after (``--against``).

Run:  python benchmarks/demo_hashes.py OUT [--no-run] [--save hashes.json | --against hashes.json]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

OUTPUTS = ["labels", "pack", "refined_pack", "clumps", "templates", "meshes"]


def _digest_arrays(arrays) -> str:
    h = hashlib.sha256()
    for name, a in arrays:
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def content_hash(path: Path) -> str:
    """SHA-256 of what a file holds: pixels for a TIFF, arrays for an npz, bytes otherwise.

    Parameters
    ----------
    path : Path
        The file.

    Returns
    -------
    str
        The hex digest; a TIFF's or npz's time stamps and compression settings do not enter it.
    """
    import numpy as np

    if path.suffix in (".tif", ".tiff"):
        import tifffile

        return _digest_arrays([("", tifffile.imread(path))])
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            return _digest_arrays([(k, z[k]) for k in sorted(z.files)])
    return hashlib.sha256(path.read_bytes()).hexdigest()


def demo_hashes(out: Path, run_demo: bool = True) -> dict[str, str]:
    """Run the demo up to its bodies into ``out`` and hash every output it published there.

    Parameters
    ----------
    out : Path
        The output folder (made if missing).
    run_demo : bool
        False: hash what ``out`` holds without running.

    Returns
    -------
    dict
        Relative path -> content hash, sorted by path.
    """
    import tomllib

    from grainforge.scene import parse_scene, run

    scene_file = Path(__file__).resolve().parents[1] / "examples" / "snow.toml"
    table = tomllib.loads(scene_file.read_text())
    table["outputs"] = OUTPUTS
    if run_demo:
        run(parse_scene(table, output=out.resolve()))
    wanted = {".tif", ".npz", ".stl", ".txt", ".csv"}
    files = [p for p in sorted(out.rglob("*")) if p.is_file() and p.suffix in wanted and ".cache" not in p.parts]
    return {str(p.relative_to(out)): content_hash(p) for p in files}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--no-run", action="store_true", help="hash what OUT holds, without running the demo")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--save", default=None)
    g.add_argument("--against", default=None)
    args = p.parse_args(argv)
    hashes = demo_hashes(Path(args.out), run_demo=not args.no_run)
    for name, h in hashes.items():
        print(f"{h[:16]}  {name}")
    if args.save:
        Path(args.save).write_text(json.dumps(hashes, indent=1) + "\n")
    if args.against:
        saved = json.loads(Path(args.against).read_text())
        differ = sorted(k for k in set(saved) | set(hashes) if saved.get(k) != hashes.get(k))
        if differ:
            print(f"{len(differ)} of {len(saved)} outputs differ: " + ", ".join(differ), file=sys.stderr)
            return 1
        print(f"all {len(saved)} outputs the same, bit for bit")
    return 0


if __name__ == "__main__":
    sys.exit(main())
