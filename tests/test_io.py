import hashlib

import numpy as np
import pytest
import tifffile

from grainforge.errors import InputError
from grainforge.io import check_image, check_spacing, read_image, write_json, write_tiff
from grainforge.io.atomic import atomic_path

from conftest import SHARED_SNOW


@pytest.fixture()
def volume():
    return np.random.default_rng(0).integers(0, 4000, size=(5, 7, 9), dtype=np.uint16)


def test_multipage_tiff_roundtrip_with_spacing(tmp_path, volume):
    path = write_tiff(tmp_path / "v.tif", volume, spacing=(2.0, 0.5, 0.5))
    img = read_image(path, spacing=(2.0, 0.5, 0.5), ndim=3)
    assert np.array_equal(img.data, volume)
    assert img.spacing == (2.0, 0.5, 0.5)
    assert img.voxel_volume == pytest.approx(0.5)
    assert "v.tif" in repr(img)


def test_folder_of_slices_in_natural_order(tmp_path, volume):
    folder = tmp_path / "slices"
    folder.mkdir()
    for i, sl in enumerate(volume):
        tifffile.imwrite(folder / f"slice_{i + 1}.tif", sl)  # slice_10 must come after slice_9
    img = read_image(folder, spacing=3.0)
    assert np.array_equal(img.data, volume)
    assert img.spacing == (3.0, 3.0, 3.0)


def test_folder_with_mismatched_slice(tmp_path, volume):
    folder = tmp_path / "slices"
    folder.mkdir()
    tifffile.imwrite(folder / "a1.tif", volume[0])
    tifffile.imwrite(folder / "a2.tif", volume[0, :3])
    with pytest.raises(InputError, match="a2.tif.*shape"):
        read_image(folder)


def test_empty_folder(tmp_path):
    with pytest.raises(InputError, match="no TIFF slices"):
        read_image(tmp_path)


def test_npy_2d_and_3d(tmp_path, volume):
    np.save(tmp_path / "v.npy", volume)
    np.save(tmp_path / "s.npy", volume[0])
    assert read_image(tmp_path / "v.npy").shape == volume.shape
    img2 = read_image(tmp_path / "s.npy", spacing=(1.0, 2.0))
    assert img2.ndim == 2 and img2.spacing == (1.0, 2.0)


@pytest.mark.parametrize("order", ["little", "big"])
def test_raw_byte_orders(tmp_path, volume, order):
    path = tmp_path / "v.raw"
    volume.astype(volume.dtype.newbyteorder("<" if order == "little" else ">")).tofile(path)
    img = read_image(path, shape=volume.shape, dtype="uint16", byte_order=order)
    assert np.array_equal(img.data, volume)


def test_raw_with_header_offset(tmp_path, volume):
    path = tmp_path / "v.raw"
    path.write_bytes(b"H" * 64 + volume.tobytes())
    assert np.array_equal(read_image(path, shape=volume.shape, dtype="uint16", offset=64).data, volume)


def test_raw_size_mismatch_names_file_and_sizes(tmp_path, volume):
    path = tmp_path / "v.raw"
    volume.tofile(path)
    with pytest.raises(InputError, match=r"v\.raw.*630 bytes.*needs 1260"):
        read_image(path, shape=(10, 7, 9), dtype="uint16")


def test_raw_needs_layout(tmp_path, volume):
    path = tmp_path / "v.raw"
    volume.tofile(path)
    with pytest.raises(InputError, match="needs shape= and dtype="):
        read_image(path)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="nope.tif: no such file"):
        read_image(tmp_path / "nope.tif")


def test_unreadable_tiff(tmp_path):
    bad = tmp_path / "bad.tif"
    bad.write_bytes(b"this is not a tiff at all")
    with pytest.raises(InputError, match="bad.tif: cannot be read as a TIFF"):
        read_image(bad)


def test_unreadable_npy(tmp_path):
    bad = tmp_path / "bad.npy"
    bad.write_bytes(b"garbage")
    with pytest.raises(InputError, match="bad.npy: cannot be read"):
        read_image(bad)


def test_unknown_suffix(tmp_path):
    p = tmp_path / "x.png"
    p.write_bytes(b"")
    with pytest.raises(InputError, match="unknown image format '.png'"):
        read_image(p)


def test_single_page_tiff_when_3d_asked(tmp_path, volume):
    path = tmp_path / "one.tif"
    tifffile.imwrite(path, volume[0])
    with pytest.raises(InputError, match="one.tif: expected a 3D image, got 2D.*one page"):
        read_image(path, ndim=3)


def test_float_image_with_nan(tmp_path):
    a = np.ones((4, 4, 4), np.float32)
    a[1, 2, 3] = np.nan
    np.save(tmp_path / "nan.npy", a)
    with pytest.raises(InputError, match="nan.npy: image holds 1 NaN"):
        read_image(tmp_path / "nan.npy")


@pytest.mark.parametrize("spacing", [np.nan, 0.0, -1.0, (1.0, np.inf, 1.0), (1.0, 1.0), "abc"])
def test_bad_spacing(spacing):
    with pytest.raises(InputError, match="spacing"):
        check_spacing(spacing, 3)


def test_bad_spacing_names_file(tmp_path, volume):
    np.save(tmp_path / "v.npy", volume)
    with pytest.raises(InputError, match=r"v\.npy: spacing must be finite and positive"):
        read_image(tmp_path / "v.npy", spacing=(1.0, float("nan"), 1.0))


@pytest.mark.parametrize(
    "data, message",
    [
        (np.array([["a", "b"], ["c", "d"]]), "numeric or boolean"),
        (np.zeros((3, 3), complex), "must be real"),
        (np.zeros((2, 2, 2, 2)), "2D or 3D"),
        (np.zeros((1, 5, 5)), "at least 2 voxels"),
    ],
)
def test_check_image_rejects(data, message):
    with pytest.raises(InputError, match=message):
        check_image(data)


def test_bundled_snow_is_the_shared_scan(snow):
    import grainforge.data

    digest = hashlib.sha256(grainforge.data.snow_path().read_bytes()).hexdigest()
    assert digest == grainforge.data.SNOW_SHA256
    if SHARED_SNOW.exists():
        assert hashlib.sha256(SHARED_SNOW.read_bytes()).hexdigest() == digest
    assert snow.shape == (100, 100, 100) and snow.data.dtype == np.uint16
    assert 6000 < snow.data.min() < snow.data.max() < 41000


def test_atomic_write_leaves_old_file_on_failure(tmp_path):
    target = tmp_path / "summary.json"
    write_json(target, {"a": 1})
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("crash mid-write")
    assert target.read_text().strip().startswith("{") and '"a": 1' in target.read_text()
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]  # no temporary left behind


def test_write_json_nan_becomes_null(tmp_path):
    import json

    write_json(tmp_path / "s.json", {"x": float("nan"), "y": np.float32(2.5), "z": np.arange(2)})
    assert json.loads((tmp_path / "s.json").read_text()) == {"x": None, "y": 2.5, "z": [0, 1]}
