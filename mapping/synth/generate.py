"""`presist synth OUT`: a synthetic multi-day grocery store whose products turn over.

The headline experiment of presist is long-term relocalization in a store whose stock
changes between visits; this stage generates such a store, deterministically per seed,
in the presist dataset format (see :mod:`mapping.dataset`).

Sessions (``time`` is seconds since the mapping session start, day 0 at 10:00):

* ``day0_map`` (role ``map``, 100 images): a smooth walk down every aisle and back, looking
  at one shelf face per pass at 35 degrees from the aisle direction; between passes an
  elliptic loop through the front area (turning the view by 180 degrees towards the
  middle of the store while translating, so COLMAP keeps parallax) or an orbit around
  the back endcap into the next aisle. Frames are spaced evenly in distance + 2 m per
  radian turned (about 0.45 m or 13 degrees apart), so consecutive views overlap far
  more than 60 %; one image every 2.5 s at 1.55 m height, pitched down 8 degrees, with
  centimetre / half-degree jitter.
* ``day{d}_am`` / ``day{d}_pm`` (role ``query``) for d = 1..5 at 09:00 and 17:00 of day d:
  8 images each at random points along the same walk, with different height
  (1.25-1.75 m), heading (+-10 deg), pitch, roll and position noise.

``tiny`` is a one-aisle store (2 shelf units per side) walked down and back without the
turns, with 8 map images and two query sessions (day 1 am, day 3 pm) of 3 images at
320x240, for tests.

Scene (:mod:`mapping.synth.scene`): gondola shelving with price-tagged boards, endcaps,
aisle signs, wall posters, murals and price boards, tiled floor, lit ceiling; products
are boxes and cylinders textured with patches of the photos bundled in scikit-image plus
printed brand names, weights and barcode stripes (:mod:`mapping.synth.textures`). A
planogram deals every catalogue item (20 per product kind) to blocks of 1-2 facings, so
each item has several copies in the store (about 3 on average) besides restocked and
moved ones. Printed surfaces never share a photo patch and tiled surfaces are low
contrast, so the only repeated appearance is the one a store really has (copies of a
product, identical carts). Rendering (:mod:`mapping.synth.render`) casts one ray per
pixel centre with open3d's RaycastingScene; masks are the hit object. Per session the
camera has its own exposure, white balance, blur and noise.

Change over time (:mod:`mapping.synth.events`): fixtures (shelf units, aisle signs,
price signs) never leave; every other object is a placement with a lifetime drawn from
the Weibull of its context (shelf_stock: days, display: weeks, promo: hours, parked
carts: hours, carts/baskets and their contents: minutes, shoppers and items in their
hands: minutes). Emptied slots are restocked, often with the same catalogue item, and
some products are moved to other slots, so stale map points make wrong 2D-3D matches.
"cereal box" is shelf stock (q25 ~1.4 days) and cart content (q25 ~6.5 min).

Ground truth: every image has ``cam_from_world`` (OpenCV axes), one PINHOLE camera, and a
uint16 instance mask whose ids (1..n per image, in order of track id) list label and
track; floor, walls and ceiling are 0. ``tracks.jsonl`` has one line per object present
at one image time or more:

* ``first_seen`` / ``last_seen_present``: first / last image time at which the object is
  in the store (visible or not); ``first_seen_absent``: first image time after it left
  (null if it never left before the last image);
* ``true_q25`` / ``true_q75``: the quantiles of its context's Weibull (S(q25) = 0.75);
  fixtures 1 and 10 years;
* extras: ``kind``, ``slot``, ``appearance`` (catalogue item), ``placed`` / ``removed``
  (true times, ``placed`` may precede the dataset; ``removed`` null = never),
  ``lifetime_s``, ``weibull_k`` / ``weibull_lambda``, ``parent`` (track of the cart,
  basket, shopper or display it is in), ``parent_life`` (``"shared"``: carried, it leaves with
  its parent; ``"min"``: its own life, cut short when the parent leaves; null without a parent),
  ``moved_from`` (track it was moved from), ``forced`` (drawn conditionally on being seen by the
  mapping walk), ``min_life_s`` (that condition: the lifetime was drawn given it exceeds this; null
  when not forced), ``position``.
"""
from __future__ import annotations

import math
import os
import shutil
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from presist.mapping.dataset import Camera, ImageRecord, Instance, Track, write_dataset, write_mask
from presist.persistence.atomic import atomic_write_bytes
from .events import CONTEXTS, DAY, HOUR, EventConfig, World, simulate
from .render import Look, Renderer, cast, make_scene
from .scene import LayoutConfig, Store, mapping_keys, pose_matrix, sample_path


