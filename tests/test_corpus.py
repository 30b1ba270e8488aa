import json
from pathlib import Path

import pytest

from gmd.workers.corpus import CorpusError, demo_corpus, discover_corpus

from .helpers import box_on_table


def test_directory_corpus_lists_meshes_and_urdfs_but_not_urdf_parts(tmp_path):
    box_on_table().export(tmp_path / "a.stl")
    (tmp_path / "sub").mkdir()
    box_on_table().export(tmp_path / "sub" / "part.obj")
    (tmp_path / "sub" / "thing.urdf").write_text(
        '<robot name="t"><link name="l"><visual><geometry><mesh filename="part.obj"/>'
        "</geometry></visual></link></robot>"
    )
    (tmp_path / "notes.txt").write_text("not a mesh")
    entries = discover_corpus(tmp_path)
    assert [e.object_id for e in entries] == ["a.stl", "sub/thing.urdf"]


def test_a_urdf_is_read_again_when_it_changes_and_parts_are_found_through_links(tmp_path):
    corpus = tmp_path / "corpus"
    (corpus / "thing").mkdir(parents=True)
    for name in ("one.obj", "two.obj"):
        box_on_table().export(corpus / "thing" / name)
    urdf = corpus / "thing" / "thing.urdf"

    def refer_to(mesh: str) -> None:
        urdf.write_text(
            f'<robot name="t"><link name="l"><visual><geometry><mesh filename="{mesh}"/>'
            "</geometry></visual></link></robot>"
        )

    refer_to("one.obj")
    assert [e.object_id for e in discover_corpus(corpus)] == ["thing/thing.urdf", "thing/two.obj"]
    refer_to("two.obj")  # the same path, a new version: the parsed URDF is not reused
    assert [e.object_id for e in discover_corpus(corpus)] == ["thing/one.obj", "thing/thing.urdf"]
    # A part named through a linked folder, and a linked part, still belong to the URDF.
    (corpus / "meshes").symlink_to(corpus / "thing")
    (corpus / "thing" / "alias.obj").symlink_to(corpus / "thing" / "one.obj")
    refer_to("../meshes/alias.obj")
    ids = [e.object_id for e in discover_corpus(corpus)]
    assert ids == ["thing/thing.urdf", "thing/two.obj"]


def test_manifest_corpus_in_text_and_json(tmp_path):
    box_on_table().export(tmp_path / "a.stl")
    box_on_table().export(tmp_path / "b.obj")
    (tmp_path / "list.txt").write_text("# two boxes\na.stl\n\nb.obj  # second\na.stl\n")
    assert [e.object_id for e in discover_corpus(tmp_path / "list.txt")] == ["a.stl", "b.obj"]
    (tmp_path / "list.json").write_text(json.dumps(["b.obj"]))
    entries = discover_corpus(tmp_path / "list.json")
    assert [Path(e.path) for e in entries] == [(tmp_path / "b.obj").resolve()]
    (tmp_path / "bad.json").write_text('{"not": "a list"}')
    with pytest.raises(CorpusError, match="JSON list"):
        discover_corpus(tmp_path / "bad.json")


def test_missing_or_empty_corpus_is_an_error(tmp_path):
    with pytest.raises(CorpusError, match="not found"):
        discover_corpus(tmp_path / "nowhere")
    with pytest.raises(CorpusError, match="no meshes"):
        discover_corpus(tmp_path)


def test_demo_corpus_files_ship_with_pybullet_data():
    entries = demo_corpus()
    assert len(entries) >= 10
    assert all(Path(e.path).is_file() for e in entries)
    assert len({e.object_id for e in entries}) == len(entries)


def test_one_resolution_of_corpus_names_for_the_cli_the_api_and_the_coordinator(tmp_path):
    from gmd.workers.corpus import locate_corpus, open_corpus

    root = tmp_path / "data"
    (root / "corpora" / "mine").mkdir(parents=True)
    box_on_table().export(root / "corpora" / "mine" / "a.stl")
    box_on_table().export(root / "corpora" / "mine" / "b.stl")
    (tmp_path / "outside").mkdir()
    assert locate_corpus("demo", root) == "demo"
    located = locate_corpus("corpora/mine", root)
    assert located == str((root / "corpora" / "mine").resolve())
    assert [e.object_id for e in open_corpus("corpora/mine", root)] == ["a.stl", "b.stl"]
    assert [e.object_id for e in open_corpus(located, limit=1)] == ["a.stl"]
    assert open_corpus("demo", limit=2) == demo_corpus()[:2]
    with pytest.raises(CorpusError, match="outside the server's data root"):
        locate_corpus("../outside", root)
    with pytest.raises(CorpusError, match="outside the server's data root"):
        locate_corpus(str(tmp_path / "outside"), root)
    with pytest.raises(CorpusError, match="no corpus 'nowhere' under the data root"):
        locate_corpus("nowhere", root)
