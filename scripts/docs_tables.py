"""Write the docs' generated blocks (result tables, CLI reference, module table) from their sources.

README.md and docs/*.md hold blocks

    <!-- generated: NAME [ARG ...] -->
    ...rendered text...
    <!-- end generated -->

whose text this script renders: result tables from the run files under docs/results/ (small JSON
copies of a run's own outputs, each with the command, date and machine that made it), the CLI
reference from every command's ``--help``, the module table from the modules' docstrings. Nothing
between the markers is typed by hand; tests/test_docs.py runs ``--check`` so a block cannot drift
from its source.

    python scripts/docs_tables.py                      # rewrite every block
    python scripts/docs_tables.py --check              # exit 1, naming each stale block
    python scripts/docs_tables.py import-demo DEMO_DIR # copy a `presist demo` run into docs/results/demo/
                                                       # (and the README's heat-map), then rewrite
    python scripts/docs_tables.py note DIR --command CMD   # DIR/run.json for a run whose command records
                                                       # no provenance itself (e.g. presist eval)
    python scripts/docs_tables.py --list               # the block names and what they read

A block whose run file does not exist yet renders the command that writes it; refreshing a page is
running that command and then this script.
"""
from __future__ import annotations

import argparse
import ast
import contextlib
import importlib.util
import io
import json
import os
import re
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from types import ModuleType
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
RESULTS = DOCS / "results"
sys.path.insert(0, str(ROOT / "scripts"))
import provenance  # noqa: E402

BLOCK_RE = re.compile(r"(?P<open><!-- generated: (?P<spec>[^>]*?) -->\n)(?P<body>.*?)(?P<close><!-- end generated -->)", re.S)
HELP_COLUMNS = 100  # --help is rendered at this width, whatever the terminal


def targets() -> list[Path]:
    """The files whose blocks are rendered: README.md and every page of the site."""
    return [ROOT / "README.md", *sorted(p for p in DOCS.rglob("*.md") if RESULTS not in p.parents)]


@dataclass
class Ctx:
    """Where a block is rendered: links to docs/ files are relative to that file."""

    target: Path

    def link(self, path: Path) -> str:
        return os.path.relpath(path, self.target.parent).replace(os.sep, "/")


BLOCKS: dict[str, tuple[Callable[[Ctx, list[str]], str], str]] = {}


def block(name: str, reads: str) -> Callable[[Callable[[Ctx, list[str]], str]], Callable[[Ctx, list[str]], str]]:
    def deco(fn: Callable[[Ctx, list[str]], str]) -> Callable[[Ctx, list[str]], str]:
        BLOCKS[name] = (fn, reads)
        return fn

    return deco


# ----------------------------------------------------------------------------- helpers


def _load(path: Path) -> Any:
    return json.loads(path.read_text())