@dataclass(frozen=True)
class Preset:
    name: str
    layout: LayoutConfig
    width: int
    height: int
    focal: float
    n_map: int
    query_sessions: tuple[tuple[int, str], ...]
    n_query: int
    map_dt: float = 2.5
    query_dt: float = 25.0
    map_height: float = 1.55
    map_pitch: float = -8.0
    yaw_off: float = 35.0
    turns: bool = True  # walk the turns between aisle passes (False: passes only)
    events: EventConfig = field(default_factory=EventConfig)
    # Long-horizon stores (long preset): a mapping walk every day (session day{d}_map at 10:00 of day
    # d, d = 0 .. days-1) and the query sessions ``day_sessions`` on every one of those days.
    daily_walks: bool = False
    days: int | None = None
    day_sessions: tuple[str, ...] = ()


PRESETS: dict[str, Preset] = {
    "default": Preset(
        "default", LayoutConfig(back_area=2.0), 640, 480, 500.0, n_map=100,
        query_sessions=tuple((d, s) for d in range(1, 6) for s in ("am", "pm")), n_query=8,
    ),
    "tiny": Preset(
        "tiny",
        LayoutConfig(n_aisles=1, n_segments=2, back_area=1.2, front_area=2.2, n_displays=1, n_corral=2, catalogue_per_label=3),
        320, 240, 250.0, n_map=8, query_sessions=((1, "am"), (3, "pm")), n_query=3, turns=False,
        events=EventConfig(n_carts=0.5, n_baskets=0.3, n_shoppers=0.5, force_carts=1, force_baskets=1, force_shoppers=1),
    ),
    # The default store mapped during opening hours: 4x the carts, baskets and shoppers (a third
    # of each forced into the mapping walk's view) and restocking carts,
    # and a real store's texture budget (plain floor, walls and ceiling; see LayoutConfig).
    "busy": Preset(
        "busy", LayoutConfig(back_area=2.0, plain_structure=True), 640, 480, 500.0, n_map=100,
        query_sessions=tuple((d, s) for d in range(1, 6) for s in ("am", "pm")), n_query=8,
        events=EventConfig(n_carts=8.0, n_baskets=4.0, n_shoppers=8.0, force_carts=6, force_baskets=3,
                           force_shoppers=6, n_restock=2.0, force_restock=2),
    ),
    # A month of one smaller store (two 2.8 m aisles, four categories, two display spots): a mapping
    # walk at 10:00 every day (both aisles down and back, no turns, 20 images with odometry) and
    # query sessions at 13:00, 17:00 and 20:00 of every day (4 images each), with the long-horizon
    # events of mapping/synth/events.py: nightly restock, category resets, seasonal displays (the
    # display context, weeks), relocated signs. Sized so that scripts/bench_maintenance.py (a fresh
    # map per day among its strategies) runs in 1-2 h on 2 cores: docs/maintenance.md.
    "long": Preset(
        "long", LayoutConfig(n_aisles=2, n_segments=2, back_area=1.5, front_area=2.2, n_displays=2, n_corral=2),
        480, 360, 375.0, n_map=20, query_sessions=(), n_query=4, turns=False,
        events=EventConfig(restock_nightly_h=-4.0, reset_weeks=(4.0, 12.0), fixture_move_days=90.0),
        daily_walks=True, days=30, day_sessions=("noon", "pm", "eve"),
    ),
    # The long preset's events and schedule on the tiny store (8 map images a day, one query session
    # of 3 images at 17:00), 3 days: for tests and a quick look.
    "long-tiny": Preset(
        "long-tiny",
        LayoutConfig(n_aisles=1, n_segments=2, back_area=1.2, front_area=2.2, n_displays=1, n_corral=2, catalogue_per_label=3),
        320, 240, 250.0, n_map=8, query_sessions=(), n_query=3, turns=False,
        events=EventConfig(n_carts=0.5, n_baskets=0.3, n_shoppers=0.5, force_carts=1, force_baskets=1, force_shoppers=1,
                           restock_nightly_h=-4.0, reset_weeks=(4.0, 12.0), fixture_move_days=90.0),
        daily_walks=True, days=3, day_sessions=("pm",),
    ),
}
SESSION_CLOCK = {"am": 9.0, "pm": 17.0, "noon": 13.0, "eve": 20.0}  # o'clock; the mapping session starts at 10:00 on day 0
DEFAULT_DAYS = 30  # the long preset's month


