"""The project's layout rules (ARCHITECTURE.md), checked on the source:

* layering: persistence never imports mapping or reloc; mapping never imports reloc;
* no top-level ``mapping`` / ``reloc`` / ``persistence`` imports (installed, only ``presist`` is);
* no import circle inside a package (every import counts: lazy ones in functions and those under
  ``TYPE_CHECKING`` too);
* ``reloc``'s query path imports (transitively, within reloc) none of the modules built on it;
* every folder with an ``__init__.py`` is in pyproject.toml's packages list;
* the map, the dataset, an image record and their kin are never ``Any`` (nor unannotated) in a
  public function's parameters or a class attribute.
"""
from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("persistence", "mapping", "reloc")
FORBIDDEN = {"persistence": {"mapping", "reloc"}, "mapping": {"reloc"}}
FORBIDDEN_TOP = {"persistence", "mapping", "reloc"}
# reloc's query path: matching -> pruning -> RANSAC -> refinement -> localize (and the pure
# correspondence filter, the process pool). Everything else in reloc builds on it.
QUERY_PATH = ("__init__", "correspondences", "evaluate", "exmaps", "localize", "matching", "parallel", "prosac",
              "pruning", "ransac", "refine", "retrieval")
# Parameter / attribute names that hold the map, the dataset, an image record or their kin.
TYPED_NAMES = {
    "pmap", "persistent_map", "map_dir",  # PersistentMap (or a path to one)
    "ds", "dataset",  # Dataset (or a path to one)
    "im", "image", "queries",  # ImageRecord (pycolmap.Image for a model's image)
    "rec", "reconstruction",  # pycolmap.Reconstruction
    "loc", "localizer", "result", "truth", "bank", "sim3",
}


def _package(module: str) -> str:
    """'presist.mapping.dataset' -> 'mapping'; a top-level 'mapping.x' import stays 'mapping'
    (itself an error: see test_no_top_level_imports)."""
    parts = module.split(".")
    return parts[1] if parts[0] == "presist" and len(parts) > 1 else parts[0]


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {_package(a.name) for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(_package(node.module))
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
    assert "No import circle inside a package" in text
    modules = ", ".join(f"`{m}`" for m in QUERY_PATH if m != "__init__")
    rule = f"`reloc`'s query path ({modules}) imports none of the modules built on it."
    assert rule in text, rule


def test_no_top_level_imports_of_the_subpackages() -> None:
    """Installed, only ``presist`` is a top-level package: code imports ``presist.mapping``, never
    ``mapping`` (which would load a second copy from a checkout, or fail once installed)."""
    bad = []
    for f in sorted(p for d in ("persistence", "mapping", "reloc", "scripts", "tests", "presist")
                    for p in (ROOT / d).rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else [])
            bad += [f"{f.relative_to(ROOT)}:{node.lineno}: {n}" for n in names if n.split(".")[0] in FORBIDDEN_TOP]
    assert bad == []


# ----------------------------------------------------------------------------- the import graph


def _module_name(root: Path, f: Path) -> str:
    """persistence/lang/cache.py -> 'presist.persistence.lang.cache' (an __init__.py: its package)."""
    parts = list(f.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(["presist", *parts])


def module_files(root: Path = ROOT) -> dict[str, Path]:
    return {_module_name(root, f): f for pkg in PACKAGES for f in sorted((root / pkg).rglob("*.py"))}


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """Module -> the project modules it imports, anywhere in the file (top level, in functions,
    under ``if TYPE_CHECKING:``). ``from X import name`` is an edge to ``X.name`` when that is a
    module (a submodule imported by name), else to ``X``."""
    files = module_files(root)
    graph: dict[str, set[str]] = {}
    for mod, f in files.items():
        package = mod if f.name == "__init__.py" else mod.rsplit(".", 1)[0]
        edges: set[str] = set()
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.Import):
                for a in node.names:
                    parts = a.name.split(".")
                    known = [".".join(parts[:i]) for i in range(len(parts), 0, -1) if ".".join(parts[:i]) in files]
                    edges |= set(known[:1])
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                for a in node.names:
                    sub = f"{target}.{a.name}"
                    if sub in files:
                        edges.add(sub)
                    elif target in files:
                        edges.add(target)
        graph[mod] = edges - {mod}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle [a, b, ..., a], or None (iterative depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    for start in sorted(graph):
        if state.get(start):
            continue
        path, stack = [start], [iter(sorted(graph[start]))]
        state[start] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph.get(nxt, ()))))
    return None


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        m = todo.pop()
        for n in graph.get(m, ()):
            if n not in seen:
                seen.add(n)
                todo.append(n)
    return seen


def test_the_graph_sees_lazy_and_type_checking_imports() -> None:
    g = import_graph()
    # reloc.viz imports the localizer inside draw_extremes, and reloc.localize imports
    # mapping.dataset only under TYPE_CHECKING: both are edges.
    assert "presist.reloc.localize" in g["presist.reloc.viz"]
    assert "presist.mapping.dataset" in g["presist.reloc.localize"]
    assert "presist.reloc.evidence.model" in g["presist.reloc.evidence"]  # from .model import ...


@pytest.mark.parametrize("package", PACKAGES)
def test_no_import_circle_inside_a_package(package: str) -> None:
    prefix = f"presist.{package}"
    g = {m: {n for n in e if n == prefix or n.startswith(prefix + ".")}
         for m, e in import_graph().items() if m == prefix or m.startswith(prefix + ".")}
    cycle = find_cycle(g)
    assert cycle is None, "import circle: " + " -> ".join(cycle)


