import numpy as np
import pytest
import trimesh

from gmd.workers.meshes import LoadLimits, MeshRejected, load_mesh

from .helpers import box_on_table


@pytest.mark.parametrize("suffix", [".obj", ".stl", ".ply", ".glb", ".off"])
def test_every_supported_format_loads_the_same_box(tmp_path, suffix):
    path = tmp_path / f"box{suffix}"
    box_on_table((0.04, 0.06, 0.05)).export(path)
    loaded = load_mesh(path)
    assert loaded.mesh.extents == pytest.approx([0.04, 0.06, 0.05], abs=1e-6)
    assert len(loaded.content_hash) == 64


def test_urdf_mesh_is_loaded_with_its_scale(tmp_path):
    box_on_table((1.0, 2.0, 1.0)).export(tmp_path / "part.obj")
    (tmp_path / "thing.urdf").write_text(
        '<robot name="t"><link name="l"><visual><geometry>'
        '<mesh filename="part.obj" scale="0.02 0.02 0.05"/></geometry></visual></link></robot>'
    )
    loaded = load_mesh(tmp_path / "thing.urdf")
    assert loaded.mesh.extents == pytest.approx([0.02, 0.04, 0.05], abs=1e-6)


def _reason(path, limits=LoadLimits()):
    with pytest.raises(MeshRejected) as caught:
        load_mesh(path, limits)
    return str(caught.value)


def test_unusable_meshes_are_rejected_with_a_reason(tmp_path):
    (tmp_path / "empty.obj").write_bytes(b"")
    assert "empty" in _reason(tmp_path / "empty.obj")
    (tmp_path / "junk.stl").write_bytes(np.random.default_rng(0).bytes(3000))
    assert _reason(tmp_path / "junk.stl")
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\n")
    assert "NaN" in _reason(tmp_path / "nan.obj")
    flat = trimesh.creation.box((0.05, 0.05, 0.05))
    flat.vertices[:, 2] = 0.0
    flat.export(tmp_path / "flat.ply")
    assert "zero volume" in _reason(tmp_path / "flat.ply")
    box_on_table((30.0, 10.0, 10.0)).export(tmp_path / "house.obj")
    assert "larger than" in _reason(tmp_path / "house.obj")
    trimesh.creation.icosphere(subdivisions=4).export(tmp_path / "dense.obj")
    assert "faces" in _reason(tmp_path / "dense.obj", LoadLimits(max_faces=1000))
    assert "not found" in _reason(tmp_path / "missing.obj")


def test_urdf_mesh_paths_may_not_leave_the_urdf_folder(tmp_path):
    inner = tmp_path / "corpus"
    inner.mkdir()
    box_on_table().export(tmp_path / "outside.obj")
    for filename in ("../outside.obj", str(tmp_path / "outside.obj"), "package://x/outside.obj"):
        (inner / "bad.urdf").write_text(
            f'<robot name="b"><link name="l"><visual><geometry><mesh filename="{filename}"/>'
            "</geometry></visual></link></robot>"
        )
        reason = _reason(inner / "bad.urdf")
        assert "URDF mesh path" in reason
    (inner / "broken.urdf").write_text("<robot><link>")
    assert "not valid XML" in _reason(inner / "broken.urdf")
