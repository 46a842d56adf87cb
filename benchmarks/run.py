"""Run every benchmark and print its table: ``python benchmarks/run.py`` (``make bench``)."""

import runpy
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
BENCHMARKS = [
    "segment.py",
    "real_inputs.py",
    "generate.py",
    "refine.py",
    "bodies.py",
    "settle.py",
    "settle_start.py",  # the demo's bodies: run `make demo` first
    "levelset.py",  # level sets against clumps, per grain of the demo's pack (the settles: --grains 0, hours)
    "validate.py",
    "tradeoffs.py",  # error against run time, every stage (about 25 minutes)
    "mechanics.py",  # the scan against generated packs in the same triaxial (about 30 minutes)
    "settle_scale.py",  # about 34 000 grains with LAMMPS under MPI (about an hour)
]
ARGS = {
    "validate.py": ["--n", "5"],  # 5 realizations here (about 20 minutes); its own default is 50
    "levelset.py": ["--grains", "120", "--no-settle"],
}

if __name__ == "__main__":
    for name in BENCHMARKS:
        print(f"\n## {name}\n", flush=True)
        sys.argv = [name, *ARGS.get(name, [])]
        runpy.run_path(str(HERE / name), run_name="__main__")
