"""ARCHITECTURE.md's layering: persistence never imports mapping or reloc; mapping never imports reloc."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {"persistence": {"mapping", "reloc"}, "mapping": {"reloc"}}


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_follow_the_layering(package: str) -> None:
    files = sorted((ROOT / package).rglob("*.py"))
    assert files
    bad = {str(f.relative_to(ROOT)): sorted(_imports(f) & FORBIDDEN[package]) for f in files}
    assert {f: b for f, b in bad.items() if b} == {}


def test_architecture_md_states_the_rules_this_test_enforces() -> None:
    text = (ROOT / "ARCHITECTURE.md").read_text()
    for package, forbidden in FORBIDDEN.items():
        rule = f"`{package}` never imports " + " or ".join(f"`{p}`" for p in sorted(forbidden)) + "."
        assert rule in text, rule
