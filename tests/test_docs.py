"""The documents say what the code is: the suite's families as the markers declare them,
and no document citing a file the repository lacks."""

import re
import tomllib
from pathlib import Path

from .conftest import SLOW_FAMILIES

ROOT = Path(__file__).resolve().parents[1]


def _markers() -> set[str]:
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    declared = pyproject["tool"]["pytest"]["ini_options"]["markers"]
    return {line.split(":")[0] for line in declared} - {"slow"}


def _section(text: str, heading: str) -> str:
    start = text.index(heading)
    end = text.find("\n## ", start + len(heading))
    return text[start : end if end > 0 else None]


def test_the_slow_families_are_the_declared_markers_and_the_documents_name_them_all():
    assert set(SLOW_FAMILIES) == _markers()
    tests_section = _section((ROOT / "README.md").read_text(), "## Tests")
    reliability = (ROOT / "RELIABILITY.md").read_text().split("\n## ")[0]
    for family in SLOW_FAMILIES:
        assert f"`{family}`" in tests_section, family
        assert f"`{family}`" in reliability, family


def test_every_repository_file_a_document_links_to_exists():
    documents = [ROOT / "README.md", ROOT / "RELIABILITY.md", ROOT / "BENCHMARKS.md"]
    documents += sorted((ROOT / "docs").glob("*.md")) + [ROOT / "schema" / "README.md"]
    missing = []
    for document in documents:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", document.read_text()):
            if "://" in target:
                continue
            if not (document.parent / target).resolve().exists():
                missing.append(f"{document.relative_to(ROOT)} -> {target}")
    assert missing == []
    # The design lives in the repository's own words (docs/architecture.md), not in a file
    # beside it.
    design = "DESIGN" + ".md"  # spelt apart, so that this file does not cite it
    for path in [*documents, ROOT / "pyproject.toml", *sorted(ROOT.glob("*/*.py"))]:
        assert design not in path.read_text(), path
