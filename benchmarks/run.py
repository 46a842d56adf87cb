"""Run every benchmark and print its table: ``python benchmarks/run.py`` (``make bench``)."""

import runpy
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
BENCHMARKS = ["segment.py", "generate.py", "bodies.py", "settle.py"]

if __name__ == "__main__":
    for name in BENCHMARKS:
        print(f"\n## {name}\n", flush=True)
        sys.argv = [name]
        runpy.run_path(str(HERE / name), run_name="__main__")
