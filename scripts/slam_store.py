"""Persistence-gated landmarks in a long-term iSAM2 smoother, on a dataset's walks: ATE per gate.

Runs ``presist.reloc.slam`` over the walks of DATASET (default: every session the map was not built
from, in time order, one smoother over all days): the query path's PnP inliers as each frame's
landmark observations (computed once), the dataset's odometry (``odometry.jsonl``, else derived from
the truth as ``presist synth`` derives the map walk's; ``--seeds`` redraws it), and one run per
variant: ``all`` (no gate), ``prior`` (the map's filters), ``evidence`` (+ the evidence loop),
``truth`` (ground-truth gate, the bound), ``prior-scale`` / ``evidence-scale`` (noise scaling
instead of removal). Reports the absolute trajectory error (ATE, camera centres after the map's
Sim3) online and smoothed, its spread over days and seeds, each variant's share of the bound's ATE
improvement, and the update time per frame.

    python scripts/slam_store.py DATASET MAPDIR [--variants all,prior,evidence,truth] [--seeds 0 1 2]
        [--sessions S ...] [--feature-cache DIR] [--landmark-sigma-m 0.02] [--out docs/results/slam/slam.json]

On the demo's store: ``presist demo --out demo_out`` then
``python scripts/slam_store.py demo_out/dataset demo_out/map_vis --feature-cache demo_out/query_features``.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import provenance  # noqa: E402

DEFAULT_VARIANTS = "all,prior,evidence,truth,prior-scale,evidence-scale,prior-freeze,evidence-freeze,truth-freeze"


def _stats(values: list[float | None]) -> dict[str, float | None]:
    import numpy as np

    v = np.array([x for x in values if x is not None], dtype=np.float64)
    if not v.size:
        return {"mean": None, "std": None, "min": None, "max": None}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "min": float(v.min()), "max": float(v.max())}


def summarize(runs: dict[str, list[Any]], days: Any, sessions: list[str]) -> dict[str, Any]:
    """Per variant: ATE online / final over seeds, per day (mean over seeds) and its spread over
    days, the median frame error, update and evidence times; then each one's share of the bound."""
    import numpy as np

    from presist.reloc.slam.trajectory import ate, ate_by_group

    out: dict[str, Any] = {}
    for name, seed_runs in runs.items():
        v = seed_runs[0].variant
        per_seed = []
        for r in seed_runs:
            per_seed.append({
                "ate_online_m": ate(r.t_err_online), "ate_final_m": ate(r.t_err_final),
                "median_online_m": float(np.nanmedian(r.t_err_online)) if np.isfinite(r.t_err_online).any() else None,
                "r_err_online_deg_median": float(np.nanmedian(r.r_err_online)) if np.isfinite(r.r_err_online).any() else None,
                "per_day_online_m": {str(k): x for k, x in ate_by_group(r.t_err_online, days).items()},
                "per_day_final_m": {str(k): x for k, x in ate_by_group(r.t_err_final, days).items()},
            })
        day_keys = list(per_seed[0]["per_day_online_m"])
        per_day = {d: _stats([s["per_day_online_m"][d] for s in per_seed])["mean"] for d in day_keys}
        per_day_final = {d: _stats([s["per_day_final_m"][d] for s in per_seed])["mean"] for d in day_keys}
        upd = np.concatenate([[u.time_s for u in r.updates] for r in seed_runs])
        cpu = np.concatenate([r.update_cpu_s for r in seed_runs])
        ev = np.concatenate([r.evidence_s for r in seed_runs])
        out[name] = {
            "label": v.label, "survival": v.survival, "gate": v.gate,
            "ate_online_m": _stats([s["ate_online_m"] for s in per_seed]),
            "ate_final_m": _stats([s["ate_final_m"] for s in per_seed]),
            "median_online_m": _stats([s["median_online_m"] for s in per_seed]),
            "r_err_online_deg_median": _stats([s["r_err_online_deg_median"] for s in per_seed]),
            "per_day_online_m": per_day, "per_day_final_m": per_day_final,
            "per_day_spread_online_m": _stats(list(per_day.values())),
            "update_ms": {"mean": float(1000 * upd.mean()), "median": float(1000 * np.median(upd)),
                          "max": float(1000 * upd.max())},
            "update_cpu_ms": {"mean": float(1000 * cpu.mean()), "median": float(1000 * np.median(cpu))},
            "evidence_ms": {"mean": float(1000 * ev.mean()), "median": float(1000 * np.median(ev))},
            "counts_seed0": seed_runs[0].counts,
            "per_seed": per_seed,
            "t_err_online_seed0_m": [None if not np.isfinite(x) else round(float(x), 6) for x in seed_runs[0].t_err_online],
        }
    return compare(out)


