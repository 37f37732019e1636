"""Per-query correspondence drawings by fate: pruned, RANSAC outlier, inlier.

``presist localize ... --viz N`` draws the N worst and N best queries of the run (by inlier
ratio; failed queries are the worst) into ``<results>.viz/`` (``results/none.jsonl`` →
``results/none.viz/``), with ``viz.json`` listing the drawings; ``presist report`` embeds them
in report.html.

The drawn queries are localized again with the run's configuration (per-query RANSAC seeds make
that the same computation as in the run, so the drawing shows what the run did; ``viz.json``
records both inlier counts so a mismatch is visible) — the run itself keeps nothing extra in
memory, and a resumed run can still be drawn.

On each drawing: every 2D–3D match at its query keypoint, by fate (marker shapes differ too, so
the fates read without colour): pruned by survival (sky-blue ×), RANSAC outlier (vermillion),
inlier (bluish green; Okabe–Ito colours). With a pose, a line joins each keypoint to its map
point reprojected by the estimated pose: long lines are the wrong matches, and on pruned
matches they show whether the map was right to drop them.
"""
from __future__ import annotations

import io
import json
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from presist.persistence.atomic import atomic_write_bytes, atomic_write_text

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset
    from presist.mapping.persistent_map import PersistentMap

    from .localize import LocalizeConfig, QueryResult

FATE_COLORS = {"pruned": "#56B4E9", "outlier": "#D55E00", "inlier": "#009E73"}
FATE_MARKERS = {"pruned": "x", "outlier": "o", "inlier": "o"}


@dataclass
class Fates:
    kp: np.ndarray  # (n, 2) OpenCV pixels of every match's query keypoint
    xyz: np.ndarray  # (n, 3) its map point (map frame)
    fate: np.ndarray  # (n,) "pruned" | "outlier" | "inlier"
    cam_from_world: np.ndarray | None
    n_inliers: int

    def count(self, fate: str) -> int:
        return int(np.sum(self.fate == fate))


def fates_of(result: QueryResult, xyz: np.ndarray) -> Fates:
    """The fate of every match of ``result`` (``xyz``: the map's points, ``PersistentMap.xyz``)."""
    (mq, mm), (kq, _) = result.matched, result.kept
    fate = np.full(len(mq), "pruned", dtype=object)
    # A query feature matches at most one map point: kept matches are found by their query index.
    pos = {int(q): i for i, q in enumerate(mq)}
    kept_rows = np.array([pos[int(q)] for q in kq], dtype=np.int64)
    inl = result.inlier_mask
    if len(kept_rows):
        fate[kept_rows] = np.where(inl[: len(kept_rows)] if inl.size else False, "inlier", "outlier")
    return Fates(np.asarray(result.keypoints)[mq][:, :2].reshape(-1, 2),
                 np.asarray(xyz, dtype=np.float64)[mm].reshape(-1, 3), fate.astype(str),
                 result.cam_from_map, result.n_inliers)


