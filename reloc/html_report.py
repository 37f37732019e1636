"""``report.html``: the whole report in one self-contained file (images base64-embedded, no server).

Written by ``presist report`` beside report.json / report.md. Sections: the summary table, inlier
ratio and iterations per day since mapping, the report's plots, map quality (map.json: registration,
points, alignment to ground truth), survival heat-maps of a few map images per map (``--map``), the
per-query correspondence drawings of ``presist localize --viz`` (found beside each results file, in
``<results>.viz/``), and every query line in a collapsible table.

A small inline script writes, once the page has loaded, each image's ``naturalWidth`` into
``<pre id="image-check">`` as JSON: a browser that failed to decode an embedded image says so there
(the headless-Chromium test reads it with ``--dump-dom``).
"""
from __future__ import annotations

import base64
import html
import os
import time
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from presist.persistence.atomic import atomic_write_text

if TYPE_CHECKING:
    from presist.mapping.persistent_map import PersistentMap

CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto; max-width: 1500px;
       padding: 0 1em; color: #222; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 2em; border-bottom: 1px solid #ccc; }
h3 { font-size: 1.05em; }
table { border-collapse: collapse; margin: 0.5em 0 1em; font-size: 0.92em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }
th { background: #eee; } td:first-child, th:first-child { text-align: left; }
figure { display: inline-block; margin: 0.4em 0.8em 0.8em 0; vertical-align: top; }
figcaption { font-size: 0.85em; color: #444; max-width: 720px; }
img { max-width: 100%; border: 1px solid #ddd; }
.note { color: #555; font-size: 0.9em; max-width: 1000px; }
table.map-quality td { text-align: left; }
#image-check { display: none; }
"""

# After load: naturalWidth of every image (0 = not decoded) into #image-check, for browser tests.
CHECK_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var out = imgs.map(function (im) { return {alt: im.alt, w: im.naturalWidth, h: im.naturalHeight,
                                             complete: im.complete}; });
  document.getElementById('image-check').textContent = JSON.stringify(out);
});
"""


def _e(v: Any) -> str:
    return html.escape(str(v), quote=True)


def img_tag(path: str | os.PathLike, alt: str) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{data}">'


def figure(path: str | os.PathLike, alt: str, caption: str) -> str:
    return f"<figure>{img_tag(path, alt)}<figcaption>{caption}</figcaption></figure>"


def table(header: list[str], rows: list[list[Any]], cls: str = "") -> str:
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _f(v: Any, spec: str, unit: str = "", scale: float = 1.0) -> str:
    if v is None or isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        return "—"
    return format(v * scale, spec) + unit


def per_day_rows(rows: list[dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """Per method and query session (mean days since mapping): mean inlier % / mean iterations."""
    from .summary import series_vs_days

    ratio, iters = series_vs_days(rows, "inlier_ratio"), series_vs_days(rows, "iterations")
    days = sorted({round(float(d), 2) for x, _ in ratio.values() for d in x})
    header = ["method"] + [f"day {d:g}" for d in days]
    out = []
    for name in sorted(ratio):
        rx, ry = ratio[name]
        ix, iy = iters.get(name, (np.zeros(0), np.zeros(0)))
        cells = []
        for d in days:
            r = ry[np.isclose(np.round(rx, 2), d)]
            i = iy[np.isclose(np.round(ix, 2), d)]
            cells.append(f"{_f(r[0] if r.size else None, '.1f', '', 100.0)} / {_f(i[0] if i.size else None, '.0f')}")
        out.append([name] + cells)
    return header, out


def map_quality(pmap: PersistentMap) -> list[list[str]]:
    """Rows (quantity, value) from map.json: what the map is and how far it is from the truth."""
    m = pmap.meta
    c, al, tm = m.get("counts", {}), m.get("alignment", {}) or {}, m.get("timings", {})
    chk = m.get("sfm_check") or {}
    rows = [
        ["map", str(pmap.root)],
        ["dataset", (m.get("dataset") or {}).get("path", "—")],
        ["priors", ", ".join(f"{k} ({v})" for k, v in ((m.get("priors") or {}).get("sources") or {}).items()) or "none"],
        ["poses", str(m.get("poses", "—")) + (f" (SfM {chk['fallback_reason']})" if chk.get("fallback_reason") else "")],
        ["registered map images", f"{c.get('registered_images', '—')} / {c.get('map_images', '—')}"],
        ["3D points", f"{c.get('points', len(pmap))} ({c.get('points_with_prior', '—')} with a mask prior, "
                      f"{c.get('points_background', '—')} background)"],
        ["observations", str(c.get("observations", "—"))],
    ]
    if al.get("aligned"):
        rows += [
            ["camera centre error after Sim3 (median / max)",
             f"{_f(al.get('center_error_median'), '.3g')} / {_f(al.get('center_error_max'), '.3g')} "
             f"({_f(al.get('center_error_median_rel'), '.2f', ' %', 100.0)} of the {_f(al.get('gt_extent'), '.3g')} extent)"],
            ["rotation error (median / max)",
             f"{_f(al.get('rotation_error_median_deg'), '.3f', '°')} / {_f(al.get('rotation_error_max_deg'), '.3f', '°')}"],
            ["images in the alignment", str(al.get("num_images", "—"))],
        ]
    else:
        rows.append(["alignment to ground truth", f"none ({al.get('reason', 'not recorded')})"])
    if tm:
        rows.append(["S_T time", _f(tm.get("S_T_s"), ".3f", " s")])
        rows.append(["build time", _f(tm.get("total_s"), ".1f", " s")])
    return rows


def _heatmaps(pmap: PersistentMap, out_dir: Path, n: int, horizons: str) -> tuple[list[str], list[str]]:
    """Render heat-maps of n map images (dense too, when the masks are there); (figures html, notes)."""
    from .show import ShowError, heatmap_filename, map_dataset, parse_horizons, pick_images, render_heatmaps

    figs, notes = [], []
    hz = parse_horizons(horizons)
    try:
        ds = map_dataset(pmap)
    except ShowError as e:
        ds = None
        notes.append(f"{e}: heat-maps are drawn without the image and without --dense")
    name = Path(str(pmap.root)).name
    sub = out_dir / "heatmaps"
    sub.mkdir(parents=True, exist_ok=True)
    for image in pick_images(pmap, n):
        dense_ok = ds is not None and ds.mask_path(image) is not None
        for dense in (False, True) if dense_ok else (False,):
            f = render_heatmaps(pmap, image, hz, sub / f"{name}__{heatmap_filename(image, dense)}", ds, dense)
            notes += [f"{image}: {x}" for x in f.notes]
            what = ("each instance mask coloured by the median S(t) of the map points on it (grey: no instance, "
                    "or an instance without map points)" if dense else
                    f"each of the {len(f.image.point_ids)} map points this image observes, as a disc coloured by S(t)")
            figs.append(figure(f.path, f"heat-map {name} {image}{' dense' if dense else ''}",
                               f"<b>{_e(name)}</b>, {_e(image)}: {what}, at {_e(horizons)} after the map time."))
    return figs, notes


def write_html(
    out_dir: str | os.PathLike,
    rep: dict[str, Any],
    rows: list[dict[str, Any]],
    maps: list[str | os.PathLike] | None = None,
    viz_dirs: list[str | os.PathLike] | None = None,
    heatmaps: int = 2,
    horizons: str = "0.1h,1d,5d",
) -> Path:
    """Write ``out_dir/report.html``; every image it shows is embedded. Returns its path."""
    from presist.mapping.persistent_map import PersistentMap

    from .summary import COLUMNS, table_rows
    from .viz import read_drawings

    out = Path(out_dir)
    parts = [f"<h1>Relocalization report</h1><p class='note'>Generated {_e(time.strftime('%Y-%m-%d %H:%M:%S'))} "
             f"from {', '.join(_e(s) for s in rep.get('sources', []))}.</p>"]

    parts.append("<h2 id='summary'>Summary</h2>")
    parts.append(table(list(COLUMNS), table_rows(rep["methods"]), "summary"))
    parts.append("<p class='note'>Inl. % and Iter. are means over queries; t (ground-truth units) and R are "
                 "medians over the localized queries; query time is matching + pruning + RANSAC per query; "
                 "S_T time is the map's survival aggregation time.</p>")
    from .summary import LATENCY_COLUMNS, LATENCY_NOTE, latency_rows

    parts.append("<h3 id='latency'>Query latency</h3>")
    parts.append(table(list(LATENCY_COLUMNS), latency_rows(rep["methods"]), "latency"))
    parts.append(f"<p class='note'>{_e(LATENCY_NOTE)}</p>")
    header, day_rows = per_day_rows(rows)
    if day_rows:
        parts.append("<h3>Per day since mapping (inlier % / mean iterations)</h3>")
        parts.append(table(header, day_rows, "per-day"))
    plots = rep.get("plots", {})
    if plots:
        parts.append("<h2 id='plots'>Plots</h2>")
        for key, fname in plots.items():
            parts.append(figure(out / fname, key, f"{_e(key)} per query session, one line per method"))

    notes: list[str] = []
    if maps:
        parts.append("<h2 id='maps'>Maps</h2>")
        heat: list[str] = []
        for m in maps:
            pmap = m if isinstance(m, PersistentMap) else PersistentMap.load(m)
            parts.append(f"<h3>{_e(Path(str(pmap.root)).name)}</h3>")
            parts.append(table(["map quality", ""], map_quality(pmap), "map-quality"))
            if heatmaps > 0:
                figs, n = _heatmaps(pmap, out, heatmaps, horizons)
                heat += figs
                notes += n
        if heat:
            parts.append("<h2 id='heatmaps'>What the maps expect to be gone</h2>")
            parts.append("<p class='note'>S(t) = P(map point still there at t), the persistence filter's "
                         "posterior (prior from the map's survival priors, updated by the map's own observations), "
                         "viridis: dark = probably gone, yellow = probably there. Points with S(t) &lt; 0.25 are "
                         "pruned at query time.</p>")
            parts += heat

    drawings = [d for v in (viz_dirs or []) for d in read_drawings(v)]
    if drawings:
        parts.append("<h2 id='queries'>Per-query correspondences</h2>")
        parts.append("<p class='note'>Every 2D–3D match at its query keypoint: pruned by survival (sky-blue ×), "
                     "RANSAC outlier (vermillion), inlier (green); lines join each keypoint to its map point "
                     "reprojected by the estimated pose.</p>")
        by_method: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for d in drawings:
            by_method[str(d.get("method"))].append(d)
        for method, ds_ in by_method.items():
            parts.append(f"<h3>{_e(method)}</h3>")
            for d in sorted(ds_, key=lambda d: (d.get("kind") != "worst", d.get("rank", 0))):
                cap = (f"{_e(d.get('kind'))} {_e(d.get('rank'))}: {_e(d.get('image'))}, "
                       f"{d.get('pruned', 0)} pruned, {d.get('outliers', 0)} outliers, {d.get('inliers', 0)} inliers")
                parts.append(figure(d["path"], f"{method} {d.get('kind')} {d.get('rank')} {d.get('image')}", cap))

    pq = [[r.get("method"), r.get("image"), _f(r.get("days_since_map"), ".2f"), "yes" if r.get("success") else "no",
           r.get("n_matches", "—"), r.get("n_kept", "—"), _f(r.get("inlier_ratio"), ".1f", "", 100.0),
           _f(r.get("iterations"), ".0f"), _f(r.get("t_err"), ".3f"), _f(r.get("r_err_deg"), ".2f", "°")]
          for r in rep.get("per_query", [])]
    parts.append(f"<h2 id='per-query'>Every query</h2><details><summary>{len(pq)} query lines</summary>")
    parts.append(table(["method", "image", "day", "localized", "matches", "kept", "inl. %", "iter.", "t err", "R err"],
                       pq, "per-query"))
    parts.append("</details>")
    if notes:
        parts.append("<h2>Notes</h2><ul>" + "".join(f"<li>{_e(n)}</li>" for n in notes) + "</ul>")
    parts.append("<pre id='image-check'></pre>")
    doc = ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>presist report</title>"
           f"<style>{CSS}</style></head><body>{''.join(parts)}<script>{CHECK_SCRIPT}</script></body></html>\n")
    path = out / "report.html"
    atomic_write_text(path, doc)
    return path