@dataclass
class Shot:
    name: str
    session: str
    time: float
    role: str
    pose: np.ndarray  # 3x4 cam_from_world


@dataclass
class Plan:
    preset: Preset
    seed: int
    store: Store
    world: World
    shots: list[Shot]
    looks: dict[str, Look]
    K: np.ndarray


def _rngs(seed: int, n: int) -> list[np.random.Generator]:
    return [np.random.default_rng(s) for s in np.random.SeedSequence([int(seed), 0x5E57]).spawn(n)]


def intrinsics(p: Preset) -> np.ndarray:
    return np.array([[p.focal, 0, p.width / 2 - 0.5], [0, p.focal, p.height / 2 - 0.5], [0, 0, 1.0]])


def _map_shots(p: Preset, store: Store, rng: np.random.Generator) -> list[Shot]:
    path = sample_path(mapping_keys(store, p.yaw_off, p.turns), p.n_map, connect=p.turns)
    if p.daily_walks:
        return [s for d in range(int(p.days or DEFAULT_DAYS)) for s in _walk(p, path, d, rng)]
    shots = []
    for i, (x, y, yaw) in enumerate(path):
        c = np.array([x + rng.normal(0, 0.01), y + rng.normal(0, 0.01), p.map_height + rng.normal(0, 0.01)])
        pose = pose_matrix(c, math.radians(yaw + rng.normal(0, 0.5)), math.radians(p.map_pitch + rng.normal(0, 0.5)), math.radians(rng.normal(0, 0.3)))
        shots.append(Shot(f"day0_map/{i + 1:04d}.jpg", "day0_map", i * p.map_dt, "map", pose))
    return shots


def _walk(p: Preset, path: np.ndarray, day: int, rng: np.random.Generator) -> list[Shot]:
    """Day ``day``'s mapping walk at 10:00: the route of every day, driven a few centimetres off it
    (one offset and heading bias per walk) with the per-frame jitter of the default walk."""
    off = rng.normal(0, 0.04, 2)
    yaw_bias = rng.normal(0, 1.0)
    session = f"day{day}_map"
    shots = []
    for i, (x, y, yaw) in enumerate(path):
        c = np.array([x + off[0] + rng.normal(0, 0.01), y + off[1] + rng.normal(0, 0.01), p.map_height + rng.normal(0, 0.01)])
        pose = pose_matrix(c, math.radians(yaw + yaw_bias + rng.normal(0, 0.5)),
                           math.radians(p.map_pitch + rng.normal(0, 0.5)), math.radians(rng.normal(0, 0.3)))
        shots.append(Shot(f"{session}/{i + 1:04d}.jpg", session, day * DAY + i * p.map_dt, "map", pose))
    return shots


def with_days(p: Preset, days: int | None) -> Preset:
    """The preset over ``days`` days: daily walks and their query sessions on days 0 .. days-1 (long),
    or query sessions at 09:00 and 17:00 of days 1 .. days (the other presets; None: as defined)."""
    if days is None:
        return p
    if int(days) != days or days < 1:
        raise ValueError(f"days: need a whole number of days >= 1, got {days}")
    days = int(days)
    if p.daily_walks:
        return replace(p, days=days)
    return replace(p, query_sessions=tuple((d, s) for d in range(1, days + 1) for s in ("am", "pm")))


def _sessions(p: Preset) -> tuple[tuple[int, str], ...]:
    if p.daily_walks:
        return tuple((d, s) for d in range(int(p.days or DEFAULT_DAYS)) for s in p.day_sessions)
    return p.query_sessions


