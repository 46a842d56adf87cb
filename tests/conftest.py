import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED_SNOW = ROOT.parent / "shared" / "data" / "snow" / "snow.tif"
sys.path.insert(0, str(Path(__file__).parent))  # tests/shapes.py


def require_engine(name: str) -> str:
    """Path of a DEM engine; skip with the reason when it is missing, but fail under CI (which installs it)."""
    exe = shutil.which(name)
    if exe is None:
        msg = f"{name} is not installed (make test installs it: apt-get install {name})"
        if os.environ.get("CI"):
            pytest.fail(f"{msg}; CI must run with the engines installed")
        pytest.skip(msg)
    return exe


@pytest.fixture(scope="session")
def snow():
    import grainforge.data

    return grainforge.data.snow()


@pytest.fixture(scope="session")
def snow_segmentation(snow):
    from grainforge.segment import segment

    return segment(snow)


@pytest.fixture(scope="session")
def snow_sample(snow_segmentation):
    from grainforge.sample import from_segmentation

    return from_segmentation(snow_segmentation)


@pytest.fixture()
def small_snow_npy(tmp_path, snow):
    """A 60^3 crop of the snow scan as .npy: fast scenes."""
    path = tmp_path / "crop.npy"
    np.save(path, snow.data[:60, :60, :60])
    return path
