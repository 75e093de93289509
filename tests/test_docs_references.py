"""Every reference to a design document (``bgm.md``, ``mdp.md``, ``ope.md``, ``architecture.md``, with or without
``§N``) in the package, notebooks, tests, benchmarks, README and docs resolves: the file exists under ``docs/`` and
has a heading for each cited section. No reference points outside the repository (the shared design directory the
documents were first written in, or any path other than ``docs/``)."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

from dbsope import paths

OUTSIDE = "design" + "/"
"""A prefix that must not survive (spelled in two parts so a tree-wide rename of it leaves this test intact)."""
ROOT = paths.repo_root()
DOCS = ROOT / "docs"
DESIGN_DOCS = ("bgm", "mdp", "ope", "architecture")
SCANNED = ("dbsope", "notebooks", "tests", "benchmarks", "docs")
SUFFIXES = (".py", ".c", ".ipynb", ".md")

_NUM = r"\d+(?:\.\d+)*"
_ITEM = rf"(?:{_NUM}(?:\s*[-–]\s*\d+)?|[A-Z][A-Za-z]+)"
REFERENCE = re.compile(
    r"(?<![\w./-])(?P<prefix>(?:[\w.-]+/)*)(?P<doc>" + "|".join(DESIGN_DOCS) + r")\.md\b"
    r"(?:[`\])]*\s*(?:§\s*|section\s+)(?P<items>" + _ITEM + r"(?:\s*,\s*§\s*" + _ITEM + r")*))?"
)
HEADING = re.compile(r"^#{1,6}\s+§?(?P<label>\S+)", re.MULTILINE)


@dataclass(frozen=True)
class Reference:
    where: str
    prefix: str
    doc: str
    sections: tuple[str, ...]


def expand(items: str) -> tuple[str, ...]:
    """``"1-4, §6.1, §Conventions"`` → ``("1", "2", "3", "4", "6.1", "Conventions")``."""
    out: list[str] = []
    for item in re.split(r"\s*,\s*§\s*", items.strip()):
        span = re.fullmatch(r"(\d+)\s*[-–]\s*(\d+)", item)
        out.extend([str(n) for n in range(int(span[1]), int(span[2]) + 1)] if span else [item])
    return tuple(out)


def find_references(text: str, where: str) -> list[Reference]:
    refs = []
    for m in REFERENCE.finditer(text):
        sections = expand(m["items"]) if m["items"] else ()
        refs.append(Reference(where, m["prefix"], m["doc"], sections))
    return refs


def readable_text(path: Path) -> str:
    """The text a reader sees: for a notebook, its cells' sources (the JSON escapes § as \\u00a7)."""
    raw = path.read_text(encoding="utf-8")
    if path.suffix != ".ipynb":
        return raw
    return "\n".join("".join(cell.get("source", "")) for cell in json.loads(raw)["cells"])


def scanned_files() -> list[Path]:
    files = [ROOT / "README.md"]
    for top in SCANNED:
        files += sorted(p for p in (ROOT / top).rglob("*") if p.suffix in SUFFIXES and "_build" not in p.parts)
    return [f for f in files if f.is_file() and f.resolve() != Path(__file__).resolve()]  # not this file's samples


def all_references() -> list[Reference]:
    refs = []
    for f in scanned_files():
        refs += find_references(readable_text(f), str(f.relative_to(ROOT)))
    return refs


def heading_labels(doc: str) -> set[str]:
    """Heading labels of ``docs/<doc>.md``: "1", "1.1", … for numbered headings, the first word otherwise."""
    labels = set()
    for m in HEADING.finditer((DOCS / f"{doc}.md").read_text(encoding="utf-8")):
        labels.add(m["label"].rstrip(".:"))
    return labels


def test_the_design_documents_exist() -> None:
    missing = [d for d in DESIGN_DOCS if not (DOCS / f"{d}.md").is_file()]
    assert not missing, f"docs/ lacks {missing}"


def test_references_are_found() -> None:
    """The scan sees the code's citations (about 130 when this test was written); a broken regex finds none."""
    refs = all_references()
    assert len(refs) >= 100, f"only {len(refs)} references found; is the pattern still right?"
    assert {r.doc for r in refs} == set(DESIGN_DOCS)


def test_every_cited_section_has_a_heading() -> None:
    labels = {d: heading_labels(d) for d in DESIGN_DOCS}
    bad = [f"{r.where}: {r.doc}.md §{s}" for r in all_references() for s in r.sections if s not in labels[r.doc]]
    assert not bad, "sections cited but missing from docs/:\n" + "\n".join(sorted(set(bad)))


def test_no_reference_points_outside_the_repository() -> None:
    bad = [f"{r.where}: {r.prefix}{r.doc}.md" for r in all_references() if r.prefix not in ("", "docs/")]
    assert not bad, "references must name docs/<doc>.md or the bare file name:\n" + "\n".join(sorted(set(bad)))


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("(mdp.md §1-4 defaults)", [("", "mdp", ("1", "2", "3", "4"))]),
        (f"spec: {OUTSIDE}bgm.md).", [(OUTSIDE, "bgm", ())]),
        ("(bgm.md §7.1, §8).", [("", "bgm", ("7.1", "8"))]),
        ("bgm.md §1–3), so", [("", "bgm", ("1", "2", "3"))]),
        ("(design `mdp.md` \u00a72): over", [("", "mdp", ("2",))]),
        (
            "see [ope.md](docs/ope.md) §5 and docs/architecture.md §Versions",
            [("", "ope", ()), ("docs/", "ope", ("5",)), ("docs/", "architecture", ("Versions",))],
        ),
        ("None means 16 (ope.md section 2)", [("", "ope", ("2",))]),
        (f"protocol ../shared/{OUTSIDE}mdp.md §7.", [(f"../shared/{OUTSIDE}", "mdp", ("7",))]),
        ("the dlmdp.md file and scope.md are not design documents", []),
    ],
)
def test_reference_parsing(text: str, expected: list[tuple[str, str, tuple[str, ...]]]) -> None:
    assert [(r.prefix, r.doc, r.sections) for r in find_references(text, "-")] == expected


def test_a_missing_section_is_reported() -> None:
    """The check can fail: a citation of a section no document has is not among the headings."""
    ref = find_references("mdp.md §99", "-")[0]
    assert ref.sections == ("99",) and "99" not in heading_labels("mdp")