def _query_shots(p: Preset, store: Store, rng: np.random.Generator) -> list[Shot]:
    legs = mapping_keys(store, p.yaw_off, p.turns)
    dense = sample_path(legs, 400, connect=p.turns)
    static = make_scene([store.background] + [f.mesh for f in store.fixtures])
    shots = []
    for day, part in _sessions(p):
        session = f"day{day}_{part}"
        t0 = day * DAY + (SESSION_CLOCK[part] - 10.0) * HOUR
        for j in range(p.n_query):
            for _ in range(50):  # re-draw views that start inside or right in front of a fixture
                x, y, yaw = dense[int(rng.integers(0, len(dense)))]
                a = math.radians(yaw)
                c = np.array([
                    x + rng.normal(0, 0.25) * math.cos(a) - np.clip(rng.normal(0, 0.15), -0.3, 0.3) * math.sin(a),
                    y + rng.normal(0, 0.25) * math.sin(a) + np.clip(rng.normal(0, 0.15), -0.3, 0.3) * math.cos(a),
                    rng.uniform(1.25, 1.75),
                ])
                pose = pose_matrix(c, math.radians(yaw + rng.normal(0, 10.0)), math.radians(rng.uniform(-16.0, 2.0)), math.radians(rng.normal(0, 2.0)))
                R = pose[:, :3]
                probe = np.array([[0, 0, 1.0], [0.5, 0, 1], [-0.5, 0, 1], [0, 0.4, 1], [0, -0.4, 1], [0, 0, -1], [1, 0, 0], [-1, 0, 0]])
                probe /= np.linalg.norm(probe, axis=1, keepdims=True)
                th = cast(static, c, probe @ R)["t_hit"]
                inside = (0.2 < c[0] < store.size_x - 0.2) and (0.2 < c[1] < store.size_y - 0.2)
                if inside and th[:5].min() > 0.6 and th[5:].min() > 0.25:
                    break
            shots.append(Shot(f"{session}/{j + 1:04d}.jpg", session, t0 + j * p.query_dt, "query", pose))
    return shots


def _map_view(shots: list[Shot], K: np.ndarray, w: int, h: int):
    """point -> (first, last) map time at which it projects into the image (no occlusion test)."""
    maps = [s for s in shots if s.role == "map"]
    P = np.stack([s.pose for s in maps])
    times = np.array([s.time for s in maps])

    def view(x: np.ndarray) -> tuple[float, float] | None:
        pc = P[:, :, :3] @ x + P[:, :, 3]
        z = pc[:, 2]
        u = K[0, 0] * pc[:, 0] / np.maximum(z, 1e-6) + K[0, 2]
        v = K[1, 1] * pc[:, 1] / np.maximum(z, 1e-6) + K[1, 2]
        ok = (z > 0.5) & (z < 6.0) & (u > 0.05 * w) & (u < 0.95 * w) & (v > 0.05 * h) & (v < 0.95 * h)
        if not ok.any():
            return None
        return float(times[ok].min()), float(times[ok].max())

    return view


def plan(preset: str | Preset = "default", seed: int = 0, days: int | None = None) -> Plan:
    """Everything but the pixels: store, camera poses, world history and session looks.
    ``days``: see :func:`with_days` (None: the preset's own)."""
    p = with_days(PRESETS[preset] if isinstance(preset, str) else preset, days)
    r_tex, r_plan, r_path, r_query, r_events, r_look = _rngs(seed, 6)
    store = Store(p.layout, r_tex, r_plan)
    K = intrinsics(p)
    shots = _map_shots(p, store, r_path) + _query_shots(p, store, r_query)
    sessions = list(dict.fromkeys(s.session for s in shots))
    windows = [(min(s.time for s in shots if s.session == ss), max(s.time for s in shots if s.session == ss)) for ss in sessions]
    # Minute-scale objects are forced into the first mapping walk only (a later walk's view would
    # ask them to outlast days).
    first_walk = [s for s in shots if s.role != "map" or s.session == shots[0].session]
    world = simulate(store, [s.time for s in shots], windows, _map_view(first_walk, K, p.width, p.height), r_events, p.events)
    looks = {ss: Look.random(r_look) for ss in sessions}
    return Plan(p, seed, store, world, shots, looks, K)


def _tracks(pl: Plan) -> list[Track]:
    times = np.array(sorted({s.time for s in pl.shots}))
    out = []
    for p in pl.world.placements:
        if p.removed is None:
            present = times[times >= p.placed]
            after = np.zeros(0)
        else:
            present = times[(times >= p.placed) & (times < p.removed)]
            after = times[times >= p.removed]
        ctx = CONTEXTS[p.context]
        parent = pl.world.placements[p.parent].track if p.parent is not None else None
        moved = pl.world.placements[p.moved_from].track if p.moved_from is not None else None
        out.append(Track(
            track=p.track, label=p.label, context=p.context,
            first_seen=float(present.min()), last_seen_present=float(present.max()),
            first_seen_absent=float(after.min()) if len(after) else None,
            true_q25=ctx.q25, true_q75=ctx.q75,
            extra={
                "kind": p.kind, "slot": p.slot, "appearance": p.appearance,
                "placed": round(p.placed, 3), "removed": None if p.removed is None else round(p.removed, 3),
                "lifetime_s": None if p.removed is None else round(p.removed - p.placed, 3),
                "weibull_k": None if ctx.life is None else ctx.life.k,
                "weibull_lambda": None if ctx.life is None else ctx.life.lam,
                "parent": parent, "parent_life": p.parent_life, "moved_from": moved, "forced": p.forced,
                "min_life_s": None if p.min_life is None else round(p.min_life, 3),
                "position": [round(float(v), 4) for v in p.pos] if p.kind != "fixture" else None,
            },
        ))
    return out