def compare(rows: dict[str, Any]) -> dict[str, Any]:
    """Each variant's gain over ``all`` (paired over seeds: the same odometry draw for every variant)
    and its share of its bound's gain, from the per-seed ATEs (so a run file can be re-rendered).
    A share is given only where the bound's gain is positive and above three times its spread over seeds."""
    if "all" not in rows:
        return rows
    for row in rows.values():
        row["gain_vs_all_m"] = {}
        for key in ("ate_online_m", "ate_final_m"):
            diffs = [None if b[key] is None or x[key] is None else b[key] - x[key]
                     for b, x in zip(rows["all"]["per_seed"], row["per_seed"])]
            row["gain_vs_all_m"][key] = _stats(diffs)
        row["share_of_bound"] = {}
    for name, row in rows.items():
        if name in ("all", "truth", "truth-freeze"):
            continue
        bname = bound_of(row["gate"], rows)
        if bname not in rows:
            continue
        for key in ("ate_online_m", "ate_final_m"):
            b = rows[bname]["gain_vs_all_m"][key]
            g = row["gain_vs_all_m"][key]["mean"]
            clear = b["mean"] is not None and b["mean"] > 0 and b["mean"] > 3 * (b["std"] or 0.0)
            row["share_of_bound"][key] = g / b["mean"] if clear and g is not None else None
    return rows


def bound_of(gate: str, rows: dict[str, Any]) -> str:
    return "truth-freeze" if gate == "freeze" and "truth-freeze" in rows else "truth"


def _cm(v: float | None, spec: str = ".2f") -> str:
    return "—" if v is None else format(100 * v, spec)


def _gain_of(g: dict[str, Any], n_seeds: int = 2) -> str:
    if g.get("mean") is None:
        return "—"
    return f"{100 * g['mean']:+.3f}" + (f" ± {100 * (g.get('std') or 0):.3f}" if n_seeds > 1 else "")


def _gain(r: dict[str, Any], key: str, n_seeds: int = 2) -> str:
    return _gain_of((r.get("gain_vs_all_m") or {}).get(key) or {}, n_seeds)


def _pm(s: dict[str, Any], n_seeds: int) -> str:
    return _cm(s["mean"], ".3f") + (f" ± {_cm(s['std'], '.3f')}" if n_seeds > 1 else "")


