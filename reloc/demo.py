"""``presist demo``: synth -> priors -> maps -> localize -> report, end to end, resumable.

```
OUT/
  demo.json              preset, seed, poses and the stages already finished (a rerun skips them)
  dataset/               the synthetic store (presist synth)
  priors_table.jsonl     class-only table prior        priors_oracle.jsonl  true per-track prior
  priors_vis.jsonl       PreSIST-Vis (shipped offline checkpoint; vis_model/ when it must train one)
  sfm_work/              ONE COLMAP reconstruction, shared by both maps (only the priors differ)
  map_table/ map_oracle/ map_vis/  persistence-aware maps
  query_features/        query SIFT, extracted once before the three (timed) localization runs
  results/{none,table,oracle,vis}.jsonl   localization of every query image
  results/{none,table,oracle,vis}.viz/   correspondence drawings of the 2 worst and 2 best queries
  report/                report.html (self-contained), report.json, report.md, PNG plots, heat-maps
```
Evidence rows (reloc.gain): ``table+evidence``, ``oracle+evidence`` (localize --update, logs in
``evidence/``), the ground-truth upper bound ``existence``; ``eval_map_{table,oracle}/`` and
``report/gain.md`` (each method's share of the achievable gain existence - none, per day).
Methods: ``none`` = no survival pruning (table map, --no-prune; the map's points are the same in
both maps), ``table`` = pruning with the class table prior, ``oracle`` = pruning with the true
remaining-life prior (`priors oracle`), ``vis`` = pruning with PreSIST-Vis priors (the offline
random-init model, trained on other seeds).
Anchor rows (reloc.anchor): ``exmaps`` (ExMaps' visibility score ordering PROSAC, with its live model;
log in ``evidence/exmaps.jsonl``), ``vis-prosac`` (nothing pruned, PROSAC ordered by PreSIST-Vis' S(t)),
``vis+prosac`` (pruned at 0.25, the rest ordered by S(t)) and ``vis+exmaps`` (pruned at 0.25, the
rest ordered by S(t) times ExMaps' score).
Every results line carries the ground-truth ``departed`` shares (reloc.departed; the store is
synthetic), and ``report/gain.md`` their means per day.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from presist.persistence.atomic import atomic_write_text

METHODS = ("none", "table", "oracle", "vis")


class DemoError(ValueError):
    pass


class _State:
    def __init__(self, out: Path, preset: str, seed: int, poses: str = "auto"):
        self.path = out / "demo.json"
        self.doc: dict[str, Any] = {"preset": preset, "seed": seed, "poses": poses, "done": {}}
        if self.path.exists():
            old = json.loads(self.path.read_text())
            # A demo.json from before --poses existed was mapped with "auto".
            have = (old.get("preset"), old.get("seed"), old.get("poses", "auto"))
            if have != (preset, seed, poses):
                raise DemoError(
                    f"{out} holds a demo with preset {have[0]!r}, seed {have[1]}, poses {have[2]!r}; "
                    f"use another --out or delete it to run preset {preset!r}, seed {seed}, poses {poses!r}"
                )
            self.doc = {**old, "poses": poses}

    def done(self, stage: str) -> bool:
        return stage in self.doc["done"]

    def mark(self, stage: str, seconds: float) -> None:
        self.doc["done"][stage] = {"seconds": round(seconds, 3), "finished": time.time()}
        atomic_write_text(self.path, json.dumps(self.doc, indent=2) + "\n")


def _stage(state: _State, name: str, outputs: list[Path], fn, log=print) -> None:
    if state.done(name) and all(p.exists() for p in outputs):
        log(f"[demo] {name}: done before, reused")
        return
    log(f"[demo] {name} ...")
    t = time.perf_counter()
    fn()
    dt = time.perf_counter() - t
    state.mark(name, dt)
    log(f"[demo] {name}: {dt:.1f} s")


def _cli(argv: list[str]) -> None:
    from presist.reloc import cli

    rc = cli.main(argv)
    if rc != 0:
        raise DemoError(f"`presist {' '.join(argv)}` failed with exit code {rc}")


def run_demo(out: str | Path, preset: str = "default", seed: int = 0, verbose: bool = False,
             log=print, poses: str = "auto") -> dict[str, Any]:
    """Run (or resume) the whole pipeline in ``out``; returns the report dict.

    ``poses``: the maps' ``sfm.poses`` (auto: SfM, falling back to the dataset's poses when its
    check fails; known: triangulate from the dataset's poses, so pose errors are the localizer's)."""
    from presist.mapping.build import build_map
    from presist.mapping.synth import generate

    from presist.reloc.localize import LocalizeConfig
    from presist.reloc.pruning import PruneConfig
    from presist.reloc.ransac import RansacConfig
    from presist.reloc.report import text_table, write_report
    from presist.reloc.results import localize_to_file

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state = _State(out, preset, seed, poses)
    ds_dir = out / "dataset"
    work = out / "sfm_work"
    priors = {src: out / f"priors_{src}.jsonl" for src in ("table", "oracle", "vis")}
    maps = {src: out / f"map_{src}" for src in ("table", "oracle", "vis")}
    results = {m: out / "results" / f"{m}.jsonl" for m in METHODS}

    _stage(state, "synth", [ds_dir / "dataset.json"], lambda: generate(ds_dir, preset=preset, seed=seed), log)
    for src in ("oracle", "table"):
        _stage(state, f"priors_{src}", [priors[src]],
               lambda src=src: _cli(["priors", src, str(ds_dir), "--out", str(priors[src])]), log)
    # PreSIST-Vis: the shipped offline checkpoint (trained on stores of other seeds), one thread.
    def vis_priors() -> None:
        from presist.mapping.priors_vis import demo_checkpoint

        ckpt = demo_checkpoint(seed, out / "vis_model", log=lambda s: log(f"  {s}"))
        _cli(["priors", "vis", str(ds_dir), "--checkpoint", str(ckpt), "--out", str(priors["vis"]), "--threads", "1"])

    _stage(state, "priors_vis", [priors["vis"]], vis_priors, log)
    map_conf = {"sfm": {"seed": seed, "poses": poses}}
    for src in ("table", "oracle", "vis"):
        # Same work dir: the second map reuses the first one's reconstruction.
        _stage(state, f"map_{src}", [maps[src] / "map.json"],
               lambda src=src: build_map(ds_dir, maps[src], priors[src], map_conf, work=work, verbose=verbose,
                                         log=lambda s: log(f"  {s}")), log)
    def extract_query_features() -> None:
        # Before any timed run, so that no method's matching shares the CPU with SIFT threads
        # (the first method's query time was ~30 % higher when it extracted as it went).
        from tqdm import tqdm

        from presist.mapping import PersistentMap
        from presist.mapping.dataset import load
        from presist.reloc.localize import Localizer, select_queries

        ds = load(ds_dir)
        loc = Localizer(PersistentMap.load(maps["table"]), LocalizeConfig(seed=seed), feature_cache=out / "query_features")
        for im in tqdm(select_queries(ds), desc="query SIFT", unit="img"):
            loc.features(ds, im.name)

    _stage(state, "query_features", [out / "query_features"], extract_query_features, log)
    plans = {
        "none": (maps["table"], PruneConfig(enabled=False)),
        "table": (maps["table"], PruneConfig(threshold=0.25)),
        "oracle": (maps["oracle"], PruneConfig(threshold=0.25)),
        "vis": (maps["vis"], PruneConfig(threshold=0.25)),
    }
    for method, (map_dir, prune) in plans.items():
        conf = LocalizeConfig(name=method, seed=seed, prune=prune, ransac=RansacConfig(seed=seed), departed=True)

        def go(map_dir: Path = map_dir, conf: LocalizeConfig = conf, method: str = method) -> None:
            results[method].parent.mkdir(parents=True, exist_ok=True)
            # localize_to_file resumes on its own; the stage mark only says it finished.
            localize_to_file(map_dir, ds_dir, results[method], conf, feature_cache=out / "query_features")

        _stage(state, f"localize_{method}", [results[method]], go, log)
    from presist.reloc.viz import draw_extremes

    for method, (map_dir, prune) in plans.items():  # cheap (4 queries each); redraws only what changed
        conf = LocalizeConfig(name=method, seed=seed, prune=prune, ransac=RansacConfig(seed=seed), departed=True)
        rows = [r for r in map(json.loads, filter(str.strip, results[method].read_text().splitlines()))
                if r.get("method") == method]
        draw_extremes(map_dir, ds_dir, results[method], conf, rows, 2, feature_cache=out / "query_features",
                      log=lambda s: log(f"  {s}"))
    from presist.reloc.gain import run_evidence_rows, write_gain

    # Evidence rows (+ the ground-truth existence upper bound) and eval-map, on the same maps/features.
    results.update(run_evidence_rows(out, ds_dir, maps, seed, lambda n, o, f: _stage(state, n, o, f, log), log))
    from presist.reloc.anchor import run_anchor_rows

    # The anchor (ExMaps) and PROSAC ordering by S(t), on the same maps/features.
    results.update(run_anchor_rows(out, ds_dir, maps, seed, lambda n, o, f: _stage(state, n, o, f, log)))
    rep_dir = out / "report"
    rep = write_report(list(results.values()), rep_dir, maps=[maps["table"], maps["oracle"]])
    gain = write_gain(list(results.values()), rep_dir)
    state.mark("report", 0.0)
    log("")
    log(text_table(rep["methods"]))
    log("")
    log(gain["markdown"])
    log(f"report: {rep_dir / 'report.html'}  (report.md, report.json, "
        f"{', '.join(rep['plots'].values()) or 'no plots'} beside it)")
    log(f"results: {results['none'].parent}/  maps: {maps['table']}, {maps['oracle']}  dataset: {ds_dir}")
    return rep


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="demo_out", help="demo directory (default demo_out); a rerun resumes")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic store (0: the README's table)")
    parser.add_argument("--preset", choices=("default", "tiny", "busy"), default="default",
                        help="synthetic store (tiny: a quick smoke run; busy: opening hours, see presist synth)")
    parser.add_argument("--poses", choices=("auto", "sfm", "known"), default="auto",
                        help="map poses, as presist map --poses (auto: SfM, the dataset's poses when its check "
                             "fails; known: the dataset's poses, so that pose errors are the localizer's own)")


def run(args: argparse.Namespace) -> int:
    try:
        run_demo(args.out, args.preset, args.seed, verbose=bool(getattr(args, "verbose", False)), poses=args.poses)
    except DemoError as e:
        print(f"presist demo: {e}", file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.stage_cli import stage_main

    return stage_main(sys.modules[__name__], "demo", argv)


if __name__ == "__main__":
    raise SystemExit(main())
