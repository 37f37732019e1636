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
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import provenance  # noqa: E402

DEFAULT_VARIANTS = "all,prior,evidence,truth,prior-scale,evidence-scale"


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
    if "all" in out:
        # Paired over seeds (the same odometry draw for every variant): the gain's own spread.
        for name, row in out.items():
            for key in ("ate_online_m", "ate_final_m"):
                diffs = [None if b[key] is None or x[key] is None else b[key] - x[key]
                         for b, x in zip(out["all"]["per_seed"], row["per_seed"])]
                row.setdefault("gain_vs_all_m", {})[key] = _stats(diffs)
    if "all" in out and "truth" in out:
        for key in ("ate_online_m", "ate_final_m"):
            base, bound = out["all"][key]["mean"], out["truth"][key]["mean"]
            gain = None if base is None or bound is None else base - bound
            for name, row in out.items():
                x = row[key]["mean"]
                row.setdefault("share_of_bound", {})[key] = (
                    None if gain is None or x is None or gain <= 0 else (base - x) / gain)
            out["truth"].setdefault("bound_gain_m", {})[key] = gain
    return out


def _cm(v: float | None, spec: str = ".2f") -> str:
    return "—" if v is None else format(100 * v, spec)


def markdown(doc: dict[str, Any]) -> str:
    """The results table (the docs' generated block renders this)."""
    rows = doc["variants"]
    seeds = doc["seeds"]
    head = ["variant", "what gates the landmarks", "ATE online cm", "per-day ATE cm (min–max)", "ATE smoothed cm",
            "share of the bound (online / smoothed)", "median error cm", "update ms / frame (mean, median)",
            "evidence ms / frame"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in rows.items():
        a, f, d = r["ate_online_m"], r["ate_final_m"], r["per_day_spread_online_m"]
        spread = f" ± {_cm(a['std'], '.2f')}" if len(seeds) > 1 else ""
        fspread = f" ± {_cm(f['std'], '.2f')}" if len(seeds) > 1 else ""
        sh = r.get("share_of_bound") or {}

        def pct(x: float | None) -> str:
            return "—" if x is None else f"{100 * x:.0f} %"

        share = "bound" if name == "truth" else f"{pct(sh.get('ate_online_m'))} / {pct(sh.get('ate_final_m'))}"
        ev = f"{r['evidence_ms']['mean']:.0f}" if r["survival"] == "evidence" else "—"
        lines.append("| " + " | ".join([
            f"`{name}`", r["label"], _cm(a["mean"], ".3f") + spread, f"{_cm(d['min'])}–{_cm(d['max'])}",
            _cm(f["mean"], ".3f") + fspread, share, _cm(r["median_online_m"]["mean"]),
            f"{r['update_ms']['mean']:.0f}, {r['update_ms']['median']:.0f}", ev]) + " |")
    b = (rows.get("truth") or {}).get("bound_gain_m") or {}
    fe = doc["frontend"]
    notes = [
        "",
        f"{doc['n_frames']} frames in {len(doc['sessions'])} sessions over days {', '.join(doc['days'])} "
        f"(one smoother over all of them); odometry: {doc['odometry']['from_file']} frames from odometry.jsonl, "
        f"{doc['odometry']['derived']} derived; {len(seeds)} odometry seed(s) ({', '.join(map(str, seeds))}): "
        "± is the standard deviation over seeds. Per-day ATE: the spread over days of the seed-mean ATE of each day. "
        f"Landmark prior σ = {100 * doc['smoother']['landmark_sigma_m']:g} cm, pixel σ = "
        f"{doc['smoother']['pixel_sigma']:g} px, Huber {doc['smoother']['huber_px']:g} px, threshold "
        f"{doc['smoother']['threshold']:g}.",
        "",
        f"Front-end: {fe['observations']} PnP-inlier observations, of which {fe['departed']} "
        f"({_pct(fe['departed'], fe['observations'])}) on landmarks whose object had left by the frame's time "
        f"(ground truth); front-end PnP alone: ATE {_cm(fe['pnp_ate_m'], '.3f')} cm. The bound's ATE improvement "
        f"(all − truth): online {_cm(b.get('ate_online_m'), '+.3f')} cm, smoothed {_cm(b.get('ate_final_m'), '+.3f')} cm; "
        "a share is given only where that improvement is positive.",
    ]
    return "\n".join(lines + notes) + "\n"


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
    from presist.reloc.slam.trajectory import ate, day_of, frame_errors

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
        "frontend": {"observations": n_obs, "departed": n_dep, "pnp_ate_m": ate(pnp_err),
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