def write_synth_odometry(root: Path, shots: list[Shot], seed: int) -> Path:
    """odometry.jsonl: the map poses with drift-free noise (mapping.odometry), from an rng of its own
    so that every other file keeps its bytes."""
    from presist.mapping.odometry import noisy_odometry, write_odometry

    maps = [s for s in shots if s.role == "map"]
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x0D0]))
    return write_odometry(root, noisy_odometry([s.name for s in maps], [s.pose for s in maps], rng))


def _prepare_out(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a directory; choose another OUT")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise FileExistsError(f"{out}: not empty; pass --force to replace it (or choose an empty/new OUT)")


def generate(out: str | os.PathLike, preset: str = "default", seed: int = 0, force: bool = False, progress: bool = False,
             days: int | None = None) -> Path:
    """Write the dataset into OUT (via OUT.tmp-*, renamed at the end); returns OUT. ``days``: see
    :func:`with_days` (None: the preset's own)."""
    if preset not in PRESETS:
        raise ValueError(f"preset: {preset!r} is not one of {', '.join(PRESETS)}")
    with_days(PRESETS[preset], days)  # a bad --days fails before anything is written
    out = Path(out)
    _prepare_out(out, force)
    out.parent.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    pl = plan(preset, seed, days)
    p = pl.preset
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f"{out.name}.tmp-"))
    try:
        renderer = Renderer(pl.world, pl.K, p.width, p.height)
        records = []
        from tqdm import tqdm

        shots = pl.shots
        noise_rngs = _rngs(seed + 1_000_003, len(shots))
        for i, s in enumerate(tqdm(shots, desc="synth", unit="img", disable=None if progress else True)):
            present = [q for q in pl.world.placements if q.present(s.time)]
            rgb, obj = renderer.render(s.pose, present, pl.looks[s.session], noise_rngs[i])
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
            if not ok:
                raise RuntimeError(f"JPEG encoding failed for {s.name}")
            atomic_write_bytes(tmp / "images" / s.name, buf.tobytes())
            vis = np.unique(obj[obj >= 0])
            lut = np.zeros(len(pl.world.placements) + 1, np.uint16)
            lut[vis + 1] = np.arange(1, len(vis) + 1, dtype=np.uint16)
            ids = lut[obj + 1]
            insts = [Instance(k + 1, pl.world.placements[j].label, pl.world.placements[j].track) for k, j in enumerate(vis)]
            write_mask(tmp, s.name, ids, insts)
            records.append(ImageRecord(s.name, s.session, s.time, "cam0", s.role, s.pose))
        cam = Camera("cam0", "PINHOLE", p.width, p.height, [p.focal, p.focal, float(pl.K[0, 2]), float(pl.K[1, 2])])
        tracks = _tracks(pl)
        meta = {
            "generator": "presist synth",
            "preset": p.name,
            "seed": int(seed),
            **({"days": int(p.days or DEFAULT_DAYS)} if p.daily_walks else {} if days is None else {"days": int(days)}),
            "world": "grocery store, z up, metres",
            "sessions": list(dict.fromkeys(s.session for s in shots)),
            "contexts": {
                c.name: {"q25": c.q25, "q75": c.q75, "weibull_k": None if c.life is None else c.life.k,
                         "weibull_lambda": None if c.life is None else c.life.lam, "description": c.description}
                for c in CONTEXTS.values()
            },
        }
        write_dataset(tmp, f"synth-store-{p.name}-seed{seed}", [cam], records, tracks, extra_meta=meta)
        write_synth_odometry(tmp, shots, seed)
        if out.exists():
            old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f"{out.name}.old-"))
            os.replace(out, old / out.name)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    generate.last_stats = {  # type: ignore[attr-defined]
        "images": len(pl.shots),
        "map_images": sum(s.role == "map" for s in pl.shots),
        "sessions": len({s.session for s in pl.shots}),
        "objects": len(pl.world.placements),
        "by_context": dict(sorted(Counter(t.context for t in tracks).items())),
        "seconds": time.perf_counter() - t_start,
    }
    return out
