"""Every ```python block of README.md and docs/*.md runs as written.

The examples read ``demo_out/`` (what ``make demo`` writes). Here ``demo_out/`` is made from the tiny
store of tests/tiny_map.py: its dataset, its oracle priors and map as ``map_oracle``, and an evidence
log of ``presist localize --update`` as ``evidence/oracle.jsonl`` (the demo's ``oracle+evidence``
log), and ``demo_out/hloc/`` holds hloc's outputs for the store (tests/hloc_files.py: its model, features,
matches, pairs, query list and times) with their ``presist attach`` (the store's masks, times and oracle
priors) as ``persistent_map``. The blocks of one
page run in order in one namespace, from a working directory of their own.
A block that needs hloc (not on PyPI) runs when hloc is importable; otherwise its ``presist``
imports are checked and the rest is compiled.
"""
from __future__ import annotations

import ast
import importlib.util
import os
import re
import shutil
from pathlib import Path

import pytest

from tests.hloc_files import hloc_files
from tests.tiny_map import tiny_map

ROOT = Path(__file__).resolve().parents[1]
PAGES = [p for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
         if "```python" in p.read_text()]
FENCE = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    from presist.reloc import cli

    ds, priors, mapdir = tiny_map(tmp_path_factory)
    root = tmp_path_factory.mktemp("docs_demo_out")
    shutil.copytree(mapdir, root / "map_oracle")  # a copy: the examples may write next to it
    shutil.copyfile(priors, root / "priors_oracle.jsonl")
    (root / "dataset").symlink_to(ds)
    (root / "evidence").mkdir()
    assert cli.main(["localize", str(root / "map_oracle"), str(root / "dataset"), "--out", str(root / "ev.jsonl"),
                     "--update", "--evidence", str(root / "evidence" / "oracle.jsonl")]) == 0
    # hloc's outputs for the store (hloc/sfm, features.h5, matches.h5, pairs-loc.txt, queries_with_intrinsics.txt,
    # query_times.csv) and `presist attach` of them as hloc/persistent_map: what the hloc examples read
    hf = hloc_files(tmp_path_factory)
    (root / "hloc").mkdir()
    (root / "hloc" / "sfm").symlink_to(hf.sfm)
    for src in (hf.features, hf.matches, hf.pairs, hf.queries, hf.query_times, hf.map_times):
        (root / "hloc" / src.name).symlink_to(src)
    assert cli.main(["attach", str(hf.sfm), "--dataset", str(ds), "--priors", str(priors),  # masks, times, priors
                     "--hloc-features", str(hf.features), "--out", str(root / "hloc" / "persistent_map")]) == 0
    return root


def _needs_missing_module(code: str) -> str | None:
    for node in ast.walk(ast.parse(code)):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
            [node.module] if isinstance(node, ast.ImportFrom) and node.module else [])
        for n in names:
            top = n.split(".")[0]
            if top != "presist" and importlib.util.find_spec(top) is None:
                return top
    return None


def _presist_imports(code: str) -> str:
    tree = ast.parse(code)
    keep = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))
            and all((a.name if isinstance(n, ast.Import) else (n.module or "")).startswith("presist")
                    for a in (n.names if isinstance(n, ast.Import) else [n]))]
    return ast.unparse(ast.Module(body=keep, type_ignores=[]))


def test_the_pages_have_examples():
    names = {p.name for p in PAGES}
    assert {"README.md", "api.md", "integration.md"} <= names


@pytest.mark.parametrize("page", PAGES, ids=[p.relative_to(ROOT).as_posix() for p in PAGES])
def test_python_examples_run_as_written(page, demo_out, tmp_path, monkeypatch):
    work = tmp_path / "work"
    work.mkdir()
    (work / "demo_out").mkdir()
    # Outputs the examples write (results, attached maps) go into this page's own demo_out/; the map
    # is copied, the rest is read only.
    for entry in demo_out.iterdir():
        if entry.name == "map_oracle":
            shutil.copytree(entry, work / "demo_out" / entry.name)
        elif entry.name == "hloc":  # a folder of this page's own: examples write results beside the inputs
            (work / "demo_out" / "hloc").mkdir()
            for f in entry.iterdir():
                (work / "demo_out" / "hloc" / f.name).symlink_to(f.resolve())
        else:
            (work / "demo_out" / entry.name).symlink_to(entry)
    monkeypatch.chdir(work)
    ns: dict = {"__name__": "__docs_example__"}
    blocks = FENCE.findall(page.read_text())
    assert blocks
    for i, code in enumerate(blocks, 1):
        where = f"{page.relative_to(ROOT)} python block {i}"
        missing = _needs_missing_module(code)
        if missing is not None:
            compile(code, where, "exec")
            exec(compile(_presist_imports(code), where, "exec"), ns)  # the presist names it uses exist
            continue
        try:
            exec(compile(code, where, "exec"), ns)
        except Exception as e:  # name the block, not this file's line
            raise AssertionError(f"{where} failed: {type(e).__name__}: {e}\n{code}") from e
    assert os.getcwd() == str(work)
