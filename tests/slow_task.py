"""A task for `grainforge.parallel.pmap` that marks its worker and sleeps (tests/test_faults.py)."""

import os
import time
from pathlib import Path


def slow(folder):
    Path(folder, f"worker-{os.getpid()}").write_text("")
    time.sleep(120)
    return os.getpid()