def _script(name: str) -> ModuleType:
    """A module of scripts/ (its own markdown renderer is the one home of that table)."""
    spec = importlib.util.spec_from_file_location(f"_docs_{name}", ROOT / "scripts" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _f(v: float | None, spec: str, scale: float = 1.0, unit: str = "") -> str:
    return "—" if v is None else format(v * scale, spec) + unit


def missing(ctx: Ctx, path: Path, command: str) -> str:
    return (f"*Not measured yet: run `{command}`, then `python scripts/docs_tables.py` (it renders "
            f"`{path.relative_to(ROOT)}` here).*\n")


def measured(ctx: Ctx, run: dict[str, Any] | None, files: list[Path]) -> str:
    """One line under a table: the command, date, commit and machine of its run, and its files."""
    links = ", ".join(f"[`{p.relative_to(ROOT)}`]({ctx.link(p)})" for p in files)
    if not run:
        return f"*Data: {links}.*\n"
    m = run.get("machine") or {}
    box = ", ".join(x for x in (f"{m['cpus']} CPU cores" if m.get("cpus") else "", m.get("processor") or "",
                                f"GPU {m['gpu']}" if m.get("gpu") else "") if x)
    load = ""
    if run.get("load_start"):
        load = f"; load {run['load_start'][0]:g}" + (f" → {run['load_end'][0]:g}" if run.get("load_end") else "")
    commit = f", commit `{run['commit']}`" if run.get("commit") else ""
    date = (run.get("date") or "")[:10]
    return f"*Measured with `{run['command']}` on {date}{commit} ({box}{load}). Data: {links}.*\n"


def _table(head: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def _run_dir(args: list[str], default: str) -> Path:
    return DOCS / (args[0] if args else default)


# ----------------------------------------------------------------------------- the demo

DEMO_COMMAND = "presist demo --out demo_out"
METHOD_TEXT = {
    "none": "no pruning",
    "table": "class-only prior (per-label table)",
    "oracle": "true remaining-life prior (ground truth)",
    "oracle-context": "true per-context prior (ground truth)",
    "vis": "PreSIST-Vis, the shipped offline model (supervised on the generator's truth; not zero-shot)",
    "lang": "PreSIST-Lang",
    "table+evidence": "class prior + the evidence loop",
    "oracle+evidence": "true prior + the evidence loop",
    "vis+evidence": "PreSIST-Vis + the evidence loop",
    "existence": "upper bound: prunes exactly what has left (ground truth, not a method)",
    "exmaps": "nothing; PROSAC ordered by ExMaps' visibility score, with its live model (the anchor)",
    "vis-prosac": "nothing; PROSAC ordered by PreSIST-Vis' S(t)",
    "vis+prosac": "PreSIST-Vis at 0.25; the rest ordered by S(t) (PROSAC)",
    "vis+exmaps": "PreSIST-Vis at 0.25; the rest ordered by S(t) × ExMaps' score (PROSAC)",
}


def _demo(args: list[str]) -> tuple[Path, dict[str, Any] | None]:
    d = _run_dir(args, "results/demo")
    run = d / "run.json"
    return d, (_load(run) if run.exists() else None)


def _demo_missing(ctx: Ctx, path: Path) -> str:
    """The commands that write a demo run file: the demo itself, then import-demo into its folder."""
    to = path.parent.relative_to(DOCS).as_posix()
    if to == "results/demo":
        return missing(ctx, path, f"{DEMO_COMMAND} && python scripts/docs_tables.py import-demo demo_out")
    flags = " --preset busy --poses known" if "busy" in to else ""
    return missing(ctx, path, f"presist demo --out {path.parent.name}_out{flags} && python scripts/docs_tables.py "
                              f"import-demo {path.parent.name}_out --to {to} --image ''")


def _method_text(name: str) -> str:
    if name in METHOD_TEXT:
        return METHOD_TEXT[name]
    base, _, tail = name.partition("+")
    return f"{METHOD_TEXT.get(base, base)} + {tail}" if tail else ""


@block("demo-table", "DIR/report.json (default results/demo): every method of the run, compact")
def demo_table(ctx: Ctx, args: list[str]) -> str:
    d, run = _demo(args)
    path = d / "report.json"
    if not path.exists():
        return _demo_missing(ctx, path)
    methods = _load(path)["methods"]
    rows = []
    for name, m in methods.items():
        rows.append([f"`{name}`", _method_text(name), _f(m.get("inlier_ratio"), ".2f", 100),
                     f"{_f(m.get('iterations'), '.0f')} / {_f(m.get('iterations_median'), '.0f')}",
                     _f(m.get("n_kept"), ".0f"), _f(m.get("t_err_m"), ".1f", 100, " cm"),
                     _f(m.get("r_err_deg"), ".2f", 1, "°"), _f(m.get("localized"), ".0f", 100, " %")])
    n = next(iter(methods.values()))["n_queries"]
    head = ["method", "what prunes the map", "inliers %", "RANSAC iterations mean / median", "correspondences kept", "t err", "R err",
            "localized"]
    return (_table(head, rows) + f"\n{n} queries; inliers, iterations and kept correspondences are means over the "
            "queries, t and R errors medians over the localized ones.\n\n" + measured(ctx, run, [path]))


@block("demo-report", "DIR/report.json: the full table of `presist report`")
def demo_report(ctx: Ctx, args: list[str]) -> str:
    from presist.reloc.report import markdown_table

    d, run = _demo(args)
    path = d / "report.json"
    if not path.exists():
        return _demo_missing(ctx, path)
    return markdown_table(_load(path)["methods"]) + "\n\n" + measured(ctx, run, [path])


@block("demo-gain", "DIR/gain.json: per day, each method's share of the achievable gain")
def demo_gain(ctx: Ctx, args: list[str]) -> str:
    from presist.reloc.gain import gain_markdown

    d, run = _demo(args)
    path = d / "gain.json"
    if not path.exists():
        return _demo_missing(ctx, path)
    return gain_markdown(_load(path)) + "\n" + measured(ctx, run, [path])


@block("demo-ceiling", "DIR/gain.json: one sentence, the achievable gain (existence − none)")
def demo_ceiling(ctx: Ctx, args: list[str]) -> str:
    d, _ = _demo(args)
    path = d / "gain.json"
    if not path.exists():
        return _demo_missing(ctx, path)
    g = _load(path)["all"]
    none, ex = g.get("none"), g.get("existence")
    if not none or not ex:
        return "*The run has no `none` / `existence` rows.*\n"
    return (f"Pruning exactly the points whose object has left (`existence`, ground truth) raises the mean inlier "
            f"ratio from {100 * none['inlier_ratio']:.1f} % to {100 * ex['inlier_ratio']:.1f} % "
            f"({100 * (ex['inlier_ratio'] - none['inlier_ratio']):+.1f} points) and changes the mean RANSAC "
            f"iterations from {none['iterations']:.0f} to {ex['iterations']:.0f} "
            f"({100 * (ex['iterations'] / none['iterations'] - 1):+.0f} %); without pruning, "
            f"{_f(none.get('departed_kept'), '.1f', 100)} % of the correspondences given to RANSAC lie on "
            "objects that have left.\n")


@block("demo-map", "DIR/map.json: the demo map's poses, size and SfM check")
def demo_map(ctx: Ctx, args: list[str]) -> str:
    d, run = _demo(args)
    path = d / "map.json"
    if not path.exists():
        return _demo_missing(ctx, path)
    m = _load(path)
    c, chk = m.get("counts", {}), m.get("sfm_check") or {}
    rows = [["poses", f"`{m.get('poses')}`" + (" (SfM kept by the check)" if m.get("poses") == "sfm" else "")],
            ["registered map images", f"{c.get('registered_images')} / {c.get('map_images')}"],
            ["3D points", f"{c.get('points')} ({c.get('points_with_prior')} with an object prior, "
                          f"{c.get('points_background')} background)"],
            ["observations", f"{c.get('observations')}"]]
    if chk.get("center_error_median") is not None:
        ext = chk.get("gt_extent") or float("nan")
        rows += [["SfM camera centres vs truth, median / worst",
                  f"{100 * chk['center_error_median']:.1f} / {100 * chk['center_error_max']:.1f} cm "
                  f"({100 * chk['center_error_median'] / ext:.2f} % / {100 * chk['center_error_max'] / ext:.2f} % of the "
                  f"{ext:.1f} m extent)"],
                 ["SfM rotations vs truth, median / worst",
                  f"{chk['rotation_error_median_deg']:.2f}° / {chk['rotation_error_max_deg']:.2f}°"],
                 ["`--poses auto` check", "passed" if not chk.get("fallback_reason")
                  else f"failed ({chk['fallback_reason']}): triangulated with the dataset's poses"]]
    return _table(["", ""], rows) + "\n" + measured(ctx, run, [path])


@block("demo-stages", "DIR/demo.json: seconds per stage of the run")
def demo_stages(ctx: Ctx, args: list[str]) -> str:
    d, run = _demo(args)
    path = d / "demo.json"
    if not path.exists():
        return _demo_missing(ctx, path)
    done = _load(path)["done"]
    rows = [[f"`{k}`", f"{v['seconds']:.1f}"] for k, v in done.items()]
    total = sum(v["seconds"] for v in done.values())
    rows.append(["**all stages**", f"**{total:.0f}** ({total / 60:.1f} min)"])
    return _table(["stage", "seconds"], rows) + "\n" + measured(ctx, run, [path])


@block("eval-map", "DIR/eval_map_{table,oracle}.json: the map's beliefs vs truth, per day")
def eval_map(ctx: Ctx, args: list[str]) -> str:
    from presist.reloc.eval_map import markdown

    d, run = _demo(args)
    paths = sorted(d.glob("eval_map_*.json"))
    if not paths:
        return _demo_missing(ctx, d / "eval_map_oracle.json")
    out = []
    for p in paths:
        doc = _load(p)
        out += [f"**{p.stem.removeprefix('eval_map_')} map** ({doc.get('records_used')} evidence records):", "",
                markdown(doc).rstrip(), ""]
    return "\n".join(out) + "\n" + measured(ctx, run, paths)


@block("pruning-analysis", "FILE (default results/demo/analyze_pruning.json): where the outliers are")
def pruning_analysis(ctx: Ctx, args: list[str]) -> str:
    path = DOCS / (args[0] if args else "results/demo/analyze_pruning.json")
    if not path.exists():
        demo = "demo_out" if path.parent.name == "demo" else f"{path.parent.name}_out"
        return missing(ctx, path, f"python scripts/analyze_pruning.py {demo} --out {path.relative_to(ROOT)}")
    doc = _load(path)
    total, tot_out = doc["correspondences"], doc["outliers"]
    rows = []
    for c, v in sorted(doc["contexts"].items(), key=lambda kv: -kv[1]["n"]):
        n = v["n"]
        rows.append([c, f"{100 * n / total:.1f} %", f"{100 * v['inl'] / n:.1f} %", f"{100 * v['gone'] / n:.1f} %",
                     f"{100 * v['out'] / tot_out:.1f} %", f"{100 * v['pr_table'] / n:.1f} %",
                     f"{100 * v['pr_oracle'] / n:.1f} %"])
    head = ["point on", "share of corr.", "true inliers", "on departed objects", "share of all outliers",
            "pruned (table)", "pruned (oracle)"]
    return (f"{doc['queries']} queries, {total / doc['queries']:.0f} correspondences per query (no pruning), "
            f"{100 * (1 - tot_out / total):.1f} % true inliers under the ground-truth pose "
            f"({doc['max_error_px']:g} px); \"pruned\": the match's point below {doc['threshold']:g} at the query "
            "time.\n\n" + _table(head, rows) + "\n" + measured(ctx, doc.get("run"), [path]))


@block("detection-model", "FILE (default persistence/data/detection_model.json): the graded detector's likelihoods")
def detection_model(ctx: Ctx, args: list[str]) -> str:
    import numpy as np

    from presist.reloc.evidence import DetectionModel

    path = ROOT / (args[0] if args else "persistence/data/detection_model.json")
    m = DetectionModel.load(path)
    doc = _load(path)
    pres, dep = (np.asarray(doc["p_outcome"][k]) for k in ("present", "departed"))
    # One representative input per outcome, named by the model's own outcome() binning.
    d_edges, o_edges = list(m.distance_edges), list(m.offset_edges)
    kinds = [("inlier", True, 0.0)] + [
        (f"re-found, d < {hi:g}" if lo is None else f"re-found, d {lo:g}–{hi:g}", False, (hi if lo is None else (lo + hi) / 2) - 1e-6)
        for lo, hi in zip([None, *d_edges[:-1]], d_edges)] + [(f"only d ≥ {d_edges[-1]:g}", False, d_edges[-1] + 0.1)]
    offsets = [(f"< {o_edges[0]:g} px" if i == 0 else (f"≥ {o_edges[-1]:g} px" if i == len(o_edges) else
                f"{o_edges[i - 1]:g}–{o_edges[i]:g} px"), (o_edges[i - 1] if i else 0.0) + 1e-3)
               for i in range(len(o_edges) + 1)] if m.uses_offset else [("", 0.0)]
    named = [(k, o, int(m.outcomes(np.array([inl]), np.array([dist]), np.array([off]))[0]))
             for k, inl, dist in kinds for o, off in offsets]
    named.append((f"no keypoint within {m.radius_px:g} px", "", int(m.outcomes(np.array([False]), np.array([np.inf]),
                                                                           np.array([np.nan]))[0])))
    a_edges = doc["angle_edges"]
    head = ["outcome", "offset", *(f"{a_edges[i]:g}–{a_edges[i + 1]:g}°" for i in range(len(a_edges) - 1))]
    rows = [[k, o, *(f"{pres[j, a, 0]:.3f} / {dep[j, a, 0]:.3f} ({pres[j, a, 0] / max(dep[j, a, 0], 1e-12):.2f})"
                     for a in range(len(a_edges) - 1))] for k, o, j in named]
    return (f"P(outcome | present) / P(outcome | departed) (likelihood ratio), distance-ratio bin "
            f"{doc['scale_edges'][0]:g}–{doc['scale_edges'][1]:g}; detector `{m.detector}`, window {m.radius_px:g} px. "
            f"Calibration: {doc.get('source', '?')}.\n\n" + _table(head, rows)
            + f"\n*Data: `{path.relative_to(ROOT)}` (the built-in detection model).*\n")


# ----------------------------------------------------------------------------- priors evaluation


@block("eval", "DIR/eval.json (default results/eval): `presist eval`'s tables")
def eval_tables(ctx: Ctx, args: list[str]) -> str:
    from presist.mapping.evaluate_priors import markdown

    d = _run_dir(args, "results/eval")
    path = d / "eval.json"
    if not path.exists():
        return missing(ctx, path, "see the commands above")
    run = _load(d / "run.json") if (d / "run.json").exists() else None
    md = markdown(_load(path)).split("\n", 2)[2]  # without its "# Prior evaluation: PATH" title
    fig = d / "mae_vs_horizon.png"
    figure = f"\n![MAE vs horizon]({ctx.link(fig)})\n" if fig.exists() else ""
    return md + figure + "\n" + measured(ctx, run, [path])


@block("vis-contexts", "FILE (default results/eval/vis_contexts.json): median q25 per context")
def vis_contexts(ctx: Ctx, args: list[str]) -> str:
    path = DOCS / (args[0] if args else "results/eval/vis_contexts.json")
    if not path.exists():
        return missing(ctx, path, "python scripts/eval_vis_contexts.py DATASET --priors vis=... table=... "
                                  f"oracle=... --json {path.relative_to(ROOT)}")
    doc = _load(path)
    md = _script("eval_vis_contexts").markdown(doc)
    return md + "\n\n" + measured(ctx, doc.get("run"), [path])


VIS_ADAPT_COMMAND = ("presist demo --out /tmp/vis27/demo_s5 --seed 5 && python scripts/eval_vis_adapt.py "
                     "/tmp/vis27/demo_s5 --work /tmp/vis27/adapt --base BASE=CKPT ... --truth TRUTH=CKPT ... "
                     "--out docs/results/vis/adapt.json")


@block("vis-adapt", "FILE (default results/vis/adapt.json): base / adapted / generator-truth models on a held-out store")
def vis_adapt(ctx: Ctx, args: list[str]) -> str:
    path = DOCS / (args[0] if args else "results/vis/adapt.json")
    if not path.exists():
        return missing(ctx, path, VIS_ADAPT_COMMAND)
    doc = _load(path)
    return _script("eval_vis_adapt").markdown(doc) + "\n\n" + measured(ctx, doc.get("run"), [path])


@block("vis-labels", "FILE (default results/vis/adapt.json): median q25 per context vs the true remaining life")
def vis_labels(ctx: Ctx, args: list[str]) -> str:
    path = DOCS / (args[0] if args else "results/vis/adapt.json")
    if not path.exists():
        return missing(ctx, path, VIS_ADAPT_COMMAND)
    doc = _load(path)
    return _script("eval_vis_adapt").contexts_markdown(doc) + "\n\n" + measured(ctx, doc.get("run"), [path])


@block("vis-bounds", "FILE (default results/vis/bounds.json): scripts/check_vis_bounds.py --out")
def vis_bounds(ctx: Ctx, args: list[str]) -> str:
    path = DOCS / (args[0] if args else "results/vis/bounds.json")
    if not path.exists():
        return missing(ctx, path, "python scripts/check_vis_bounds.py MAPDIR DATASET --evidence LOG "
                                  f"--out {path.relative_to(ROOT)}")
    doc = _load(path)
    return _script("check_vis_bounds").markdown(doc) + "\n\n" + measured(ctx, doc.get("run"), [path])


@block("vis-bounds-rules", "FILE (default results/vis/bounds.json): the rules table of scripts/check_vis_bounds.py --out")
def vis_bounds_rules(ctx: Ctx, args: list[str]) -> str:
    path = DOCS / (args[0] if args else "results/vis/bounds.json")
    if not path.exists():
        return missing(ctx, path, "python scripts/check_vis_bounds.py MAPDIR DATASET --evidence LOG --rules llr count ... "
                                  f"--out {path.relative_to(ROOT)}")
    doc = _load(path)
    return _script("check_vis_bounds").rules_markdown(doc) + "\n\n" + measured(ctx, doc.get("run"), [path])


@block("vis-training", "FILE (default results/vis/training.json): scripts/vis_training.py --out")
def vis_training(ctx: Ctx, args: list[str]) -> str:
    path = DOCS / (args[0] if args else "results/vis/training.json")
    if not path.exists():
        return missing(ctx, path, f"python scripts/vis_training.py NAME=CKPT ... --out {path.relative_to(ROOT)}")
    doc = _load(path)
    return _script("vis_training").markdown(doc) + "\n\n" + measured(ctx, doc.get("run"), [path])


@block("incontext", "DIR/incontext.json (default results/incontext): in-context baselines")
def incontext(ctx: Ctx, args: list[str]) -> str:
    d = _run_dir(args, "results/incontext")
    path = d / "incontext.json"
    if not path.exists():
        return missing(ctx, path, "presist synth /tmp/tracks40 --tracks-only --days 40 --seed 1 && "
                                  "python scripts/incontext.py /tmp/tracks40 --out docs/results/incontext")
    doc = _load(path)
    md = _script("incontext").markdown(doc)
    fig = d / "incontext_mae.png"
    figure = f"\n![MAE vs training days]({ctx.link(fig)})\n" if fig.exists() else ""
    return md.rstrip() + "\n" + figure + "\n" + measured(ctx, doc.get("run"), [path])


# ----------------------------------------------------------------------------- evidence over weeks

EVIDENCE_STORES = (("cal", "default preset, seed 1 (the shipped model's calibration store)"),
                   ("s2", "default preset, seed 2"), ("busy", "busy preset, seed 0"))


def _evidence_dir(args: list[str]) -> Path:
    return _run_dir(args, "results/evidence")


@block("evidence-occlusion", "DIR/occlusion_{cal,s2,busy}.json (default results/evidence): why misses are recorded")
def evidence_occlusion(ctx: Ctx, args: list[str]) -> str:
    d = _evidence_dir(args)
    cats = ("gone", "occluded_unmapped", "occluded_mapped", "in_view")
    rows, files, run = [], [], None
    for key, label in EVIDENCE_STORES:
        path = d / f"occlusion_{key}.json"
        if not path.exists():
            continue
        doc = _load(path)
        files.append(path)
        run = run or doc.get("run")
        for what, sh, rec in (("every miss (no support test)", doc["misses_all"], None),
                              ("supported misses", (doc.get("model_rule") or {}).get("misses_kept"),
                               (doc.get("model_rule") or {}).get("recall"))):
            if sh is None:
                continue
            rows.append([label, what, str(sh["n"])] + [_f(sh[c], ".1f", 100, " %") for c in cats]
                        + [_f((rec or {}).get("gone", 1.0), ".0f", 100, " %")])
    if not rows:
        return missing(ctx, d / "occlusion_cal.json", "python scripts/evidence_occlusion.py MAPDIR DATASET --out "
                                                      "docs/results/evidence/occlusion_cal.json")
    head = ["store", "misses", "n", "object gone", "present, hidden by something unmapped",
            "present, hidden by a mapped object", "present and in view", "misses on gone points kept"]
    return _table(head, rows) + "\n" + measured(ctx, run, files)


@block("evidence-repeats", "DIR/occlusion_{cal,s2,busy}.json: how often a point is missed again within a session")
def evidence_repeats(ctx: Ctx, args: list[str]) -> str:
    d = _evidence_dir(args)
    rows, files = [], []
    for key, label in EVIDENCE_STORES:
        path = d / f"occlusion_{key}.json"
        if not path.exists():
            continue
        r = _load(path)["repeats"]
        files.append(path)
        b = r["by_category"]
        rows.append([label, _f(r["looks_per_point_session"], ".2f"), _f(r["p_miss"], ".2f"),
                     _f(r["p_miss_after_detection"], ".2f"), _f(r["p_miss_after_miss"], ".2f"),
                     _f(b.get("gone"), ".2f"), _f(b.get("occluded_unmapped"), ".2f"), _f(b.get("in_view"), ".2f")])
    if not rows:
        return missing(ctx, d / "occlusion_cal.json", "python scripts/evidence_occlusion.py MAPDIR DATASET --out ...")
    head = ["store", "looks per point and session", "P(miss)", "P(miss), the session's last look detected it",
            "P(miss), the last look missed it", "… point gone", "… hidden by something unmapped", "… present in view"]
    return _table(head, rows) + "\n" + measured(ctx, _load(files[0]).get("run"), files)


@block("evidence-support-grid", "FILE (default results/evidence/occlusion_grid_cal.json): the support rules measured")
def evidence_support_grid(ctx: Ctx, args: list[str]) -> str:
    path = DOCS / (args[0] if args else "results/evidence/occlusion_grid_cal.json")
    if not path.exists():
        return missing(ctx, path, "python scripts/evidence_occlusion.py MAPDIR DATASET --out " + str(path.relative_to(ROOT)))
    doc = _load(path)
    rows = []
    for r in doc["depth_rules"]:
        rule = r["rule"]
        rows.append([f"nearer map point within {rule['radius_px']:g} px, nearer by > {100 * rule['depth_tol']:.0f} %",
                     _f(r["kept_share"], ".0f", 100, " %"), _f(r["recall"]["gone"], ".0f", 100, " %"),
                     _f(r["recall"]["occluded_unmapped"], ".0f", 100, " %"),
                     _f(r["recall"]["occluded_mapped"], ".0f", 100, " %"), _f(r["misses_kept"]["gone"], ".1f", 100, " %")])
    for r in doc["share_rules"]:
        rule = r["rule"]
        rows.append([f"≥ {100 * rule['min_share']:.0f} % of ≥ {rule['min_points']} neighbours within "
                     f"{rule['radius_px']:g} px re-found" + (f" (3D gap > {rule['exclude_rel']:g} × depth)" if rule["exclude_rel"] else ""),
                     _f(r["kept_share"], ".0f", 100, " %"), _f(r["recall"]["gone"], ".0f", 100, " %"),
                     _f(r["recall"]["occluded_unmapped"], ".0f", 100, " %"),
                     _f(r["recall"]["occluded_mapped"], ".0f", 100, " %"), _f(r["misses_kept"]["gone"], ".1f", 100, " %")])
    head = ["a miss is kept when", "misses kept", "… of those on gone points", "… on points hidden by something unmapped",
            "… hidden by a mapped object", "gone share of the kept misses"]
    base = doc["misses_all"]
    return (f"Every miss: {base['n']} on {_load(path)['meta']['localized']} queries, {100 * base['gone']:.1f} % on gone "
            "points.\n\n" + _table(head, rows) + "\n" + measured(ctx, doc.get("run"), [path]))


@block("evidence-calibration", "DIR/calibration_{s2,busy}.json (default results/evidence): models vs ground truth")
def evidence_calibration(ctx: Ctx, args: list[str]) -> str:
    d = _evidence_dir(args)
    out, files = [], []
    for key, label in EVIDENCE_STORES:
        path = d / f"calibration_{key}.json"
        if not path.exists():
            continue
        doc = _load(path)
        files.append(path)
        md = _script("evidence_calibration").markdown(doc)
        png = path.with_suffix(".png")
        fig = f"\n![reliability, {label}]({ctx.link(png)})\n" if png.exists() else ""
        em = (doc["models"].get("self") or {}).get("em") or {}
        note = (f"EM: {em.get('looks')} looks at {em.get('points')} points, {em.get('iterations')} iterations; "
                f"{_f(em.get('points_departed'), '.0f')} points gone by their last look (its posterior).") if em else ""
        out.append(f"**{label}** ({doc['eval_map']['prior']['n']} point-query pairs, "
                   f"{doc['eval_map']['prior']['n_departed']} on gone points). {note}\n\n" + md + fig
                   + "\n" + measured(ctx, doc.get("run"), [path]))
    if not out:
        return missing(ctx, d / "calibration_s2.json", "python scripts/evidence_calibration.py STORE MAPDIR --work DIR "
                                                       "--out docs/results/evidence/calibration_s2.json")
    return "\n".join(out)


@block("evidence-static", "FILE (default results/evidence/static_fox.json): the models on a static real scene")
def evidence_static(ctx: Ctx, args: list[str]) -> str:
    path = DOCS / (args[0] if args else "results/evidence/static_fox.json")
    if not path.exists():
        return missing(ctx, path, f"python scripts/evidence_static_scene.py --work /tmp/fox --out {path.relative_to(ROOT)}")
    doc = _load(path)
    return _script("evidence_static_scene").markdown(doc) + "\n" + measured(ctx, doc.get("run"), [path])


# ----------------------------------------------------------------------------- hloc


@block("hloc-check", "FILE ... (default results/hloc/sacre_coeur.json): scripts/check_hloc.py --out (needs hloc); "
       "several files: fresh reruns, values shown per run")
def hloc_check(ctx: Ctx, args: list[str]) -> str:
    paths = [DOCS / a for a in args] or [DOCS / "results/hloc/sacre_coeur.json"]
    for p in paths:
        if not p.exists():
            return missing(ctx, p, f"PYTHONPATH=HLOC_CHECKOUT python scripts/check_hloc.py --out {p.relative_to(ROOT)}")
    docs = [_load(p) for p in paths]

    def yes(v: bool) -> str:
        return "yes" if v else "**no**"

    def runs(get: Callable[[dict[str, Any]], Any], spec: str = "", unit: str = "") -> str:
        vals = [get(d) for d in docs]
        return " / ".join("—" if v is None else (format(v, spec) + unit if spec else str(v)) for v in vals)

    c0 = docs[0]["checks"]
    same = {k: all(d["checks"]["localize_sfm_equals_hloc_main"][k] for d in docs)
            for k in c0["localize_sfm_equals_hloc_main"]}
    checks = [
        ["`localize_sfm` writes hloc `main()`'s results file, byte for byte (seeded RANSAC)",
         ", ".join(f"{k.replace('@', ' steps, threshold ')}: {yes(v)}" for k, v in same.items())],
        ["hloc `main()` gives the same file twice: seeded / pycolmap's default seed",
         f"{yes(all(d['checks']['hloc_seeded_repeatable'] for d in docs))} / "
         f"{yes(all(d['checks']['hloc_default_seed_repeatable'] for d in docs))}"],
        ["extractor recorded by `presist attach --hloc-features`", runs(lambda d: d["checks"]["extractor"])
         + " (from the file name)"],
        ["plain `presist localize` (SIFT) on that map, query images linked",
         runs(lambda d: f"{d['checks']['plain_sift_localized']}/{len(d['queries'])}") + " localized"],
        ["the same map attached `--descriptor-kind hardnet`",
         "refused (exit 2, pointing to `--hloc`)" if all(d["checks"]["plain_hardnet_rc"] == 2 for d in docs)
         else "**not refused**"],
    ]
    rows = []
    for i, q in enumerate(docs[0]["queries"]):
        def g(key: str, i: int = i) -> Callable[[dict[str, Any]], Any]:
            return lambda d: d["queries"][i].get(key)

        rows.append([f"`{q['image']}`", runs(g("correspondences")), runs(g("hloc_inliers")),
                     runs(g("converted_inliers")), runs(g("converted_rot_deg"), ".3f", "°"),
                     runs(g("converted_center"), ".4f"), runs(g("raw_pp_rot_deg"), ".3f", "°"),
                     runs(g("pp_shift_rot_deg"), ".4f", "°")])
    head = ["query", "2D–3D matches", "hloc inliers", "`--hloc` inliers", "`--hloc` to hloc: rotation", "centre",
            "params copied unchanged: to hloc", "shift"]
    m = docs[0]["model"]
    per = f" (per run: {len(docs)} fresh runs, hloc's SfM included)" if len(docs) > 1 else ""
    return (f"hloc {docs[0].get('hloc_version')}: {runs(lambda d: d['model']['registered'])} of {m['model_images']} "
            f"photos registered, {runs(lambda d: d['model']['points'])} points{per}. Agreement:\n\n"
            + _table(["check", "result"], checks)
            + "\nPer query: `presist localize --hloc` (presist's EPnP RANSAC + OpenCV LM refinement, 12 px) on "
            "the dataset of `presist dataset from-hloc` against hloc's pose (pycolmap LO-RANSAC + refinement; "
            "centres in model units), and with hloc's COLMAP camera params copied into cameras.json unchanged: "
            "its rotation to hloc's, and its shift from the converted dataset's pose:\n\n" + _table(head, rows)
            + "\n" + "".join(measured(ctx, d.get("run"), [p]) for d, p in zip(docs, paths)))


# ----------------------------------------------------------------------------- benchmarks


def _bench(ctx: Ctx, args: list[str], default: str, command: str) -> tuple[dict[str, Any] | None, Path, str | None]:
    path = DOCS / (args[0] if args else default)
    if not path.exists():
        return None, path, missing(ctx, path, command.format(out=path.relative_to(ROOT)))
    return _load(path), path, None


@block("bench-filter", "FILE (default results/bench/filter.json): scripts/bench_filter.py --out")
def bench_filter(ctx: Ctx, args: list[str]) -> str:
    doc, path, note = _bench(ctx, args, "results/bench/filter.json", "python scripts/bench_filter.py --out {out}")
    if doc is None:
        return note or ""
    rows = [[r["operation"], f"{r['ms']:.2f} ms", f"{r['ratio']:.1f}×",
             "—" if r["target"] is None else f"≤ {r['target']:g}×",
             "—" if r["target"] is None else ("met" if r["ratio"] <= r["target"] else "**missed**")]
            for r in doc["rows"]]
    return (f"{doc['n']:,} filters, best of {doc['repeats']} runs ({doc['clock']} time), as ratios to one `np.exp` "
            f"pass over {doc['n']:,} float64 (the memory-bound yardstick, {doc['floor_ms']:.2f} ms):\n\n"
            + _table(["operation", "time", "ratio to np.exp", "goal", ""], rows) + "\n"
            + measured(ctx, doc.get("run"), [path]))


@block("bench-ransac", "FILE (default results/bench/ransac.json): scripts/bench_ransac.py --out")
def bench_ransac(ctx: Ctx, args: list[str]) -> str:
    doc, path, note = _bench(ctx, args, "results/bench/ransac.json", "python scripts/bench_ransac.py --out {out}")
    if doc is None:
        return note or ""
    rows = [[f"{100 * r['outliers']:.0f} %", r["estimator"], f"{r['time_ms']:.2f} ms", f"{r['ratio_default']:.2f}×",
             f"{r['ratio_same_p']:.2f}×", f"{r['t_err_median']:.4f}", f"{r['t_err_p90']:.4f}",
             f"{r['r_err_median_deg']:.3f}°", f"{r['inliers']:.0f}", _f(r.get("iterations"), ".0f")]
            for r in doc["rows"]]
    head = ["outliers", "estimator", "time (median)", "/ pycolmap default", "/ pycolmap same p", "t err median",
            "t err 90th pct", "R err median", "inliers", "iterations"]
    return (f"{doc['n']} correspondences, 1 px noise, 8 px threshold, {doc['scenes']} scenes × {doc['repeats']} "
            f"repeats; ours and OpenCV with p = {doc['confidence']}, {doc['min_iterations']}–{doc['max_iterations']} "
            "iterations; iterations are means.\n\n" + _table(head, rows) + "\n" + measured(ctx, doc.get("run"), [path]))


@block("bench-synth", "FILE (default results/bench/synth.json): scripts/bench_synth.py --out")
def bench_synth(ctx: Ctx, args: list[str]) -> str:
    doc, path, note = _bench(ctx, args, "results/bench/synth.json", "python scripts/bench_synth.py --out {out}")
    if doc is None:
        return note or ""
    rows = [[r["preset"], f"{r['images']} ({r['map_images']} map)", str(r["sessions"]), str(r["objects"]),
             f"{r['wall_s']:.1f} s", f"{r['cpu_s']:.1f} s", f"{1000 * r['wall_s'] / r['images']:.0f} ms",
             "—" if r.get("goal_s") is None else
             f"< {r['goal_s']:g} s ({'met' if r['wall_s'] < r['goal_s'] else '**missed**'})"] for r in doc["rows"]]
    ctx_rows = [[r["preset"], ", ".join(f"{k} {v}" for k, v in r["by_context"].items())] for r in doc["rows"]]
    return (_table(["preset", "images", "sessions", "objects", "wall", "CPU", "per image", "goal"], rows)
            + "\nObjects by context:\n\n" + _table(["preset", "objects by context"], ctx_rows) + "\n"
            + measured(ctx, doc.get("run"), [path]))


@block("bench-vis", "FILE (default results/bench/vis.json): scripts/bench_vis.py --out")
def bench_vis(ctx: Ctx, args: list[str]) -> str:
    doc, path, note = _bench(ctx, args, "results/bench/vis.json", "python scripts/bench_vis.py --out {out}")
    if doc is None:
        return note or ""
    rows = [[r["model"], r["device"], f"{r['ms_per_image']:.1f}", f"{r['ms_per_mask']:.3f}",
             f"{r['masks_per_image']:.0f}"] for r in doc["rows"]]
    return (f"{doc['images']} map images, all masks of an image batched, best of {doc['repeat']} per image, "
            "median over images.\n\n" + _table(["model", "device", "ms / image", "ms / mask (query + head)",
                                                "masks / image"], rows)
            + "\n" + measured(ctx, doc.get("run"), [path]))


@block("bench-evidence", "FILE (default results/bench/evidence.json): scripts/bench_evidence.py --out")
def bench_evidence(ctx: Ctx, args: list[str]) -> str:
    doc, path, note = _bench(ctx, args, "results/bench/evidence.json",
                             "python scripts/bench_evidence.py demo_out/map_table demo_out/dataset "
                             "--feature-cache demo_out/query_features --out {out}")
    if doc is None:
        return note or ""
    rows = [[r["detector"], str(r["queries"]), f"{r['cpu_ms_min']:.1f}", f"{r['cpu_ms_median']:.1f}",
             f"{r['cpu_ms_max']:.1f}", f"{r['wall_ms_median']:.1f}"] for r in doc["rows"]]
    return (f"Map of {doc['points']} points; best of {doc['repeat']} per query.\n\n"
            + _table(["detector", "queries", "CPU ms min", "CPU ms median", "CPU ms max", "wall ms median"], rows)
            + "\n" + measured(ctx, doc.get("run"), [path]))


@block("slam", "FILE (default results/slam/slam.json): scripts/slam_store.py --out")
def slam_table(ctx: Ctx, args: list[str]) -> str:
    doc, path, note = _bench(ctx, args, "results/slam/slam.json",
                             "python scripts/slam_store.py demo_out/dataset demo_out/map_vis "
                             "--feature-cache demo_out/query_features --seeds 0 1 2 --out {out}")
    if doc is None:
        return note or ""
    return _script("slam_store").markdown(doc) + "\n" + measured(ctx, doc.get("run"), [path])


@block("slam-days", "FILE (default results/slam/slam.json): scripts/slam_store.py --out, ATE per day")
def slam_days(ctx: Ctx, args: list[str]) -> str:
    doc, path, note = _bench(ctx, args, "results/slam/slam.json",
                             "python scripts/slam_store.py demo_out/dataset demo_out/map_vis "
                             "--feature-cache demo_out/query_features --seeds 0 1 2 --out {out}")
    if doc is None:
        return note or ""
    return _script("slam_store").markdown_days(doc) + "\n" + measured(ctx, doc.get("run"), [path])


@block("slam-cost", "FILE (default results/slam/slam.json): scripts/slam_store.py --out, time per frame")
def slam_cost(ctx: Ctx, args: list[str]) -> str:
    doc, path, note = _bench(ctx, args, "results/slam/slam.json",
                             "python scripts/slam_store.py demo_out/dataset demo_out/map_vis "
                             "--feature-cache demo_out/query_features --seeds 0 1 2 --out {out}")
    if doc is None:
        return note or ""
    return _script("slam_store").markdown_cost(doc) + "\n" + measured(ctx, doc.get("run"), [path])


@block("slam-gates", "FILE... (default results/slam/slam.json): scripts/slam_store.py --out files, removal against scaling")
def slam_gates(ctx: Ctx, args: list[str]) -> str:
    paths = [DOCS / a for a in (args or ["results/slam/slam.json"])]
    missing_ = [p for p in paths if not p.exists()]
    if missing_:
        return missing(ctx, missing_[0], "python scripts/slam_store.py DATASET MAPDIR --out "
                       f"{missing_[0].relative_to(ROOT)}")
    runs = [(p.stem, _load(p)) for p in paths]
    return _script("slam_store").markdown_scale_vs_remove(runs) + "\n" + measured(ctx, None, paths)


@block("bench-map", "FILE (default results/bench/map.json): scripts/bench_map.py --json")
def bench_map(ctx: Ctx, args: list[str]) -> str:
    doc, path, note = _bench(ctx, args, "results/bench/map.json",
                             "python scripts/bench_map.py --store demo_out/dataset --poses sfm,known --json {out}")
    if doc is None:
        return note or ""
    rows = []
    for r in doc["sfm"]:
        c, a, tm = r["counts"], r["alignment"] or {}, r["timings"] or {}
        err = (f"{a['center_error_median']:.3g} / {a['center_error_max']:.3g}" if a.get("aligned") else "n/a")
        rot = (f"{a['rotation_error_median_deg']:.2f}° / {a['rotation_error_max_deg']:.2f}°" if a.get("aligned") else "n/a")
        rows.append([r["poses"], str(r["matcher"]), f"{c['registered_images']}/{c['map_images']}", str(c["points"]), err,
                     rot, *(_f(tm.get(k), ".1f", 1, " s") for k in ("sift_s", "matching_s", "mapping_s")),
                     _f(tm.get("S_T_s"), ".0f", 1000, " ms"), f"{r['wall_s']:.1f} s"])
    st = doc["st"]
    out = ""
    if rows:
        name = (doc["sfm"][0].get("dataset") or {}).get("name") or doc["store"]
        out += (f"Store `{name}`; camera-centre errors after the Sim3 to the ground truth, in metres:\n\n"
                + _table(["poses", "matcher", "registered", "points", "centre err median / max", "rotation err median / max",
                          "SIFT", "matching", "mapping", "S_T", "total"], rows) + "\n")
    out += (f"S_T alone (segment association: mask sampling, prior lookup, weighted log-medians) on "
            f"{st['points']:,} synthetic points with {st['observations']:,} observations, best of {st['repeats']}: "
            f"**{1000 * st['S_T_s']:.0f} ms** (+ {1000 * st['weibull_s']:.0f} ms for the Weibull fit).\n\n")
    return out + measured(ctx, doc.get("run"), [path])


@block("map-quality", "DIR/*.json (default results/map_quality): one bench_map.py --json run per store seed")
def map_quality(ctx: Ctx, args: list[str]) -> str:
    d = _run_dir(args, "results/map_quality")
    paths = sorted(d.glob("*.json"))
    if not paths:
        return missing(ctx, d / "seed0.json", "python scripts/bench_map.py --store /tmp/store0 --seed 0 --json "
                                             "docs/results/map_quality/seed0.json (one per store seed)")
    rows, runs = [], []
    for p in paths:
        doc = _load(p)
        runs.append(doc.get("run"))
        for r in doc["sfm"]:
            # the --poses auto check's errors, else (a --poses sfm run: no check) the map's alignment to the truth
            chk, c, tm = r.get("sfm_check") or r.get("alignment") or {}, r["counts"], r.get("timings") or {}
            ext = chk.get("gt_extent")
            if chk.get("center_error_median") is None or not ext:
                continue
            rows.append([(r.get("dataset") or {}).get("name", p.stem), f"{c['registered_images']}/{c['map_images']}",
                         f"{100 * chk['center_error_median'] / ext:.2f} % / {100 * chk['center_error_max'] / ext:.2f} % "
                         f"({100 * chk['center_error_median']:.1f} / {100 * chk['center_error_max']:.1f} cm)",
                         f"{chk['rotation_error_median_deg']:.2f}° / {chk['rotation_error_max_deg']:.2f}°",
                         ("not run (--poses sfm)" if not r.get("sfm_check") else
                          "kept" if not chk.get("fallback_reason") else f"fell back: {chk['fallback_reason']}"),
                         " / ".join(_f(tm.get(k), ".0f", 1, " s") for k in ("sift_s", "matching_s", "mapping_s"))])
    head = ["store", "registered", "centre err median / worst (of the extent)", "rotation err median / worst",
            "`--poses auto`", "SIFT / matching / mapping"]
    return _table(head, rows) + "\n" + "".join(measured(ctx, run, [p]) + "\n" for run, p in zip(runs, paths))


@block("bench-query", "DIR (default results/bench_query): scripts/bench_query.py --out DIR")
def bench_query(ctx: Ctx, args: list[str]) -> str:
    d = _run_dir(args, "results/bench_query")
    path = d / "bench_query.json"
    if not path.exists():
        return missing(ctx, path, "python scripts/bench_query.py --demo-dir demo_out --queries 0 "
                                  f"--out {d.relative_to(ROOT)}")
    doc = _load(path)
    md = _script("bench_query").markdown(doc)
    fig = d / "cost_vs_map_size.png"
    figure = f"\n![query cost vs map size]({ctx.link(fig)})\n" if fig.exists() else ""
    return md + figure + "\n" + measured(ctx, doc.get("run"), [path])


# ----------------------------------------------------------------------------- the anchor (ExMaps, PROSAC, threshold)

ANCHOR_ROWS = ("none", "vis", "oracle+evidence", "exmaps", "vis-prosac", "vis+prosac", "vis+exmaps", "existence")


@block("anchor-table", "DIR/report.json (default results/anchor/demo): the anchor rows beside presist's, hard queries")
def anchor_table(ctx: Ctx, args: list[str]) -> str:
    d = _run_dir(args, "results/anchor/demo")
    run = _load(d / "run.json") if (d / "run.json").exists() else None
    path = d / "report.json"
    if not path.exists():
        return missing(ctx, path, f"{DEMO_COMMAND} && python scripts/docs_tables.py import-demo demo_out "
                                  f"--to {d.relative_to(DOCS).as_posix()} --image ''")
    methods = _load(path)["methods"]
    names = [n for n in ANCHOR_ROWS if n in methods] or list(methods)
    rows = []
    for name in names:
        m = methods[name]
        paired = m.get("iterations_paired")
        counts = "—" if name == "none" or not paired or m.get("iterations_more") is None else \
            f"{m['iterations_more']} / {m['iterations_fewer']}"
        rows.append([f"`{name}`", _method_text(name), _f(m.get("inlier_ratio"), ".2f", 100),
                     f"{_f(m.get('iterations'), '.0f')} / {_f(m.get('iterations_median'), '.0f')} / "
                     f"{_f(m.get('iterations_gmean'), '.1f')}", counts, _f(m.get("t_err_m"), ".1f", 100, " cm"),
                     _f(m.get("r_err_deg"), ".2f", 1, "°"), _f(m.get("localized"), ".0f", 100, " %"),
                     _f(m.get("query_time_s"), ".0f", 1e3, " ms")])
    head = ["method", "what prunes / orders", "inliers %", "iterations mean / median / gmean",
            "queries with more / fewer iterations than `none`", "t err", "R err", "localized", "query time"]
    n = methods[names[0]]["n_queries"]
    return (_table(head, rows) + f"\n{n} queries; inliers and iterations are over the queries (gmean: geometric "
            "mean), t and R errors medians over the localized ones; query time = matching + pruning + RANSAC.\n\n"
            + measured(ctx, run, [path]))


@block("anchor-verdict", "DIR/report.json (default results/anchor/demo): presist's best row against ExMaps, per measure")
def anchor_verdict(ctx: Ctx, args: list[str]) -> str:
    from presist.reloc.summary import anchor_markdown

    d = _run_dir(args, "results/anchor/demo")
    run = _load(d / "run.json") if (d / "run.json").exists() else None
    path = d / "report.json"
    if not path.exists():
        return missing(ctx, path, f"{DEMO_COMMAND} && python scripts/docs_tables.py import-demo demo_out "
                                  f"--to {d.relative_to(DOCS).as_posix()} --image ''")
    text = anchor_markdown(_load(path)["methods"])
    return (text or "*The run has no `exmaps` row.*\n") + "\n" + measured(ctx, run, [path])


@block("bench-robust", "FILE (default results/anchor/robust.json): scripts/bench_robust.py --out")
def bench_robust(ctx: Ctx, args: list[str]) -> str:
    doc, path, note = _bench(ctx, args, "results/anchor/robust.json",
                             "python scripts/bench_robust.py demo_out --out {out}")
    if doc is None:
        return note or ""
    return (f"{doc['n_queries']} queries; `fired`: queries where the rule changed what RANSAC got; `S` / `SxE`: the "
            "fallback's PROSAC order (S(t), or S(t) × ExMaps' score):\n\n" + _script("bench_robust").markdown(doc)
            + "\n\n" + measured(ctx, doc.get("run"), [path]))


@block("sweep", "DIR/sweep.json (default results/sweep/demo): `presist sweep`'s table and plot")
def sweep_table(ctx: Ctx, args: list[str]) -> str:
    from presist.reloc.sweep import markdown as sweep_markdown

    d = _run_dir(args, "results/sweep/demo")
    path = d / "sweep.json"
    if not path.exists():
        return missing(ctx, path, f"presist sweep demo_out/map_vis demo_out/dataset --out {d.name}_sweep && "
                                  f"cp {d.name}_sweep/sweep.json {d.name}_sweep/sweep.png {d.relative_to(ROOT)}/")
    run = _load(d / "run.json") if (d / "run.json").exists() else None
    fig = d / "sweep.png"
    figure = f"\n![sweep]({ctx.link(fig)})\n" if fig.exists() else ""
    return sweep_markdown(_load(path)) + "\n" + figure + "\n" + measured(ctx, run, [path])


@block("bench-prosac", "FILE (default results/anchor/prosac.json): scripts/bench_prosac.py --out")
def bench_prosac(ctx: Ctx, args: list[str]) -> str:
    doc, path, note = _bench(ctx, args, "results/anchor/prosac.json",
                             "python scripts/bench_prosac.py demo_out --out {out}")
    if doc is None:
        return note or ""
    return (f"{doc['n_queries']} queries, {doc['n_correspondences_mean']:.0f} correspondences per query (map "
            f"`{doc['map']}`, nothing pruned):\n\n" + _script("bench_prosac").markdown(doc) + "\n\n"
            + measured(ctx, doc.get("run"), [path]))


@block("bench-exmaps", "FILE (default results/anchor/exmaps_t_half.json): scripts/bench_exmaps.py --out")
def bench_exmaps(ctx: Ctx, args: list[str]) -> str:
    doc, path, note = _bench(ctx, args, "results/anchor/exmaps_t_half.json",
                             "python scripts/bench_exmaps.py demo_out --out {out}")
    if doc is None:
        return note or ""
    return (f"{doc['n_queries']} queries, matched once without pruning:\n\n" + _script("bench_exmaps").markdown(doc)
            + "\n\n" + measured(ctx, doc.get("run"), [path]))


@block("maintenance", "DIR (default results/maintenance): scripts/bench_maintenance.py --json DIR/maintenance.json")
def maintenance(ctx: Ctx, args: list[str]) -> str:
    d = _run_dir(args, "results/maintenance")
    path = d / "maintenance.json"
    if not path.exists():
        return missing(ctx, path, "presist synth /tmp/long --preset long && python scripts/bench_maintenance.py "
                                  f"/tmp/long --out /tmp/bench_long --json {path.relative_to(ROOT)}")
    doc = _load(path)
    md = _script("bench_maintenance").markdown(doc)
    fig = d / "maintenance.png"
    figure = f"\n![the strategies day by day]({ctx.link(fig)})\n" if fig.exists() else ""
    return md + figure + "\n" + measured(ctx, doc.get("run"), [path])


@block("maintenance-summary", "DIR (default results/maintenance): every maintenance.json under it (one per store)")
def maintenance_summary(ctx: Ctx, args: list[str]) -> str:
    d = _run_dir(args, "results/maintenance")
    paths = sorted(d.rglob("maintenance.json"))
    if not paths:
        return missing(ctx, d / "maintenance.json", "python scripts/bench_maintenance.py STORE --out DIR --json "
                                                   f"{(d / 'maintenance.json').relative_to(ROOT)}")
    rows, runs = [], []
    for p in paths:
        doc = _load(p)
        runs.append(doc.get("run"))
        g = doc.get("goals") or {}
        days = sorted({r["day"] for r in doc["days"]})
        rows.append([doc.get("dataset", p.parent.name), str(len(days)), _f(g.get("inlier_ratio_ratio_min"), ".1%"),
                     _f(g.get("localized_share_ratio_min"), ".1%"), _f(g.get("cost_ratio"), ".1%"),
                     _f(g.get("points_ratio_last_day"), ".2f", 1, "×")])
    head = ["store", "days", "maintained / remapped inlier ratio, worst day ≥ 7", "localized share, worst day ≥ 7",
            "cumulative mapping CPU", "points on the last day / day 0"]
    return _table(head, rows) + "\n" + "".join(measured(ctx, run, [p]) + "\n" for run, p in zip(runs, paths))


@block("maintenance-readjust", "DIR under results/: scripts/bench_maintenance.py --strategies maintained remapped "
                              "maintained+readjust --json DIR/maintenance.json")
def maintenance_readjust(ctx: Ctx, args: list[str]) -> str:
    d = _run_dir(args, "results/maintenance_readjust")
    path = d / "maintenance.json"
    if not path.exists():
        return missing(ctx, path, "python scripts/bench_maintenance.py STORE --out DIR --strategies maintained remapped "
                                  f"maintained+readjust --json {path.relative_to(ROOT)}")
    doc = _load(path)
    return _script("bench_maintenance").readjust_markdown(doc) + "\n" + measured(ctx, doc.get("run"), [path])


@block("maintenance-fox", "FILE (default results/maintenance/fox.json): scripts/check_extend_fox.py --out")
def maintenance_fox(ctx: Ctx, args: list[str]) -> str:
    doc, path, note = _bench(ctx, args, "results/maintenance/fox.json", "python scripts/check_extend_fox.py --out {out}")
    if doc is None:
        return note or ""
    al, own = doc.get("alignment") or {}, doc.get("attached_alignment") or {}
    rows = [[f"{doc['model_images']} photos, {doc['model_points']} points", f"{doc['registered']}/{doc['session_images']}",
             f"{doc['inliers_median']:.0f}", str(doc["old_points_seen"]), str(doc["new_points"]),
             f"{_f(al.get('center_error_median'), '.3f')} / {_f(al.get('center_error_max'), '.3f')}",
             f"{_f(al.get('rotation_error_median_deg'), '.2f', 1, '°')} / {_f(al.get('rotation_error_max_deg'), '.2f', 1, '°')}",
             f"{_f(own.get('center_error_median'), '.3f')} / {_f(own.get('rotation_error_median_deg'), '.2f', 1, '°')}",
             f"{doc['extend_cpu_s']:.1f} s"]]
    head = ["attached model", "photos registered", "inliers (median)", "old points seen", "new points",
            "centre err median / worst (transforms.json units)", "rotation err median / worst",
            "the model's own photos: centre / rotation err median", "extend CPU"]
    return _table(head, rows) + "\n" + measured(ctx, doc.get("run"), [path])


# ----------------------------------------------------------------------------- Ray (docs/ray.md)

# Inputs of the model on paper that this machine cannot measure (no GPU, no cluster, no VLM server):
# each is shown as an assumption beside the measured figures it is combined with.
RAY_ASSUMED = {
    "vis_gpu_s_per_image": (0.05, "PreSIST-Vis (DINOv2 ViT-L, 476×644) per image on one GPU, seconds"),
    "lang_h_per_map": (2.3, "PreSIST-Lang per map on one VLM server, hours (the paper's figure)"),
    "images_per_store": (100, "map images per store (the demo store)"),
    "queries_per_store": (80, "queries per store and day (the demo store)"),
    "points_per_store": (1_000_000, "points per store map"),
    "gpus_per_machine": (8, "GPUs per machine"),
    "cores_per_machine": (64, "CPU cores per machine"),
    "servers_per_machine": (1, "VLM servers per machine (one per 8 GPUs)"),
    "network_gb_s": (1.25, "network between machines, GB/s (10 Gbit/s)"),
}


def _ray_bench(ctx: Ctx, args: list[str]) -> tuple[dict[str, Any] | None, Path, str | None]:
    return _bench(ctx, args, "results/ray/bench.json",
                  "python scripts/bench_ray.py --repeat 3 --out {out}")


@block("bench-ray", "FILE (default results/ray/bench.json): scripts/bench_ray.py --out")
def bench_ray(ctx: Ctx, args: list[str]) -> str:
    doc, path, note = _ray_bench(ctx, args)
    if doc is None:
        return note or ""
    tpath = RESULTS / "ray" / "transfer.json"  # the map transfer measured with a demo map as template
    tdoc = _load(tpath) if tpath.exists() else None
    return (f"A local cluster ({doc['cluster']}; Ray {doc['ray']}); medians with (min–max, number of runs):\n\n"
            + _script("bench_ray").markdown(doc, None if tdoc is None else tdoc["transfer"]) + "\n"
            + measured(ctx, doc.get("run"), [path])
            + ("" if tdoc is None else "\nThe map transfer: " + measured(ctx, tdoc.get("run"), [tpath])))


def _hours(s: float) -> str:
    if s >= 2 * 86400:
        return f"{s / 86400:,.0f} days"
    return f"{s / 3600:.1f} h" if s >= 3600 else f"{s / 60:.1f} min" if s >= 60 else f"{s:.0f} s"


@block("ray-model", "FILE (default results/ray/bench.json): the model on paper from bench_ray.py's figures")
def ray_model(ctx: Ctx, args: list[str]) -> str:
    doc, path, note = _ray_bench(ctx, args)
    if doc is None:
        return note or ""
    a = {k: v for k, (v, _) in RAY_ASSUMED.items()}
    ov, loc, tr = doc["overheads"], doc["localize"], doc["transfer"]
    tpath = RESULTS / "ray" / "transfer.json"
    if tpath.exists():
        tr = _load(tpath)["transfer"]
    task = ov["task_s_pipelined"]
    # Per query at the model's map size: bench_query's fastest search on its largest synthetic map
    # (measured, this machine), else this run's tiny map (a lower bound).
    q_s, q_from = loc["serial_s_per_query"]["median"], f"the tiny map's {loc['points']:,} points"
    bq = RESULTS / "bench_query" / "bench_query.json"
    files = [path] + ([tpath] if tpath.exists() else [])
    if bq.exists():
        big = max(_load(bq).get("synthetic") or [{}], key=lambda r: r.get("points", 0))
        if big.get("rows"):
            q_s = min(v["median_ms"] for v in big["rows"].values()) / 1e3
            q_from = f"{big['points']:,} points, bench_query's fastest search"
            files.append(bq)
    map_bytes = tr["bytes"] * a["points_per_store"] / tr["points"]
    rows = []
    for stores in (1_000, 100_000):
        for n in (1, 10, 100):
            gpus, cores, servers = n * a["gpus_per_machine"], n * a["cores_per_machine"], n * a["servers_per_machine"]
            imgs = stores * a["images_per_store"]
            vis = imgs * (a["vis_gpu_s_per_image"] + task) / gpus
            lang = stores * a["lang_h_per_map"] * 3600 / servers
            queries = stores * a["queries_per_store"]
            loc_s = queries * (q_s + task) / cores
            ship = stores * map_bytes / (n * a["network_gb_s"] * 1e9)  # each map once to one machine
            rows.append([f"{stores:,}", str(n), _hours(vis), _hours(lang), _hours(loc_s + ship), _hours(ship)])
    assumed = "\n".join(f"- {text}: **{v:,}** (assumed)" for v, text in RAY_ASSUMED.values())
    return ("Measured on this machine (2 shared cores, under load: see the lines below): Ray's per-task overhead "
            f"{1e3 * task:.1f} ms; localization {1e3 * q_s:.0f} ms per query on one core ({q_from}); "
            f"a {a['points_per_store']:,}-point map {map_bytes / 1e6:.0f} MB. Not measurable here, so assumed:\n\n"
            + assumed + "\n\n"
            + _table(["stores", "machines", "vis priors", "lang priors", "localize (a day's queries)",
                      "of which map transfer"], rows)
            + "\n" + "".join(measured(ctx, _load(f).get("run"), [f]) for f in files))


@block("ray-update", "FILE (default results/ray/update.json): scripts/bench_ray_update.py --out")
def ray_update(ctx: Ctx, args: list[str]) -> str:
    doc, path, note = _bench(ctx, args, "results/ray/update.json",
                             "python scripts/bench_ray_update.py demo_out --out {out}")
    if doc is None:
        return note or ""
    rows = [[r["run"], f"{r['localized']}/{r['queries']}", _f(r["inlier_ratio"], ".1f", 100, " %"),
             "—" if r["inlier_ratio_vs_serial"] is None or r["window_s"] == 0.0
             else f"{100 * r['inlier_ratio_vs_serial']:+.2f} pt",
             _f(r["iterations"], ".1f"), _f(r["t_err_median"], ".3f"), "—" if r["records"] is None else str(r["records"]),
             f"{r['wall_s']:.0f} s"] for r in doc["rows"]]
    gap = doc.get("query_gap_s") or {}
    by = {r["window_s"]: r for r in doc["rows"]}
    kept = ""
    if None in by and 0.0 in by and by[0.0]["inlier_ratio"] != by[None]["inlier_ratio"]:
        gain = by[0.0]["inlier_ratio"] - by[None]["inlier_ratio"]
        shares = [f"{100 * (r['inlier_ratio'] - by[None]['inlier_ratio']) / gain:.0f} % with {w:g} s windows"
                  for w, r in sorted((w, r) for w, r in by.items() if w)]
        kept = ("\nOf the serial loop's inlier-ratio gain over no evidence, the windows keep " + ", ".join(shares)
                + ". The accuracy columns are deterministic (no spread over reruns); the walls are single runs on "
                "a loaded machine, and the first row's includes building the map's search graph once.\n")
    return (f"The demo's store ({doc['rows'][0]['queries']} queries; {doc['workers']} Ray workers; queries "
            f"{gap.get('min', 0):g} s apart within a session, sessions up to {gap.get('max', 0):g} s apart):\n\n"
            + _table(["run", "localized", "inlier ratio", "vs serial loop", "iterations", "t err median",
                      "records", "wall"], rows)
            + kept + "\n" + measured(ctx, doc.get("run"), [path]))


# ----------------------------------------------------------------------------- code-derived blocks


def _help_text(argv: list[str]) -> str:
    """``presist ARGV --help`` as printed, at HELP_COLUMNS wide."""
    from presist.reloc import cli

    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(HELP_COLUMNS)
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(io.StringIO()):
            try:
                cli.main([*argv, "--help"])
            except SystemExit:
                pass
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old
    return buf.getvalue().rstrip() + "\n"


def _subcommands(command: str) -> list[str]:
    """The sub-commands of one ``presist`` command (``priors table|…``, ``vis train|…``), from its parser."""
    import argparse as ap
    import importlib

    from presist.reloc.cli import COMMANDS

    parser = ap.ArgumentParser(prog=f"presist {command}")
    importlib.import_module(COMMANDS[command][0]).add_arguments(parser)
    for action in parser._actions:  # argparse keeps sub-parsers only here
        if isinstance(action, ap._SubParsersAction):
            return list(action.choices)
    return []


@block("cli", "every `presist` command's --help (reloc.cli.COMMANDS and their sub-commands)")
def cli_reference(ctx: Ctx, args: list[str]) -> str:
    from presist.reloc.cli import COMMANDS

    out = ["## presist", "", "```text", _help_text([]).rstrip(), "```", ""]
    for command, (_, help_) in COMMANDS.items():
        out += [f"## presist {command}", "", f"{help_[0].upper()}{help_[1:]}.", "", "```text",
                _help_text([command]).rstrip(), "```", ""]
        for sub in _subcommands(command):
            out += [f"### presist {command} {sub}", "", "```text", _help_text([command, sub]).rstrip(), "```", ""]
    return "\n".join(out)


def _first_paragraph(path: Path) -> str:
    doc = ast.get_docstring(ast.parse(path.read_text(), str(path))) or ""
    para = doc.strip().split("\n\n")[0]
    return " ".join(line.strip() for line in para.splitlines()).replace("|", "\\|") or "*(no docstring)*"


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return "presist." + ".".join(parts)


@block("modules", "the first paragraph of every module's docstring under persistence/, mapping/, reloc/")
def modules(ctx: Ctx, args: list[str]) -> str:
    out = []
    for package in ("persistence", "mapping", "reloc"):
        files = sorted((ROOT / package).rglob("*.py"), key=lambda p: _module_name(p))
        rows = [[f"`{_module_name(f)}`", _first_paragraph(f)] for f in files if f.name != "__main__.py"]
        out += [f"### `presist.{package}`", "", _table(["module", "what it holds"], rows)]
    return "\n".join(out)


@block("scripts", "the first paragraph of every script's docstring under scripts/")
def scripts_table(ctx: Ctx, args: list[str]) -> str:
    rows = [[f"`scripts/{f.name}`", _first_paragraph(f)] for f in sorted((ROOT / "scripts").glob("*.py"))]
    return _table(["script", "what it does"], rows)


# ----------------------------------------------------------------------------- rendering


def render(path: Path, text: str) -> tuple[str, list[str]]:
    """The file's text with every block rendered, and the blocks whose text changed."""
    changed: list[str] = []
    ctx = Ctx(path)

    def sub(m: re.Match[str]) -> str:
        spec = m["spec"].split()
        if not spec or spec[0] not in BLOCKS:
            line = text[: m.start()].count("\n") + 1
            raise SystemExit(f"{path.relative_to(ROOT)}:{line}: unknown generated block {m['spec']!r}; "
                             f"known: {', '.join(sorted(BLOCKS))}")
        body = BLOCKS[spec[0]][0](ctx, spec[1:])
        body = body if body.endswith("\n") else body + "\n"
        if body != m["body"]:
            changed.append(f"{path.relative_to(ROOT)}:{text[: m.start()].count(chr(10)) + 1}: {m['spec']}")
        return m["open"] + body + m["close"]

    return BLOCK_RE.sub(sub, text), changed


def rewrite(check: bool) -> int:
    stale: list[str] = []
    for path in targets():
        text = path.read_text()
        if "<!-- generated:" not in text:
            continue
        new, changed = render(path, text)
        stale += changed
        if not check and new != text:
            path.write_text(new)
    if check and stale:
        print("generated blocks out of date (run `python scripts/docs_tables.py`):\n  " + "\n  ".join(stale))
        return 1
    if not check:
        print(f"{len(stale)} block(s) rewritten" + (":\n  " + "\n  ".join(stale) if stale else ""))
    return 0


# ----------------------------------------------------------------------------- import a demo run


def _without(doc: dict[str, Any], *keys: str) -> dict[str, Any]:
    return {k: v for k, v in doc.items() if k not in keys}


def import_demo(demo: Path, dest: Path, image: str | None, commit: str | None = None) -> None:
    """The small JSON outputs of a finished ``presist demo`` into DEST, with the run's provenance."""
    need = [demo / "demo.json", demo / "report" / "report.json", demo / "report" / "gain.json"]
    absent = [str(p) for p in need if not p.exists()]
    if absent:
        raise SystemExit(f"{demo}: not a finished presist demo (missing {', '.join(absent)}); run `presist demo --out {demo}`")
    dest.mkdir(parents=True, exist_ok=True)
    state = _load(demo / "demo.json")
    # report.json and eval_map.json without their per-query lists (results.jsonl in the run has them).
    provenance.write_json(dest / "report.json", _without(_load(demo / "report" / "report.json"), "per_query"))
    shutil.copyfile(demo / "report" / "gain.json", dest / "gain.json")
    shutil.copyfile(demo / "demo.json", dest / "demo.json")
    for src in sorted(demo.glob("eval_map_*/eval_map.json")):
        provenance.write_json(dest / f"{src.parent.name}.json", _without(_load(src), "per_query"))
    if (demo / "map_table" / "map.json").exists():
        shutil.copyfile(demo / "map_table" / "map.json", dest / "map.json")
    finished = max(v["finished"] for v in state["done"].values())
    flags = "".join(f" --{k} {state[k]}" for k in ("preset", "seed", "poses") if k in state)
    run = {"command": f"presist demo --out {demo.name}{flags}",
           "date": datetime.fromtimestamp(finished, timezone.utc).isoformat(timespec="seconds"),
           "commit": commit or provenance._commit(),
           "commit_note": "given to import-demo" if commit else "the checkout's commit when the run was imported",
           "machine": provenance.machine()}
    provenance.write_json(dest / "run.json", run)
    if image:
        heatmap(demo, image, DOCS / "assets" / "survival_heatmap.png")
    print(f"imported {demo} -> {dest.relative_to(ROOT)}")


def heatmap(demo: Path, image: str, out: Path) -> None:
    """The README's picture: ``presist show`` of one map image of the oracle map, as a small PNG."""
    import tempfile

    from PIL import Image

    from presist.reloc import cli

    with tempfile.TemporaryDirectory() as tmp:
        rc = cli.main(["show", str(demo / "map_oracle"), "--image", image, "--at", "0.1h,1d,5d", "--out", tmp])
        if rc:
            raise SystemExit(f"presist show failed ({rc})")
        (png,) = Path(tmp).rglob("*_survival.png")
        im = Image.open(png).convert("RGB")
        w = 1200
        if im.width > w:
            im = im.resize((w, round(im.height * w / im.width)), Image.LANCZOS)
        out.parent.mkdir(parents=True, exist_ok=True)
        im.quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(out, optimize=True)
    print(f"heat-map of {image} -> {out.relative_to(ROOT)} ({out.stat().st_size // 1024} KB)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="Blocks: " + "; ".join(f"{k}: {v[1]}" for k, v in sorted(BLOCKS.items())))
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 naming every stale block")
    ap.add_argument("--list", action="store_true", help="list the block names and what each reads")
    sub = ap.add_subparsers(dest="action")
    imp = sub.add_parser("import-demo", help="copy a finished `presist demo` run's small outputs into docs/results/")
    imp.add_argument("demo", type=Path, help="the demo directory (presist demo --out DIR)")
    imp.add_argument("--to", default="results/demo", help="under docs/ (default results/demo)")
    imp.add_argument("--commit", help="the commit the demo ran on (default: this checkout's, at import)")
    imp.add_argument("--image", default="day0_map/0034.jpg",
                     help="map image of the README's heat-map (docs/assets/survival_heatmap.png); '' for none")
    note = sub.add_parser("note", help="write DIR/run.json (command, date, commit, machine) for a run made by a "
                                       "command that does not record them itself (e.g. presist eval)")
    note.add_argument("dir", type=Path, help="the run's folder under docs/results/")
    note.add_argument("--command", required=True, help="the command line that made the run's files")
    a = ap.parse_args(argv)
    if a.action == "note":
        provenance.write_json(a.dir / "run.json", {**provenance.run_info(), "command": a.command})
        print(f"wrote {a.dir / 'run.json'}")
    if a.list:
        for k, (_, reads) in sorted(BLOCKS.items()):
            print(f"{k:18s} {reads}")
        return 0
    if a.action == "import-demo":
        import_demo(a.demo, DOCS / a.to, a.image or None, a.commit)
    return rewrite(a.check)


if __name__ == "__main__":
    raise SystemExit(main())
