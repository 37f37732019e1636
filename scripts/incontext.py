"""In-context baselines vs zero-shot priors on a render-free store history (the paper's PKLot figure).

    presist synth /tmp/tracks40 --tracks-only --days 40 --seed 1
    python scripts/incontext.py /tmp/tracks40 --out /tmp/incontext

Training: the first N days of the history (N = 0.5 .. 35). Each object first seen in them gives
one interval-censored remaining life from its first sighting (last seen present / first seen
gone within the N days; still there at day N: censored). Exponential and log-normal laws, single
and K-component mixtures (EM, persistence.incontext), fitted per label (the class a detector
reports; ``--group context`` uses the true context instead), with one pooled fit for labels
with fewer than ``--min-obs`` objects.

Evaluation: objects first seen from day ``--eval-from`` on (after every training window), one
query each at its first sighting (``--sampling first``; ``track`` spreads queries over all
sightings, balanced across objects, as ``presist eval``), ``--n-queries`` of them. **Every method
gets the same information**, as the paper ran it: the sighting and the looks of the next
``--obs-window`` (30 min; every 5 min on the virtual schedule: seen while the object is there,
not seen once it has gone), folded through the same persistence filter (``--p-miss`` /
``--p-false``, those of ``presist eval``) into each method's survival law
(``persistence.incontext.posterior_after_looks``): the in-context laws fitted on the first N days
(mixtures included, not only Weibulls) and the zero-shot priors alike -- constant (1 h / 1 day),
class table, PreSIST-Vis, oracle-context and oracle; the zero-shot rows are the horizontal lines.
Horizons start ``--gap`` after the window. ``oracle`` is the true remaining-life law at the
sighting, as ``presist priors oracle`` computes it (``mapping.priors.track_lives``): the
context's Weibull at the object's age, conditioned on a forced lifetime's bound (``min_life_s``)
and cut short by its parent (a display's items, ``parent_life: "min"``). ``vis``: the tracks-only
history has no images, so PreSIST-Vis's predictions come from a rendered store it was not trained
on (``--vis-priors`` of ``--vis-dataset``, e.g. the demo's store, seed 0), each query drawing the
prediction of a random mask of that store with the same label and context (same context only when
the pair is not there): what the model says about such an object in such a place, with its spread.
Labels from the look times (present up to the last look present, absent from the first look
gone; between, and after the last look, excluded). Writes incontext.json, incontext.md,
incontext_mae.png, incontext_brier.png.
"""
from __future__ import annotations

import argparse
import io
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from presist.mapping.synth.tracks_only import read_tracks_only  # noqa: E402
from presist.persistence.atomic import atomic_write_bytes, atomic_write_text  # noqa: E402
from presist.persistence.evaluation import (  # noqa: E402
    balanced_sample, bootstrap_sd, filter_predictions, log_horizons, presence_labels, score)
from presist.persistence.incontext import fit_mixture, posterior_after_looks  # noqa: E402
from presist.persistence.prior_sources import load_class_table, residual_quantile, residual_quantiles  # noqa: E402
from presist.persistence.weibull import survival, weibull_from_quantiles  # noqa: E402

DAY, HOUR, MINUTE = 86400.0, 3600.0, 60.0
PLOT_LABELS = {"mae": "MAE of P(present)", "brier": "Brier score", "bacc": "balanced accuracy at 0.5"}
MODELS = (("exp", "exponential", 1), ("exp-mix", "exponential", None),
          ("lognormal", "lognormal", 1), ("lognormal-mix", "lognormal", None))