def markdown(doc: dict[str, Any]) -> str:
    """The ATE table (the docs' generated block renders this)."""
    rows = compare(doc["variants"])
    n = len(doc["seeds"])
    head = ["variant", "what gates the landmarks", "ATE online cm", "gain over `all` cm", "ATE smoothed cm",
            "gain over `all` cm (smoothed)", "share of its bound (online / smoothed)", "median error cm"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in rows.items():
        sh = r.get("share_of_bound") or {}

        def pct(x: float | None) -> str:
            return "—" if x is None else f"{100 * x:.0f} %"

        share = ("bound" if name in ("truth", "truth-freeze") else "—" if name == "all"
                 else f"{pct(sh.get('ate_online_m'))} / {pct(sh.get('ate_final_m'))} of `{bound_of(r['gate'], rows)}`")
        lines.append("| " + " | ".join([
            f"`{name}`", r["label"], _pm(r["ate_online_m"], n), _gain(r, "ate_online_m", n), _pm(r["ate_final_m"], n),
            _gain(r, "ate_final_m", n), share, _cm(r["median_online_m"]["mean"])]) + " |")
    bounds = {b: rows[b]["gain_vs_all_m"] for b in ("truth", "truth-freeze") if b in rows}
    fe = doc["frontend"]
    notes = [
        "",
        f"{doc['n_frames']} frames in {len(doc['sessions'])} sessions over days {', '.join(doc['days'])}, one smoother "
        f"over all of them; odometry: {doc['odometry']['from_file']} frames from odometry.jsonl, "
        f"{doc['odometry']['derived']} derived; "
        + (f"{n} odometry seed(s) ({', '.join(map(str, doc['seeds']))}): ± is the standard deviation over seeds, the "
           "gains are paired (the same odometry draw for every variant). " if n > 1 else
           "one odometry draw: no spread over seeds. ") +
        "Online: each frame's pose right after its own update (what the robot has then); smoothed: after the last "
        f"frame. Landmark prior σ = {100 * doc['smoother']['landmark_sigma_m']:g} cm, pixel σ = "
        f"{doc['smoother']['pixel_sigma']:g} px, Huber {doc['smoother']['huber_px']:g} px, survival threshold "
        f"{doc['smoother']['threshold']:g}; the map's prior: {', '.join(doc['map']['prior']) or '?'}.",
        "",
        f"Front-end: {fe['observations']} PnP-inlier observations, {fe['departed']} "
        f"({_pct(fe['departed'], fe['observations'])}) of them on landmarks whose object had left by the frame's time "
        f"(ground truth); the front-end's PnP poses alone: ATE {_cm(fe['pnp_ate_m'], '.3f')} cm. The bounds' ATE "
        "improvement over `all`: " + "; ".join(f"`{b}` online {_gain_of(g['ate_online_m'], n)} cm, smoothed "
                                                f"{_gain_of(g['ate_final_m'], n)} cm" for b, g in bounds.items())
        + (" (a share of a bound is given only where the bound improves on `all` by more than three times its spread "
           "over seeds)." if n > 1 else " (a share of a bound is given only where the bound improves on `all`)."),
    ]
    rp = fe.get("residual_px") or {}
    if rp.get("present") and rp.get("departed"):
        p, d = rp["present"], rp["departed"]
        notes += ["", "Reprojection error of the observations at the frames' true poses (landmarks through the map's "
                  f"Sim3, so the map's own error is in it): present landmarks median {p['median']:.2f} px, 90th "
                  f"percentile {p['p90']:.2f} px, {100 * p['over_huber']:.0f} % beyond the Huber threshold; departed "
                  f"landmarks {d['median']:.2f} / {d['p90']:.2f} px, {100 * d['over_huber']:.0f} %."]
    return "\n".join(lines + notes) + "\n"


def markdown_scale_vs_remove(runs: list[tuple[str, dict[str, Any]]]) -> str:
    """Removal against noise scaling with the same survival, per run file: the ATE of each and how
    much lower scaling's is (positive: scaling better)."""
    head = ["run", "survival", "ATE online cm (remove / scale)", "ATE smoothed cm (remove / scale)",
            "scale better by, cm (online / smoothed)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    wins = total = 0
    for name, doc in runs:
        rows = doc["variants"]
        for surv in ("prior", "evidence"):
            rem, sca = rows.get(surv), rows.get(f"{surv}-scale")
            if rem is None or sca is None:
                continue
            cells, better = [], []
            for key in ("ate_online_m", "ate_final_m"):
                a, b = rem[key]["mean"], sca[key]["mean"]
                cells.append(f"{_cm(a, '.3f')} / {_cm(b, '.3f')}")
                better.append(f"{100 * (a - b):+.3f}")
                wins += int(b <= a)
                total += 1
            lines.append("| " + " | ".join([f"{name} (days {', '.join(doc['days'])})", f"`{surv}`", *cells,
                                             " / ".join(better)]) + " |")
    return ("\n".join(lines) + f"\n\nScaling's ATE is at most removal's in {wins} of {total} comparisons (mean over "
            "the odometry seeds of each run).\n")


def day_bins(days: list[str], max_columns: int = 10) -> list[list[str]]:
    """The days as table columns: one each, or (more than ``max_columns`` days) runs of consecutive
    days of about a week."""
    if len(days) <= max_columns:
        return [[d] for d in days]
    n_bins = math.ceil(len(days) / 7)
    size = math.ceil(len(days) / n_bins)
    return [days[k:k + size] for k in range(0, len(days), size)]


def markdown_days(doc: dict[str, Any]) -> str:
    """ATE per day (online, mean over seeds) and its spread over the days; a long run's days in bins
    of about a week (the RMS of the bin's per-day ATEs)."""
    rows = doc["variants"]
    bins = day_bins(list(doc["days"]))
    head = ["variant", *[f"day {b[0]}" if len(b) == 1 else f"days {b[0]}–{b[-1]}" for b in bins],
            "spread over days (sd, min–max)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def rms(r: dict[str, Any], b: list[str]) -> float | None:
        v = [r["per_day_online_m"].get(d) for d in b]
        v = [x for x in v if x is not None]
        return math.sqrt(sum(x * x for x in v) / len(v)) if v else None

    for name, r in rows.items():
        sp = r["per_day_spread_online_m"]
        lines.append("| " + " | ".join([f"`{name}`", *[_cm(rms(r, b), ".2f") for b in bins],
                                         f"{_cm(sp['std'])}, {_cm(sp['min'])}–{_cm(sp['max'])}"]) + " |")
    what = ("ATE in cm of each day's frames" if all(len(b) == 1 for b in bins) else
            "ATE in cm (the RMS of the per-day ATEs of the days in each column; the spread is over single days)")
    return "\n".join(lines) + f"\n\n{what}, online, mean over the odometry seeds.\n"


def markdown_cost(doc: dict[str, Any]) -> str:
    """Update time per frame and what the gate did to the graph."""
    rows = doc["variants"]
    head = ["variant", "update ms / frame (mean, median)", "update CPU ms / frame (mean)", "evidence ms / frame",
            "observations gated", "landmarks removed / re-added", "re-weighted", "landmarks in the graph at the end"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in rows.items():
        c = r["counts_seed0"]
        ev = f"{r['evidence_ms']['mean']:.0f}" if r["survival"] == "evidence" else "—"
        lines.append("| " + " | ".join([
            f"`{name}`", f"{r['update_ms']['mean']:.0f}, {r['update_ms']['median']:.0f}",
            f"{r['update_cpu_ms']['mean']:.0f}", ev, f"{c['n_gated']} of {c['n_observations']}",
            f"{c['n_removed']} / {c['n_readded']}", str(c["n_reweighted"]), str(c["n_active_end"])]) + " |")
    fe = doc["frontend"]
    return ("\n".join(lines) + f"\n\nUpdate: the gate, the factors, iSAM2's update and the frame's pose estimate (the "
            f"front-end apart: {fe['ms_per_frame']:.0f} ms / frame); evidence: the evidence loop's search after the pose "
            "and the filter update. Counts from odometry seed 0.\n")


def _pct(a: int, b: int) -> str:
    return "—" if not b else f"{100 * a / b:.1f} %"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path, help="dataset folder (images.jsonl, cameras.json, ...; tracks.jsonl for the truth row)")
    ap.add_argument("map", type=Path, metavar="MAPDIR", help="presist map (its prior is the 'prior' rows' gate)")
    ap.add_argument("--variants", default=DEFAULT_VARIANTS, help=f"comma-separated (default: {DEFAULT_VARIANTS})")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="odometry seeds (derived odometry only)")
    ap.add_argument("--sessions", nargs="+", help="the walks (default: every session the map was not built from)")
    ap.add_argument("--feature-cache", type=Path, help="query SIFT cache folder (presist localize's)")
    ap.add_argument("--landmark-sigma-m", type=float, default=None, help="landmark prior sigma (default: SmootherConfig's)")
    ap.add_argument("--threshold", type=float, default=None, help="survival gate threshold (default 0.25)")
    ap.add_argument("--out", type=Path, metavar="FILE.json", help="write the numbers, command, date and machine here")
    a = ap.parse_args(argv)
    run_meta = provenance.run_info(None if argv is None else [sys.argv[0], *argv])

    import numpy as np

    from presist.mapping import PersistentMap
    from presist.mapping.dataset import load
    from presist.mapping.visibility import map_views
    from presist.reloc.evidence import DetectionModel, point_truth
    from presist.reloc.localize import map_time
    from presist.reloc.slam import (VARIANTS, SlamError, SmootherConfig, frame_odometry, observe_frames, run_walks,
                                    session_factors, walk_images)
    from presist.reloc.slam.trajectory import ate, day_of, frame_errors, truth_residuals

    names = [v.strip() for v in a.variants.split(",") if v.strip()]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        ap.error(f"--variants: unknown {unknown}; known: {', '.join(VARIANTS)}")
    try:
        pmap, ds = PersistentMap.load(a.map), load(a.dataset)
        images = walk_images(pmap, ds, a.sessions)
    except (SlamError, ValueError, FileNotFoundError) as e:
        print(f"slam_store: {e}", file=sys.stderr)
        return 2
    sconf = SmootherConfig.from_dict({k: v for k, v in (("landmark_sigma_m", a.landmark_sigma_m),
                                                        ("threshold", a.threshold)) if v is not None})
    needs_truth = any(VARIANTS[v].survival == "truth" for v in names)
    truth = point_truth(pmap, ds) if ds.tracks else None
    if needs_truth and truth is None:
        print(f"slam_store: {a.dataset}: no tracks.jsonl, so no 'truth' variant; drop it from --variants", file=sys.stderr)
        return 2

    t0 = time.perf_counter()

    def fe_progress(k: int, n: int, fo: Any) -> None:
        if k == n - 1 or (k + 1) % 10 == 0:
            print(f"front-end: {k + 1}/{n} frames ({time.perf_counter() - t0:.0f} s)", flush=True)

    frames = observe_frames(pmap, ds, images, feature_cache=a.feature_cache, progress=fe_progress)
    sessions = [im.session for im in images]
    days = day_of(np.array([im.time for im in images]), float(pmap.meta.get("map_time_start", map_time(pmap))))
    n_obs = int(sum(fo.rows.size for fo in frames))
    n_dep = int(sum((~truth.present(float(fo.image.time))[fo.rows]).sum() for fo in frames)) if truth is not None else 0
    pnp_err, _ = frame_errors([fo.cam_from_map for fo in frames], [im.cam_from_world for im in images], pmap.sim3)
    # How wrong the observations of departed landmarks are as constraints, next to the others'.
    resid = {"present": [], "departed": []}
    if truth is not None:
        for fo in frames:
            e = truth_residuals(fo.rows, fo.uv, pmap.xyz, fo.image.cam_from_world, fo.K, pmap.sim3)
            gone = ~truth.present(float(fo.image.time))[fo.rows]
            resid["present"].append(e[~gone])
            resid["departed"].append(e[gone])
    residual_px = {}
    for key, parts in resid.items():
        e = np.concatenate(parts) if parts else np.zeros(0)
        e = e[np.isfinite(e)]
        residual_px[key] = None if not e.size else {
            "n": int(e.size), "median": float(np.median(e)), "p90": float(np.percentile(e, 90)),
            "over_huber": float(np.mean(e > sconf.huber_px))}

    model = DetectionModel.of_map(pmap)
    views = map_views(pmap.reconstruction, pmap.point_ids)
    odo_counts: dict[str, int] = {}
    seeds = list(dict.fromkeys(a.seeds))
    runs: dict[str, list[Any]] = {v: [] for v in names}
    for seed in seeds:
        odometry, odo_counts = frame_odometry(ds, images, seed)
        factors = session_factors([im.name for im in images], sessions, odometry)
        for v in names:
            t1 = time.perf_counter()
            r = run_walks(pmap, frames, factors, VARIANTS[v], sconf, truth=truth, model=model, views=views)
            runs[v].append(r)
            print(f"seed {seed} {v:15s} ATE online {_cm(ate(r.t_err_online), '.3f')} cm, smoothed "
                  f"{_cm(ate(r.t_err_final), '.3f')} cm; update {1000 * np.mean([u.time_s for u in r.updates]):.0f} ms/frame; "
                  f"{r.counts}; {time.perf_counter() - t1:.0f} s", flush=True)
        if odo_counts["derived"] == 0 and len(seeds) > 1:
            print("slam_store: every frame's odometry comes from odometry.jsonl: other seeds would repeat it; one seed run")
            seeds = seeds[:1]
            break
    doc = {
        "run": None,
        "dataset": {"path": str(a.dataset), "name": ds.name},
        "map": {"path": str(a.map), "points": int(len(pmap.xyz)),
                "prior": sorted((pmap.meta.get("priors") or {}).get("sources", {}))},
        "sessions": list(dict.fromkeys(sessions)), "days": [str(d) for d in dict.fromkeys(days.tolist())],
        "n_frames": len(images), "seeds": seeds, "odometry": odo_counts,
        "smoother": sconf.to_dict(), "detection_model": model.source,
        "frontend": {"observations": n_obs, "departed": n_dep, "pnp_ate_m": ate(pnp_err), "residual_px": residual_px,
                     "localized": int(sum(fo.localized for fo in frames)),
                     "ms_per_frame": float(1000 * np.mean([fo.time_s for fo in frames]))},
        "variants": summarize(runs, days, sessions),
        "frames": [im.name for im in images],
    }
    print(markdown(doc))
    if a.out:
        doc["run"] = provenance.finish(run_meta)
        provenance.write_json(a.out, doc)
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
