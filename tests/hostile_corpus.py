"""A generated hostile corpus: every kind of bad input a stranger's corpus may hold, each
with the reason the factory must give for it, beside two good boxes.

Files outside the corpus (``outside/``) hold a secret that no input may get read.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from .helpers import box_on_table

SECRET = "the-secret-that-must-not-leak"


def _obj(path: Path, vertices, faces) -> None:
    lines = [f"v {x} {y} {z}" for x, y, z in vertices]
    lines += ["f " + " ".join(str(i + 1) for i in face) for face in faces]
    path.write_text("\n".join(lines) + "\n")


def _urdf(path: Path, filename: str, preamble: str = "") -> None:
    path.write_text(
        f"""<?xml version="1.0"?>{preamble}
<robot name="x"><link name="base"><visual><geometry>
<mesh filename="{filename}" scale="1 1 1"/></geometry></visual></link></robot>
"""
    )


def make_hostile_corpus(root: Path) -> tuple[Path, dict[str, str]]:
    """Write the corpus under ``root / "corpus"``; returns it and, per bad object id, a
    fragment of the reason it must fail with. The good objects are ``good-a.stl`` and
    ``nested/good-b.obj``."""
    corpus = root / "corpus"
    outside = root / "outside"
    (corpus / "nested").mkdir(parents=True)
    outside.mkdir()
    (outside / "secret.txt").write_text(SECRET)
    box_on_table((0.04, 0.05, 0.06)).export(outside / "secret.obj")
    (outside / "secret.bin").write_bytes(np.zeros(36, np.float32).tobytes())
    box_on_table().export(corpus / "good-a.stl")
    box_on_table((0.03, 0.05, 0.04)).export(corpus / "nested" / "good-b.obj")
    expected: dict[str, str] = {}

    (corpus / "empty.stl").write_bytes(b"")
    expected["empty.stl"] = "mesh file is empty"

    rng = np.random.default_rng(0)
    (corpus / "junk.obj").write_bytes(rng.bytes(4096))
    expected["junk.obj"] = "mesh has no faces"
    (corpus / "junk.ply").write_bytes(rng.bytes(4096))
    expected["junk.ply"] = "cannot parse mesh"

    box = box_on_table()
    vertices = box.vertices.copy()
    vertices[3] = [np.nan, 0, 0]
    _obj(corpus / "nan.obj", vertices, box.faces)
    expected["nan.obj"] = "NaN or infinite vertices"
    vertices[3] = [np.inf, 0, 0]
    _obj(corpus / "inf.obj", vertices, box.faces)
    expected["inf.obj"] = "NaN or infinite vertices"

    _obj(
        corpus / "flat.obj",
        [[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0.05, 0.05, 0]],
        [[0, 1, 2], [1, 3, 2]],
    )
    expected["flat.obj"] = "zero volume"
    _obj(corpus / "degenerate.obj", [[0, 0, 0], [0.05, 0, 0], [0.1, 0, 0]], [[0, 1, 2], [0, 0, 1]])
    expected["degenerate.obj"] = "degenerate"

    # Two million faces, written out in full: a real file, refused from its header.
    faces = 2_000_000
    with open(corpus / "millions.stl", "wb") as handle:
        handle.write(b"\0" * 80 + struct.pack("<I", faces))
        record = np.zeros(faces, dtype=[("data", "<f4", 12), ("attr", "<u2")])
        record["data"] = rng.random((faces, 12), dtype=np.float32) * 0.1
        handle.write(record.tobytes())
    expected["millions.stl"] = "declares 2000000 faces"

    house = box_on_table((12.0, 9.0, 7.0))
    house.export(corpus / "house.stl")
    expected["house.stl"] = "larger than 2.0 m"

    # A face list that asks the parser for 30 million indices: it must run out of its
    # sandbox's memory, not the worker's.
    count = 30_000_000
    (corpus / "bomb.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uint int vertex_indices\nend_header\n"
        f"0 0 0\n0.1 0 0\n0 0.1 0\n{count} " + " ".join(["0 1 2"] * (count // 3)) + "\n"
    )
    expected["bomb.ply"] = "of memory"

    (corpus / "parts").mkdir()
    box_on_table().export(corpus / "parts" / "part.obj")
    laughs = (
        '\n<!DOCTYPE lolz [<!ENTITY lol "lol"><!ENTITY lol2 "&lol;&lol;&lol;&lol;&lol;">'
        '<!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;">]>'
    )
    _urdf(corpus / "doctype.urdf", "parts/part.obj&lol3;", laughs)
    expected["doctype.urdf"] = "DOCTYPE or entity"
    xxe = f'\n<!DOCTYPE robot [<!ENTITY leak SYSTEM "file://{outside / "secret.txt"}">]>'
    _urdf(corpus / "xxe.urdf", "parts/&leak;.obj", xxe)
    expected["xxe.urdf"] = "DOCTYPE or entity"
    _urdf(corpus / "escape.urdf", "../outside/secret.obj")
    expected["escape.urdf"] = "leaves the URDF's folder"
    _urdf(corpus / "absolute.urdf", str(outside / "secret.obj"))
    expected["absolute.urdf"] = "is not relative to the URDF"
    _urdf(corpus / "package.urdf", "package://robot/meshes/secret.obj")
    expected["package.urdf"] = "is not relative to the URDF"
    (corpus / "notxml.urdf").write_text("<robot><link>")
    expected["notxml.urdf"] = "not valid XML"

    # A glTF whose buffer lies outside the corpus: trimesh's resolver must refuse it.
    (corpus / "escape.gltf").write_text(
        '{"asset": {"version": "2.0"}, "buffers": [{"uri": "../outside/secret.bin", '
        '"byteLength": 36}], "bufferViews": [{"buffer": 0, "byteLength": 36}], '
        '"accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3", '
        '"min": [0, 0, 0], "max": [1, 1, 1]}], "meshes": [{"primitives": [{"attributes": '
        '{"POSITION": 0}}]}], "nodes": [{"mesh": 0}], "scenes": [{"nodes": [0]}], "scene": 0}'
    )
    expected["escape.gltf"] = "escapes resolver root"
    return corpus, expected