def test_the_query_path_imports_nothing_built_on_it() -> None:
    g = import_graph()
    query = {"presist.reloc" if m == "__init__" else f"presist.reloc.{m}" for m in QUERY_PATH}
    assert query <= set(g), sorted(query - set(g))
    bad = {}
    for m in sorted(query):
        built_on = sorted(n for n in reachable(g, m) if n.startswith("presist.reloc") and n not in query)
        if built_on:
            bad[m] = built_on
    assert bad == {}, f"query-path modules reach modules built on the query path: {bad}"


def test_every_package_folder_is_installed() -> None:
    doc = tomllib.loads((ROOT / "pyproject.toml").read_text())
    listed = set(doc["tool"]["setuptools"]["packages"])
    found = {"presist"} | {_module_name(ROOT, f) for pkg in PACKAGES for f in (ROOT / pkg).rglob("__init__.py")}
    assert sorted(found - listed) == [], "folders with an __init__.py missing from pyproject.toml's packages"
    assert sorted(listed - found) == [], "pyproject.toml lists packages that have no folder"


# ----------------------------------------------------------------------------- typed signatures


def _loose(annotation: ast.expr | None) -> bool:
    """No annotation, or ``Any`` itself / as a member of a union (``X | Any``, ``Optional[Any]``)
    / as the only element type (``list[Any]``, ``Sequence[Any]``). ``dict[str, Any]`` (a JSON
    record) is not loose."""
    if annotation is None:
        return True
    if isinstance(annotation, ast.Constant) and isinstance(annotation.value, str):
        try:
            annotation = ast.parse(annotation.value, mode="eval").body
        except SyntaxError:
            return True
    if isinstance(annotation, ast.Name):
        return annotation.id == "Any"
    if isinstance(annotation, ast.Attribute):
        return annotation.attr == "Any"
    if isinstance(annotation, ast.BinOp) and isinstance(annotation.op, ast.BitOr):
        return _loose(annotation.left) or _loose(annotation.right)
    if isinstance(annotation, ast.Subscript):
        head = annotation.value.attr if isinstance(annotation.value, ast.Attribute) else getattr(annotation.value, "id", "")
        args = annotation.slice.elts if isinstance(annotation.slice, ast.Tuple) else [annotation.slice]
        if head in ("Optional", "Union"):
            return any(_loose(a) for a in args)
        if head in ("list", "List", "Sequence", "Iterable", "Iterator", "set", "tuple", "Tuple"):
            return all(_loose(a) or (isinstance(a, ast.Constant) and a.value is Ellipsis) for a in args)
    return False


def loose_annotations(root: Path = ROOT) -> list[str]:
    bad = []
    files = [f for d in (*PACKAGES, "scripts") for f in sorted((root / d).rglob("*.py"))]
    for f in files:
        where = str(f.relative_to(root))
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if node.name.startswith("_") and node.name != "__init__":
                    continue
                a = node.args
                for arg in [*a.posonlyargs, *a.args, *a.kwonlyargs]:
                    if arg.arg in TYPED_NAMES and _loose(arg.annotation):
                        shown = "no annotation" if arg.annotation is None else ast.unparse(arg.annotation)
                        bad.append(f"{where}:{node.lineno}: {node.name}({arg.arg}: {shown})")
            elif isinstance(node, ast.AnnAssign):
                t = node.target
                name = t.id if isinstance(t, ast.Name) else t.attr if isinstance(t, ast.Attribute) else None
                if name in TYPED_NAMES and _loose(node.annotation):
                    bad.append(f"{where}:{node.lineno}: {name}: {ast.unparse(node.annotation)}")
    return bad


def test_the_map_and_the_dataset_are_never_any() -> None:
    assert loose_annotations() == []


def test_the_rules_can_fail(tmp_path: Path) -> None:
    """Each check above on a small tree that breaks it."""
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "scripts").mkdir()
    (tmp_path / "reloc" / "localize.py").write_text("def f():\n    from .viz import draw\n")
    (tmp_path / "reloc" / "viz.py").write_text(
        "from __future__ import annotations\nfrom typing import TYPE_CHECKING, Any\n"
        "if TYPE_CHECKING:\n    from presist.reloc.localize import f\n"
        "def draw(pmap: Any, ds, im: list[Any], rec: dict[str, Any], name: Any) -> None: ...\n")
    g = import_graph(tmp_path)
    assert g["presist.reloc.localize"] == {"presist.reloc.viz"}  # lazy
    assert g["presist.reloc.viz"] == {"presist.reloc.localize"}  # under TYPE_CHECKING
    assert find_cycle(g) in (["presist.reloc.localize", "presist.reloc.viz", "presist.reloc.localize"],
                             ["presist.reloc.viz", "presist.reloc.localize", "presist.reloc.viz"])
    assert "presist.reloc.viz" in reachable(g, "presist.reloc.localize")  # query path -> drawings
    bad = loose_annotations(tmp_path)
    assert [b.split(": ", 1)[1] for b in bad] == ["draw(pmap: Any)", "draw(ds: no annotation)", "draw(im: list[Any])"]
    (tmp_path / "reloc" / "sub").mkdir()
    (tmp_path / "reloc" / "sub" / "__init__.py").write_text("")
    assert _module_name(tmp_path, tmp_path / "reloc" / "sub" / "__init__.py") == "presist.reloc.sub"
