"""Generated corpora (issue 18's adversarial objects): watertight, sized, seeded, varied."""

import json

import numpy as np
import pytest

from gmd.services.cli import main
from gmd.workers.corpus import discover_corpus
from gmd.workers.generated import (
    MANIFEST,
    REALISTIC_SHORT_SIDE,
    RECIPES,
    SIZE,
    adversarial_objects,
    realistic_objects,
)
from gmd.workers.gripper import GripperSpec
from gmd.workers.meshes import load_mesh, resting_rotation
from gmd.workers.preparation import PrepareParams, prepare_object


def test_generated_objects_are_watertight_sized_and_one_piece():
    objects = adversarial_objects(20, seed=1)
    assert [o.recipe for o in objects[:5]] == list(RECIPES)
    assert {(o.recipe, o.complexity) for o in objects} == {
        (r, c) for r in RECIPES for c in (1, 2, 3, 4)
    }
    for obj in objects:
        mesh = obj.mesh
        assert mesh.is_watertight and mesh.is_volume, obj.name
        assert mesh.body_count == 1, obj.name
        assert mesh.extents.max() == np.float64(SIZE) or abs(mesh.extents.max() - SIZE) < 1e-9
        assert mesh.extents.min() > 0.005, obj.name


def test_the_recipes_make_what_they_say():
    by_recipe = {o.recipe: o.mesh for o in adversarial_objects(5, seed=2)}
    concavity = {r: m.volume / m.convex_hull.volume for r, m in by_recipe.items()}
    assert concavity["cup"] < 0.4  # thin walls around a hollow
    assert concavity["wide"] < 0.7  # a ring: the hole is inside its hull
    assert concavity["handled"] < 0.95  # the handle's opening
    # Lopsided: the centre of mass sits far along the long axis from the middle.
    lopsided = by_recipe["lopsided"]
    axis = np.argmax(lopsided.extents)
    offset = abs(lopsided.center_mass[axis] - lopsided.bounds.mean(axis=0)[axis])
    assert offset > 0.1 * lopsided.extents[axis]


def test_the_same_seed_writes_the_same_corpus(tmp_path, capsys):
    for name in ("a", "b"):
        code = main(
            ["corpus", "generate", "--count", "6", "--seed", "4", "--out", str(tmp_path / name)]
        )
        assert code == 0
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert summary["objects"] == 6 and sum(summary["recipes"].values()) == 6
    first, second = sorted((tmp_path / "a").glob("*.obj")), sorted((tmp_path / "b").glob("*.obj"))
    assert [p.name for p in first] == [p.name for p in second] and len(first) == 6
    assert all(a.read_bytes() == b.read_bytes() for a, b in zip(first, second, strict=True))
    other = adversarial_objects(6, seed=5)
    assert not np.array_equal(
        other[0].mesh.vertices, adversarial_objects(6, seed=4)[0].mesh.vertices
    )
    # The directory is a corpus the pipeline reads; the record says how each was made.
    entries = discover_corpus(tmp_path / "a")
    assert len(entries) == 6
    assert all(load_mesh(e.path).mesh.is_watertight for e in entries)
    record = json.loads((tmp_path / "a" / MANIFEST).read_text())
    assert record["seed"] == 4 and {o["recipe"] for o in record["objects"]} <= set(RECIPES)
    assert (
        main(["corpus", "generate", "--kind", "easy", "--count", "1", "--out", str(tmp_path / "c")])
        == 2
    )


def test_a_generated_spec_names_kind_count_and_seed():
    from gmd.workers.generated import GeneratedSpec

    assert GeneratedSpec.parse("demo") is None
    assert GeneratedSpec.parse("adversarial") == GeneratedSpec("adversarial", 20, 0)
    assert GeneratedSpec.parse("adversarial:7:3").name == "adversarial-n7-s3"
    assert GeneratedSpec.parse("realistic:7:3").name == "realistic-n7-s3"
    for bad in ("adversarial:7:3:1", "adversarial:seven", "adversarial:0"):
        with pytest.raises(ValueError):
            GeneratedSpec.parse(bad)


def test_realistic_objects_are_the_adversarial_shapes_spread_over_the_opening():
    realistic, adversarial = realistic_objects(10, seed=3), adversarial_objects(10, seed=3)
    shares = [o.short_side_share for o in realistic]
    low, high = REALISTIC_SHORT_SIDE
    assert all(low <= s <= high for s in shares) and max(shares) - min(shares) > 0.3
    opening = GripperSpec().max_opening
    for real, shape, share in zip(realistic, adversarial, shares, strict=True):
        # The same shape, only scaled, and its resting footprint's short side at its share.
        factor = real.mesh.extents.max() / shape.mesh.extents.max()
        assert np.allclose(real.mesh.vertices, shape.mesh.vertices * factor)
        rested = real.mesh.copy().apply_transform(resting_rotation(real.mesh))
        assert rested.extents[:2].min() == pytest.approx(share * opening, rel=1e-6)
        assert real.recipe == shape.recipe and real.mesh.is_watertight


@pytest.mark.parametrize(
    ("extents", "fit_fraction", "scale"),
    [
        ((0.03, 0.04, 0.2), 0.8, 1.0),  # longer than the opening, its footprint fits: kept
        ((0.12, 0.15, 0.03), 0.8, 0.08 / 0.12),  # a footprint too wide: shrunk to fit
    ],
)
def test_a_target_size_of_zero_keeps_each_meshs_own_size(
    write_box, private_cache, extents, fit_fraction, scale
):
    loaded = load_mesh(write_box(extents=extents))
    params = PrepareParams(target_size=0.0, fit_fraction=fit_fraction)
    prepared = prepare_object(loaded, GripperSpec(), params, private_cache)
    assert prepared.scale == pytest.approx(scale)
    # (the resting pose is found numerically: a box rests a hair off its axes)
    assert prepared.mesh.extents.max() == pytest.approx(max(extents) * scale, rel=1e-3)


def test_a_target_size_is_zero_or_above_five_millimetres():
    from gmd.workers.job import JobSpec

    assert JobSpec(target_size=0).target_size == 0
    with pytest.raises(ValueError, match="target_size"):
        JobSpec(target_size=0.004)
