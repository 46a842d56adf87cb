"""The options objects: checked when made, their fields taken as keywords by the functions that read them, and
every engine taking the same settle options."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from grainforge.errors import InputError


def test_settle_options_are_checked_when_made():
    from grainforge.engines import SettleOptions

    assert SettleOptions().engine == "yade"
    with pytest.raises(InputError, match="engine must be one of yade, liggghts, lammps, got 'abaqus'"):
        SettleOptions(engine="abaqus")
    with pytest.raises(InputError, match="start must be one of generated, pour"):
        SettleOptions(start="drop")
    with pytest.raises(InputError, match="unit"):
        SettleOptions(unit=float("nan"))
    with pytest.raises(InputError, match="less than two checks"):
        SettleOptions(max_steps=300, check_every=1000)
    with pytest.raises(InputError, match="threads must be"):
        SettleOptions(threads=0)
    with pytest.raises(InputError, match="damping must be in"):
        SettleOptions(damping=1.0)  # a deck field, checked through the settle's own deck options
    o = SettleOptions(max_steps=4000, check_every=500, dt=1e-5, v0=0.1)
    d = o.deck(dt=2e-5)
    assert (d.steps, d.check_every, d.dt, d.v0, d.study) == (4000, 500, 2e-5, 0.1, "settle")


def test_deck_options_allow_a_short_trial_run_but_not_a_bad_value():
    from grainforge.engines import DeckOptions

    assert DeckOptions(steps=300, check_every=1000).steps == 300  # a deck may stop before two checks
    for bad, match in (
        ({"study": "shear"}, "study must be one of settle, compression"),
        ({"steps": 0}, "steps must be a whole number"),
        ({"v0": -1.0}, "v0"),
        ({"strain": 1.5}, "strain must be in"),
        ({"gravity": -9.81}, "gravity"),
    ):
        with pytest.raises(InputError, match=match):
            DeckOptions(**bad)


def test_a_field_the_options_lack_is_named_with_the_fields_they_have(tmp_path):
    from grainforge.engines import DeckOptions
    from grainforge.engines.options import with_fields
    from grainforge.settle import settle

    with pytest.raises(InputError, match="DeckOptions has no stepz; its fields: .*steps"):
        with_fields(DeckOptions, None, {"stepz": 10})
    with pytest.raises(InputError, match="SettleOptions has no enigne"):
        settle(None, None, workdir=tmp_path / "run", enigne="yade")
    assert not (tmp_path / "run").exists()  # refused before any work


def test_every_engine_settles_with_the_same_options_object():
    from grainforge.engines import ENGINES, engine_module

    signatures = {name: list(inspect.signature(engine_module(name).settle).parameters) for name in ENGINES}
    assert all(
        s == ["bodies", "container", "poses_init", "workdir", "options", "dt", "top"] for s in signatures.values()
    )
    decks = {name: list(inspect.signature(engine_module(name).write_deck).parameters)[:4] for name in ENGINES}
    assert all(d == ["folder", "bodies", "container", "options"] for d in decks.values())


def test_stage_options_are_checked_when_made():
    from grainforge.bodies import BodyOptions
    from grainforge.refine import RefineOptions
    from grainforge.segment import SegmentOptions
    from grainforge.settle import PorosityTarget

    with pytest.raises(InputError, match="porosity must be a number in"):
        PorosityTarget(1.2)
    with pytest.raises(InputError, match="max_tries must be at least 2"):
        PorosityTarget(0.4, max_tries=1)
    with pytest.raises(InputError, match="refine passes must be a whole number at least 1"):
        RefineOptions(passes=0)
    with pytest.raises(InputError, match="refine subdivisions must be a whole number 1 to 5"):
        RefineOptions(subdivisions=7)
    with pytest.raises(InputError, match="min_radius"):
        BodyOptions(min_radius=0.0)
    with pytest.raises(InputError, match="iterations must be a whole number"):
        BodyOptions(iterations=-1)
    with pytest.raises(InputError, match="split must be one of"):
        SegmentOptions(split_by="watershed")
    with pytest.raises(InputError, match="h must be 'auto' or a number of voxels"):
        SegmentOptions(h="deep")


def test_the_functions_take_their_options_fields_as_keywords():
    from grainforge.bodies import BodyOptions, build_bodies
    from grainforge.segment import SegmentOptions, segment

    ball = np.zeros((12, 12, 12), np.int32)
    zz, yy, xx = np.indices(ball.shape)
    ball[(zz - 6) ** 2 + (yy - 6) ** 2 + (xx - 6) ** 2 <= 16] = 1
    by_keyword = build_bodies(ball, spheres=4, mesh_faces=None, workers=1, iterations=0)
    by_object = build_bodies(ball, options=BodyOptions(spheres=4, mesh_faces=None, iterations=0), workers=1)
    assert np.array_equal(by_keyword.radii, by_object.radii) and by_keyword.meta["spheres"] == 4
    with pytest.raises(InputError, match="build_bodies has no option sphere"):
        build_bodies(ball, sphere=4)
    image = np.pad(ball > 0, 4)
    a = segment(image, min_size=8, h=0.5, sigma=1.0)
    b = segment(image, options=SegmentOptions(min_size=8, h=0.5, sigma=1.0))
    assert np.array_equal(a.labels, b.labels) and a.labels.max() == 1
    with pytest.raises(InputError, match="segment has no option threshhold"):
        segment(image, threshhold="otsu")