def _arrays(rows: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    def num(key: str) -> np.ndarray:
        return np.array([np.nan if r.get(key) is None else float(r[key]) for r in rows])

    return {
        "track": np.array([r["track"] for r in rows]), "label": np.array([r["label"] for r in rows]),
        "context": np.array([r.get("context") or "(none)" for r in rows]),
        "first": num("first_seen"), "last": num("last_seen_present"), "gone": num("first_seen_absent"),
        "q25": num("true_q25"), "q75": num("true_q75"), "placed": num("placed"),
        "k": num("weibull_k"), "lam": num("weibull_lambda"),
    }


def training_intervals(a: dict[str, np.ndarray], looks: np.ndarray, n_days: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, lo, hi): objects first seen by day N, remaining life from that sighting, censored at N."""
    t_n = n_days * DAY
    rows = np.flatnonzero(a["first"] <= t_n)
    last_look = looks[looks <= t_n].max()
    t = a["first"][rows]
    lo = np.minimum(a["last"][rows], last_look) - t
    gone = a["gone"][rows]
    hi = np.where(np.isfinite(gone) & (gone <= t_n), gone - t, np.inf)
    return rows, lo, hi


def fit_groups(groups: np.ndarray, lo: np.ndarray, hi: np.ndarray, family: str, k: int, min_obs: int,
               max_iter: int = 500):
    """{group: model} for groups with >= min_obs objects, plus a pooled model under None."""
    models = {None: fit_mixture(lo, hi, family, k, n_iter=max_iter)}
    for g in np.unique(groups):
        m = groups == g
        if m.sum() >= min_obs:
            models[str(g)] = fit_mixture(lo[m], hi[m], family, k, n_iter=max_iter)
    return models


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("tracks", help="a `presist synth --tracks-only` folder (tracks.jsonl + tracks.json)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--days", type=float, nargs="+", default=[0.5, 1, 2, 3, 5, 7, 10, 14, 20, 28, 35],
                    help="training windows N (days)")
    ap.add_argument("--eval-from", type=float, default=35.0, help="queries are objects first seen from this day on")
    ap.add_argument("--n-queries", type=int, default=1000)
    ap.add_argument("--sampling", choices=("first", "track"), default="first")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--group", choices=("label", "context"), nargs="+", default=["label", "context"],
                    help="fit one law per label (what a detector reports) and/or per true context (default: both, one panel each)")
    ap.add_argument("--k", type=int, default=2, help="mixture components (default 2)")
    ap.add_argument("--plots", nargs="*", choices=tuple(PLOT_LABELS), default=list(PLOT_LABELS),
                    help="metrics to plot, one incontext_<metric>.png each (default: all)")
    ap.add_argument("--max-iter", type=int, default=500, help="EM iterations at most per fit (default 500)")
    ap.add_argument("--min-obs", type=int, default=20, help="groups with fewer objects use the pooled fit")
    ap.add_argument("--obs-window", type=float, default=30 * MINUTE, help="seconds of looks the in-context models get after the sighting")
    ap.add_argument("--gap", type=float, default=30 * MINUTE, help="seconds between that window and the first horizon")
    ap.add_argument("--horizons", type=int, default=20)
    ap.add_argument("--horizon-max", type=float, default=5 * DAY, help="seconds (default 5 days)")
    ap.add_argument("--constant", type=float, nargs=2, default=[3600.0, 86400.0], metavar=("Q25", "Q75"),
                    help="the constant prior in seconds (default: 1 h / 1 day, as in docs/evaluation.md's presist eval table)")
    ap.add_argument("--p-miss", type=float, default=0.2, help="the looks' miss rate in the filter (presist eval's 0.2)")
    ap.add_argument("--p-false", type=float, default=0.05, help="the looks' false-alarm rate (presist eval's 0.05)")
    ap.add_argument("--vis-priors", metavar="PRIORS_JSONL",
                    help="PreSIST-Vis's priors.jsonl on a rendered store (presist priors vis DATASET --role all)")
    ap.add_argument("--vis-dataset", metavar="DATASET", help="that store (labels and contexts of its masks)")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT / "scripts"))
    import provenance

    run_meta = provenance.run_info(None if argv is None else [sys.argv[0], *argv])

    t_start = time.perf_counter()
    rows, meta = read_tracks_only(args.tracks)
    looks = np.array(meta["look_times_s"], np.float64)
    a = _arrays(rows)
    if max(args.days) > args.eval_from:
        ap.error(f"--days {max(args.days)} reaches into the evaluation (from day {args.eval_from})")
    t_end = float(looks.max())

    # --- queries: sightings from day eval_from on
    if args.sampling == "first":
        cand = np.flatnonzero(a["first"] >= args.eval_from * DAY)
        q_row, q_t = cand, a["first"][cand]
    else:
        q_row, q_t = [], []
        for i in np.flatnonzero(np.isfinite(a["last"]) & (a["last"] >= args.eval_from * DAY)):
            s = looks[(looks >= max(a["first"][i], args.eval_from * DAY)) & (looks <= a["last"][i])]
            q_row.append(np.full(len(s), i))
            q_t.append(s)
        q_row, q_t = np.concatenate(q_row), np.concatenate(q_t)
    pick = balanced_sample(a["track"][q_row], q_t, args.n_queries, args.seed)
    qi, t = q_row[pick], q_t[pick]
    h = log_horizons(args.obs_window + args.gap, args.horizon_max, args.horizons)
    y = presence_labels(t, a["last"][qi], a["gone"][qi], h, t_end)
    # the looks every method gets: those of the window after the sighting, seen while the object is there
    in_win = [looks[(looks > ti) & (looks <= ti + args.obs_window)] - ti for ti in t]
    m_looks = max((len(w) for w in in_win), default=0)
    tau = np.full((len(qi), m_looks), np.nan)
    for j, w in enumerate(in_win):
        tau[j, : len(w)] = w
    valid = np.isfinite(tau)
    seen = valid & (np.nan_to_num(tau) + t[:, None] <= a["last"][qi][:, None])
    seen_gone = (valid & ~seen).any(axis=1)
    looks_arg = {"tau": tau, "valid": valid, "seen": seen, "pm": args.p_miss, "pf": args.p_false}

    # --- zero-shot priors: the remaining life from the sighting, as a priors file gives it
    table = load_class_table()
    const = tuple(args.constant)
    res = oracle_quantiles(a, rows, qi, t)
    zero = {
        "constant": (np.full(len(qi), const[0]), np.full(len(qi), const[1])),
        "table": tuple(np.array(v) for v in zip(*[table.lookup(lab)[:2] for lab in a["label"][qi]])),
    }
    if args.vis_priors:
        if not args.vis_dataset:
            ap.error("--vis-priors needs --vis-dataset (the store those priors were predicted on)")
        zero["vis"] = vis_quantiles(args.vis_priors, args.vis_dataset, a["label"][qi], a["context"][qi], args.seed)
    zero["oracle-context"] = (a["q25"][qi], a["q75"][qi])
    zero["oracle"] = (res[:, 0], res[:, 1])
    doc: dict[str, Any] = {
        "tracks": str(args.tracks), "meta": {k: v for k, v in meta.items() if k != "look_times_s"},
        "config": {k: v for k, v in vars(args).items()}, "horizons_s": h.tolist(),
        "queries": {"n": len(qi), "sampling": args.sampling, "seen_gone_in_window": int(seen_gone.sum()),
                    "looks_per_query": float(valid.sum(1).mean()),
                    "by_context": {c: int(n) for c, n in zip(*np.unique(a["context"][qi], return_counts=True))},
                    "known_pairs": int((y >= 0).sum())},
        "zero_shot": {}, "incontext": {}, "same_looks": True,
    }
    if "vis" in zero:
        from presist.mapping.dataset import load as load_dataset

        doc["vis_source"] = {"priors": str(args.vis_priors), "dataset": str(args.vis_dataset),
                             "name": load_dataset(args.vis_dataset).name, "matched": float(zero["vis"][2])}
        zero["vis"] = zero["vis"][:2]
    for name, (q25, q75) in zero.items():
        kk, ll = weibull_from_quantiles(np.asarray(q25, np.float64), np.asarray(q75, np.float64))
        p = with_looks(lambda x, kk=kk, ll=ll: survival(x, kk[:, None], ll[:, None]), h, looks_arg)
        s = score(p, y)
        sd = bootstrap_sd(p, y, 200, args.seed)
        doc["zero_shot"][name] = {"mae": s.mae, "bacc": s.bacc, "brier": s.brier, "mae_sd": sd[0], "bacc_sd": sd[1]}

    # --- in-context: fit on the first N days, predict the queries
    for group in args.group:
        doc["incontext"][group] = incontext_rows(a, looks, args, group, qi, h, looks_arg, y)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    doc["run"] = provenance.finish(run_meta)
    atomic_write_text(out / "incontext.json", json.dumps(doc, indent=1, default=float) + "\n")
    md = markdown(doc)
    atomic_write_text(out / "incontext.md", md)
    for key in args.plots:
        plot(doc, key, PLOT_LABELS[key], out / f"incontext_{key}.png")
    print(md)
    print(f"incontext: {len(qi)} queries, {len(args.days)} training windows × {len(MODELS)} models × "
          f"{len(args.group)} groupings → {out} ({time.perf_counter() - t_start:.0f} s)")
    return 0


def with_looks(surv, h: np.ndarray, lk: dict[str, Any]) -> np.ndarray:
    """(n, H) P(present at each horizon) of a survival law ``surv(tau (n, m)) -> S`` given the
    sighting and the window's looks, through the persistence filter (every method alike)."""
    tau = np.nan_to_num(lk["tau"], nan=0.0)
    n = tau.shape[0]
    s_looks = surv(tau) if tau.shape[1] else np.zeros((n, 0))
    s_h = surv(np.broadcast_to(h[None, :], (n, len(h))))
    return posterior_after_looks(s_looks, s_h, lk["seen"], lk["valid"], lk["pm"], lk["pf"])


def oracle_quantiles(a: dict[str, np.ndarray], rows: list[dict[str, Any]], qi: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(n, 2) true remaining-life (q25, q75) at each query's sighting, as ``presist priors oracle``:
    the Weibull at the object's age, and the general case (a forced lifetime's bound, a parent
    that ends it: ``mapping.priors.track_lives``) by bisection; never-leaving objects keep their
    true_q25 / true_q75."""
    from types import SimpleNamespace

    from presist.mapping.dataset import Track
    from presist.mapping.priors import track_lives

    base = ("track", "label", "context", "first_seen", "last_seen_present", "first_seen_absent", "true_q25", "true_q75")
    tracks = {r["track"]: Track(**{k: r.get(k) for k in base}, extra={k: v for k, v in r.items() if k not in base})
              for r in rows}
    lives = track_lives(SimpleNamespace(tracks=tracks))
    age = t - a["placed"][qi]
    res = residual_quantile(np.array([0.25, 0.75])[None, :], age[:, None], a["k"][qi][:, None], a["lam"][qi][:, None])
    static = ~np.isfinite(a["k"][qi])
    res[static] = np.stack([a["q25"][qi], a["q75"][qi]], axis=1)[static]
    for j, i in enumerate(qi):
        life = lives.get(str(a["track"][i]))
        if life is not None and life.k is not None and (life.min_life is not None or life.parent is not None):
            res[j] = residual_quantiles(np.array([0.25, 0.75]), float(t[j]), life)
    return res


def vis_quantiles(priors: str, dataset: str, labels: np.ndarray, contexts: np.ndarray,
                  seed: int) -> tuple[np.ndarray, np.ndarray, float]:
    """PreSIST-Vis's (q25, q75) per query: a random mask's prediction on the rendered store with
    the query's label and context (else its context); returns (q25, q75, share matched on both)."""
    from presist.mapping.dataset import load
    from presist.persistence.priors_file import read_priors

    ds = load(dataset)
    pool: dict[tuple[str, str], list[tuple[float, float]]] = {}
    by_ctx: dict[str, list[tuple[float, float]]] = {}
    for r in read_priors(priors):
        inst = ds.instances(r.image).get(int(r.mask_id))
        tr = ds.tracks.get(inst.track) if inst is not None and inst.track else None
        if tr is None:
            continue
        ctx = tr.context or "(none)"
        pool.setdefault((tr.label, ctx), []).append((r.q25, r.q75))
        by_ctx.setdefault(ctx, []).append((r.q25, r.q75))
    rng = np.random.default_rng(seed)
    out = np.zeros((len(labels), 2))
    matched = 0
    for j, (lab, ctx) in enumerate(zip(labels, contexts)):
        cand = pool.get((str(lab), str(ctx)))
        if cand:
            matched += 1
        else:
            cand = by_ctx.get(str(ctx))
        if not cand:
            raise SystemExit(f"incontext: no PreSIST-Vis prediction for context {ctx!r} in {priors}; "
                             "use a store with that context (presist priors vis DATASET --role all)")
        out[j] = cand[int(rng.integers(len(cand)))]
    return out[:, 0], out[:, 1], matched / max(len(labels), 1)


def incontext_rows(a, looks, args, group, qi, h, lk, y) -> dict[str, list[dict[str, Any]]]:
    """Per model, one row per training window N: fit per ``group``, predict the queries through
    the same looks as the zero-shot rows, score."""
    groups_all = a[group]
    res: dict[str, list[dict[str, Any]]] = {}
    for label, family, k in MODELS:
        k = args.k if k is None else k
        per_n = []
        for n_days in args.days:
            t0 = time.perf_counter()
            rows_n, lo, hi = training_intervals(a, looks, n_days)
            models = fit_groups(groups_all[rows_n], lo, hi, family, k, args.min_obs, args.max_iter)
            fit_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            p = np.zeros((len(qi), len(h)))
            g = groups_all[qi]
            for key in set(g.tolist()):
                m = g == key
                model = models.get(key, models[None])
                sub = {kk: (v[m] if isinstance(v, np.ndarray) else v) for kk, v in lk.items()}
                p[m] = with_looks(model.survival, h, sub)
            pred_s = (time.perf_counter() - t0) / len(qi)
            s = score(p, y)
            sd = bootstrap_sd(p, y, 200, args.seed)
            per_n.append({"days": n_days, "mae": s.mae, "bacc": s.bacc, "brier": s.brier, "mae_sd": sd[0],
                          "bacc_sd": sd[1], "n_train": int(len(lo)), "censored": int(np.isinf(hi).sum()),
                          "groups_fitted": len(models) - 1, "fit_s": fit_s, "predict_s_per_query": pred_s})
            print(f"{label:14s} N={n_days:5.1f} d: MAE {s.mae:.3f}  B-Acc {s.bacc:.3f}  Brier {s.brier:.4f}  "
                  f"({len(lo)} objects, {len(models) - 1} {group}s fitted, {fit_s:.1f} s)", flush=True)
        res[f"{label}" + (f" (K={k})" if k > 1 else "")] = per_n
    return res


def markdown(doc: dict[str, Any]) -> str:
    first_group = next(iter(doc["incontext"].values()))
    days = [r["days"] for r in next(iter(first_group.values()))]
    q = doc["queries"]
    lines = [f"{q['n']} queries (objects first seen from day {doc['config']['eval_from']:g}, {q['sampling']} sighting; "
             f"{q['seen_gone_in_window']} gone within the in-context window), "
             f"{len(doc['horizons_s'])} horizons {doc['horizons_s'][0] / 3600:.1f} h .. {doc['horizons_s'][-1] / DAY:.1f} days, "
             f"{q['known_pairs']} known pairs. "
             + (f"Every row gets the sighting and the same looks of the window ({q['looks_per_query']:.1f} per query) "
                f"through the persistence filter (P_M {doc['config']['p_miss']:g}, P_F {doc['config']['p_false']:g})."
                if doc.get("same_looks") else "Zero-shot rows get the sighting only; `oracle + looks` gets the "
                "in-context window too.")
             + (f" `vis`: PreSIST-Vis's predictions on {doc['vis_source'].get('name', doc['vis_source']['dataset'])} "
                "(a store it was not trained on), drawn "
                f"per query from masks of the same label and context ({100 * doc['vis_source']['matched']:.0f} % "
                "matched on both, the rest on the context)." if doc.get("vis_source") else ""), ""]
    for key, name in (("mae", "MAE ↓"), ("bacc", "B-Acc ↑"), ("brier", "Brier ↓")):
        lines += [f"{name} by training days N:", "", "| model | " + " | ".join(f"{d:g}" for d in days) + " |",
                  "|---|" + "---|" * len(days)]
        for group, models in doc["incontext"].items():
            for model, per in models.items():
                lines.append(f"| {model}, per {group} | " + " | ".join(f"{r[key]:.3f}" for r in per) + " |")
        for model, r in _lines(doc):
            suffix = "" if model == "oracle + looks" else " (zero-shot)"
            lines.append(f"| {model}{suffix} | " + " | ".join([f"{r[key]:.3f}"] * len(days)) + " |")
        lines.append("")
    return "\n".join(lines)


def _lines(doc: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """The horizontal lines: the zero-shot rows (and, in runs before every row got the looks, the oracle with them)."""
    out = list(doc["zero_shot"].items())
    if "oracle_with_looks" in doc:
        out.append(("oracle + looks", doc["oracle_with_looks"]))
    return out


def plot(doc: dict[str, Any], key: str, ylabel: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(doc["incontext"])
    fig, axes = plt.subplots(1, len(groups), figsize=(5.2 * len(groups), 4.0), sharey=True, squeeze=False)
    lines = _lines(doc)
    styles = ["--", ":", (0, (3, 1, 1, 1)), "-.", (0, (5, 1)), (0, (1, 1))]
    colors = ["k", "k", "tab:purple", "0.45", "k", "tab:red"]
    for ax, group in zip(axes[0], groups):
        for model, per in doc["incontext"][group].items():
            ax.errorbar([r["days"] for r in per], [r[key] for r in per],
                        yerr=[r.get(f"{key}_sd", 0.0) or 0.0 for r in per], marker="o", ms=3, capsize=2, label=model)
        for (model, r), ls, c in zip(lines, styles, colors):
            ax.axhline(r[key], color=c, ls=ls, lw=1, label=model if model == "oracle + looks" else f"{model} (zero-shot)")
        ax.set_xscale("log")
        ax.set_xlabel("in-context training days N")
        ax.set_title(f"in-context fitted per {group}", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel(ylabel)
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


if __name__ == "__main__":
    sys.exit(main())