def draw_fates(image_bgr: np.ndarray | None, size: tuple[int, int], fates: Fates, K: np.ndarray,
               dist: np.ndarray | None, title: str, out_png: str | Path, dpi: int = 90) -> Path:
    """One PNG: the query image (grey, dimmed) with every match drawn by fate."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w, h = size
    if image_bgr is not None and image_bgr.shape[:2] == (h, w):
        g = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY).astype(np.float64) / 255.0
        bg = 0.3 + 0.5 * g
    else:
        bg = np.full((h, w), 0.6)
    fig_w, head = 6.4, 0.5  # inches: width, title band
    img_h = (fig_w - 0.1) * h / w
    fig = plt.figure(figsize=(fig_w, img_h + head + 0.05), dpi=dpi)
    ax = fig.add_axes((0.05 / fig_w, 0.05 / (img_h + head + 0.05), (fig_w - 0.1) / fig_w,
                       img_h / (img_h + head + 0.05)))
    extent = (-0.5, w - 0.5, h - 0.5, -0.5)
    ax.imshow(bg, cmap="gray", vmin=0, vmax=1, extent=extent)
    if fates.cam_from_world is not None and len(fates.xyz):
        P = np.asarray(fates.cam_from_world, dtype=np.float64)
        depth = fates.xyz @ P[2, :3] + P[2, 3]
        rvec = cv2.Rodrigues(P[:, :3])[0]
        proj = cv2.projectPoints(fates.xyz.reshape(-1, 1, 3), rvec, P[:, 3], K,
                                 None if dist is None else np.asarray(dist, float))[0].reshape(-1, 2)
        ok = (depth > 0) & np.all(np.isfinite(proj), axis=1)
        from matplotlib.collections import LineCollection

        # Outlier lines thin and faint (hundreds of them on a bad query), pruned ones on top.
        for fate, lw, alpha in (("outlier", 0.5, 0.45), ("inlier", 0.6, 0.8), ("pruned", 0.9, 0.95)):
            sel = ok & (fates.fate == fate)
            segs = np.stack([fates.kp[sel], proj[sel]], axis=1)
            ax.add_collection(LineCollection(segs, colors=FATE_COLORS[fate], linewidths=lw, alpha=alpha))
    for fate in ("pruned", "outlier", "inlier"):  # inliers on top
        sel = fates.fate == fate
        ax.scatter(fates.kp[sel, 0], fates.kp[sel, 1], s=10 if fate == "pruned" else 8, c=FATE_COLORS[fate],
                   marker=FATE_MARKERS[fate], linewidths=0.8 if fate == "pruned" else 0,
                   label=f"{fate} ({int(sel.sum())})")
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(loc="lower right", fontsize=7, framealpha=0.85, markerscale=1.5)
    fig.suptitle(title, fontsize=8.5, y=0.995, va="top")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    out_png = Path(out_png)
    atomic_write_bytes(out_png, buf.getvalue())
    return out_png


def viz_dir_for(results: str | os.PathLike) -> Path:
    """Where the drawings of a results file go: results/none.jsonl -> results/none.viz/."""
    return Path(results).with_suffix(".viz")


def _rank_key(row: dict[str, Any]) -> tuple[int, float]:
    """Ascending = worse first: failures before localized queries, then by inlier ratio."""
    r = row.get("inlier_ratio")
    ratio = float(r) if isinstance(r, (int, float)) and not isinstance(r, bool) else -1.0
    return (1 if row.get("success") else 0, ratio)


def select_extremes(rows: list[dict[str, Any]], n: int) -> list[tuple[str, int, dict[str, Any]]]:
    """[(kind, rank, row)]: the n worst (failures first, then the lowest inlier ratio) and n best."""
    order = sorted(rows, key=lambda r: (_rank_key(r), str(r["image"])))
    worst = order[:n]
    best = [r for r in reversed(order) if r not in worst][:n]
    return [("worst", i + 1, r) for i, r in enumerate(worst)] + [("best", i + 1, r) for i, r in enumerate(best)]


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name)


def _fmt(v: Any, spec: str, unit: str = "") -> str:
    return "—" if not isinstance(v, (int, float)) or isinstance(v, bool) else format(v, spec) + unit


def draw_extremes(
    map_dir: str | os.PathLike | PersistentMap,
    dataset: str | os.PathLike | Dataset,
    results: str | os.PathLike,
    conf: LocalizeConfig | dict[str, Any] | None,
    rows: list[dict[str, Any]],
    n: int,
    feature_cache: str | os.PathLike | None = None,
    log: Callable[[str], Any] = print,
) -> list[dict[str, Any]]:
    """Draw the n worst and n best of ``rows`` into ``viz_dir_for(results)``; returns viz.json's entries.

    A rerun with the same selection and configuration reuses the drawings (nothing is redrawn).
    """
    from presist.mapping.dataset import as_dataset
    from presist.mapping.persistent_map import as_map

    from .localize import LocalizeConfig, Localizer, query_intrinsics

    out = viz_dir_for(results)
    picks = select_extremes([r for r in rows if r.get("image")], int(n))
    if not picks:
        return []
    conf = LocalizeConfig.from_dict(conf)
    key = {"config_id": sorted({str(r.get("config_id")) for _, _, r in picks}),
           "picks": [[k, i, r["image"]] for k, i, r in picks]}
    index = out / "viz.json"
    if index.exists():
        try:
            old = json.loads(index.read_text())
            if old.get("key") == key and all((out / d["file"]).exists() for d in old.get("drawings", [])):
                log(f"viz: {len(old['drawings'])} drawings in {out} are up to date")
                return old["drawings"]
        except (json.JSONDecodeError, KeyError, TypeError):
            pass  # unreadable index: redraw
    pmap = as_map(map_dir)
    ds = as_dataset(dataset)
    loc = Localizer(pmap, conf, feature_cache)
    loc.prepare_quality(ds)  # ExMaps' score: the map images' times (without a live model's updates)
    out.mkdir(parents=True, exist_ok=True)
    drawings = []
    for kind, rank, row in picks:
        im = ds.image(row["image"])
        K, dist, size = query_intrinsics(pmap, ds, im)
        kp, desc = loc.features(ds, im.name)
        again = loc.localize_features(im, kp, desc, K, dist, size)
        f = fates_of(again, loc.xyz)
        day = row.get("days_since_map")
        title = (f"{kind} {rank}: {im.name} [{conf.method}], day {_fmt(day, '.2f')} since mapping\n"
                 f"{'localized' if row.get('success') else 'NOT localized'}, "
                 f"inliers {_fmt(row.get('inlier_ratio'), '.1%')} of kept, {_fmt(row.get('iterations'), '.0f')} it., "
                 f"t err {_fmt(row.get('t_err'), '.3f')}, R err {_fmt(row.get('r_err_deg'), '.2f', '°')}")
        try:
            img = ds.load_image(im.name)
        except Exception:
            img = None
        fname = f"{kind}{rank:02d}_{_safe(im.name)}.png"
        draw_fates(img, size, f, K, dist, title, out / fname)
        drawings.append({
            "file": fname, "kind": kind, "rank": rank, "image": im.name, "method": conf.method,
            "days_since_map": day, "success": bool(row.get("success")), "inlier_ratio": row.get("inlier_ratio"),
            "iterations": row.get("iterations"), "t_err": row.get("t_err"), "r_err_deg": row.get("r_err_deg"),
            "pruned": f.count("pruned"), "outliers": f.count("outlier"), "inliers": f.count("inlier"),
            "inliers_in_run": row.get("n_inliers"), "inliers_redrawn": again.n_inliers,
        })
    atomic_write_text(index, json.dumps({"key": key, "drawings": drawings}, indent=2) + "\n")
    differ = [d["image"] for d in drawings if d["inliers_in_run"] is not None and d["inliers_in_run"] != d["inliers_redrawn"]]
    log(f"viz: {len(drawings)} drawings (worst/best {n}) -> {out}"
        + (f"; {len(differ)} redrawn queries differ from the run's inlier count: {differ[:3]}" if differ else ""))
    return drawings


def read_drawings(viz_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """viz.json's entries with absolute ``path``; [] when there is no (readable) index."""
    viz_dir = Path(viz_dir)
    try:
        doc = json.loads((viz_dir / "viz.json").read_text())
    except (OSError, json.JSONDecodeError):
        return []
    out = []
    for d in doc.get("drawings", []) if isinstance(doc, dict) else []:
        if isinstance(d, dict) and isinstance(d.get("file"), str) and (viz_dir / d["file"]).is_file():
            out.append({**d, "path": viz_dir / d["file"]})
    return out
