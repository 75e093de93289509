"""The learned-model modules form a tree (issue 17 item 4): ``dbsope.ope.learned_model`` holds the shared parts and
the DL-MDP, the feed-forward ablation and DL-MDP+ are leaves that import from it, never from one another, and
no module imports another's private names."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import dbsope

OPE = Path(dbsope.__file__).parent / "ope"
LEAVES = {"dlmdp": OPE / "dlmdp.py", "feedforward": OPE / "feedforward.py", "dlmdp_plus": OPE / "dlmdp_plus.py"}
SHARED = sorted((OPE / "learned_model").glob("*.py"))


def imports(path: Path) -> list[tuple[str, list[str]]]:
    """(module, imported names) of every import statement in ``path``, lazy ones inside functions included."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.append((node.module, [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            out.extend((a.name, []) for a in node.names)
    return out


@pytest.mark.parametrize("leaf", sorted(LEAVES))
def test_each_leaf_imports_no_other_leaf(leaf: str) -> None:
    others = {f"dbsope.ope.{name}" for name in LEAVES if name != leaf}
    found = [
        (m, names)
        for m, names in imports(LEAVES[leaf])
        if m in others or (m == "dbsope.ope" and set(names) & set(LEAVES))
    ]
    assert not found, f"{leaf} imports {found}"
    assert any(m == "dbsope.ope.learned_model" for m, _ in imports(LEAVES[leaf]))


@pytest.mark.parametrize("path", SHARED, ids=lambda p: p.name)
def test_shared_modules_import_no_leaf_statically(path: Path) -> None:
    leaves = {f"dbsope.ope.{name}" for name in LEAVES}
    assert not [m for m, _ in imports(path) if m in leaves]


@pytest.mark.parametrize("path", [*LEAVES.values(), *SHARED], ids=lambda p: p.name)
def test_no_private_names_cross_modules_and_modules_stay_small(path: Path) -> None:
    private = [(m, n) for m, names in imports(path) if m.startswith("dbsope") for n in names if n.startswith("_")]
    assert not private, f"{path.name} imports private names {private}"
    assert len(path.read_text().splitlines()) <= 400, path.name


def test_checkpoint_registry_knows_every_model_kind() -> None:
    from dbsope.ope import dlmdp, dlmdp_plus, feedforward
    from dbsope.ope.learned_model import MODEL_KINDS

    assert MODEL_KINDS == {
        "dlmdp": dlmdp.DLMDP,
        "feedforward": feedforward.FeedForwardMDP,
        "dlmdp_plus": dlmdp_plus.DLMDPPlus,
    }
