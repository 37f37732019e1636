"""Lifetimes and turnover of the synthetic store: who is where, from when until when.

Every movable thing is a *placement*: one object at one place for one interval
``[placed, removed)``. Its lifetime ``removed - placed`` is drawn from the Weibull of its
*context* (not of its label), so the same label can live for minutes in one context and
for days in another (a cereal box in a shopping cart vs on the shelf).

Processes (times in seconds since the start of the mapping session, day 0 10:00):

* shelf stock: every shelf slot is a renewal process simulated from ``-25 days`` (long
  enough to forget the start); when an item leaves, the slot is restocked after an
  exponential delay, with the slot's planogram item (the same catalogue appearance) with
  probability ``p_same`` and otherwise another item of the same product kind. With probability ``p_move`` a
  leaving item is not sold but moved into another empty slot of the same kind (a new
  placement with ``moved_from``), so stale map points match the wrong place.
* promo: endcap positions and the positions on promotional displays are renewal
  processes too (hours); a display (weeks) takes its items with it when it leaves.
* parked: shopping carts in the bays near the entrance (hours).
* cart / shopper: carts and baskets left in the aisles, and shoppers, arrive as a Poisson
  process around each session (minutes), anywhere along a shelf face, never overlapping; the items in a cart or basket (context
  ``cart``) and in a shopper's hand (context ``hand``) leave with their carrier, and
  their contexts share the carrier's Weibull, so their lifetime follows their context.
  To make sure minute-scale objects enter the map, a few are forced into the mapping
  session where the mapping walk sees them; their lifetimes are drawn conditionally on
  outlasting that view (the only departure from the context distribution, documented in
  ``tracks.jsonl`` with ``"forced": true``).
* fixtures (shelf units, signs) never leave (by default; the long preset moves signs, below).

Long-horizon events (the ``long`` preset, a month of daily walks; each off by default, so the other
presets keep their bytes; the real-world reason and rate of each is in docs/synthetic-store.md):

* nightly restock (``restock_nightly_h``): an emptied shelf slot is refilled at the next night
  restock (06:00) instead of after an exponential delay: grocery shelves are filled by a night crew
  before opening, once a day.
* category resets (``reset_weeks``): every shelf face (one category) has its planogram reset every
  ``U(4, 12)`` weeks (its own period, a random phase): at a reset every item on the face is taken
  down and the face is restocked at once with the same items dealt to other slots (a permutation
  among the slots of the same product kind), each new placement ``moved_from`` the item's old one.
* relocated fixtures (``fixture_move_days``): the wall-mounted price boards and the hanging aisle
  signs are moved now and then (a Poisson process, mean interval in days, per fixture): along
  their wall / aisle by 0.5-1.5 m; the old placement ends and a new one (``moved_from``) begins.
"""
from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .scene import Slot, Store

MINUTE, HOUR, DAY, YEAR = 60.0, 3600.0, 86400.0, 365.0 * 86400.0


@dataclass(frozen=True)
class Weibull:
    k: float  # shape
    lam: float  # scale, seconds

    def quantile(self, p: float) -> float:
        return float(self.lam * (-math.log(1.0 - p)) ** (1.0 / self.k))

    def survival(self, t: np.ndarray | float) -> np.ndarray:
        return np.exp(-((np.maximum(np.asarray(t, np.float64), 0.0) / self.lam) ** self.k))

    def mean(self) -> float:
        return float(self.lam * math.gamma(1.0 + 1.0 / self.k))

    def sample(self, rng: np.random.Generator, lower: float = 0.0) -> float:
        """A lifetime, conditioned on exceeding ``lower`` (inverse CDF of the truncated law)."""
        u = 1.0 - rng.random()
        base = (max(lower, 0.0) / self.lam) ** self.k
        return float(self.lam * (base - math.log(u)) ** (1.0 / self.k))


@dataclass(frozen=True)
class Context:
    name: str
    life: Weibull | None  # None: never leaves
    restock_mean: float = 0.0  # mean delay before an emptied place is refilled
    description: str = ""

    @property
    def q25(self) -> float:
        return 1.0 * YEAR if self.life is None else self.life.quantile(0.25)

    @property
    def q75(self) -> float:
        return 10.0 * YEAR if self.life is None else self.life.quantile(0.75)


_SHOPPER = Weibull(1.6, 4.0 * MINUTE)
CONTEXTS: dict[str, Context] = {
    c.name: c
    for c in (
        Context("fixture", None, 0.0, "shelf units and signs: static structure"),
        Context("display", Weibull(2.0, 21.0 * DAY), 1.0 * DAY, "promotional display stands"),
        Context("shelf_stock", Weibull(1.2, 4.0 * DAY), 3.0 * HOUR, "regular stock on the shelves"),
        Context("promo", Weibull(1.3, 8.0 * HOUR), 1.0 * HOUR, "items on endcaps and promotional displays"),
        Context("parked", Weibull(1.2, 2.5 * HOUR), 30.0 * MINUTE, "shopping carts parked in the bays at the entrance"),
        Context("cart", Weibull(1.5, 15.0 * MINUTE), 0.0, "carts and baskets left in an aisle, and the items in them"),
        Context("shopper", _SHOPPER, 0.0, "shoppers standing in an aisle"),
        Context("hand", _SHOPPER, 0.0, "items in a shopper's hand (they leave with the shopper)"),
    )
}


@dataclass
class Placement:
    index: int
    kind: str  # fixture | product | cart | basket | person | display
    label: str
    context: str
    slot: str
    pos: np.ndarray
    yaw: float
    placed: float
    removed: float | None  # None: never
    appearance: str
    parent: int | None = None
    moved_from: int | None = None
    variant: int = 0
    forced: bool = False
    track: str = ""
    # What the true remaining life needs beyond the context's Weibull (the residual oracle reads
    # them from tracks.jsonl): the lower bound a forced lifetime was drawn conditionally on, and
    # how a parent bounds the life: "shared" (carried: leaves with its cart / shopper, one life)
    # or "min" (its own life, cut short when its display leaves).
    min_life: float | None = None
    parent_life: str | None = None

    def present(self, t: float) -> bool:
        return self.placed <= t and (self.removed is None or t < self.removed)


@dataclass
class EventConfig:
    p_same: float = 0.85  # restock with the planned (planogram / previous) catalogue item
    p_move: float = 0.15  # a leaving shelf item is moved to another empty slot instead
    shelf_jitter: float = 0.02  # metres, lateral; restocked items never sit exactly where the last one did
    n_carts: float = 2.0  # mean number present in the aisles
    n_baskets: float = 1.0
    n_shoppers: float = 2.0
    force_carts: int = 2  # minute-scale objects forced into the mapping walk's view
    force_baskets: int = 1
    force_shoppers: int = 2
    # Restocking carts (busy preset): a cart loaded full (6 items) standing at a shelf face while
    # staff refill it; context "cart". 0 (default) draws nothing, so other presets keep their bytes.
    n_restock: float = 0.0
    force_restock: int = 0
    # Long-horizon events (long preset; None draws nothing, so other presets keep their bytes).
    restock_nightly_h: float | None = None  # hours after 10:00 (-4: 06:00) at which emptied shelf slots refill
    reset_weeks: tuple[float, float] | None = None  # category (shelf face) reset period range, weeks
    fixture_move_days: float | None = None  # mean days between relocations of each movable fixture


@dataclass
class World:
    store: Store
    placements: list[Placement] = field(default_factory=list)

    def add(self, **kw) -> Placement:
        p = Placement(index=len(self.placements), **kw)
        self.placements.append(p)
        return p

    def present(self, t: float) -> list[Placement]:
        return [p for p in self.placements if p.present(t)]


def _fits(item_size: tuple[float, float, float], slot: Slot) -> bool:
    return item_size[0] <= slot.width + 1e-9 and item_size[2] <= slot.max_h


def _product_pose(slot: Slot, size: tuple[float, float, float], rng: np.random.Generator, jitter: float) -> tuple[np.ndarray, float]:
    """Item in a slot: a little off centre and pushed back by a random amount, slightly turned."""
    free = max(0.0, (slot.width - size[0]) / 2)
    lat = rng.uniform(-1, 1) * min(jitter, free) if slot.width > 0 else 0.0
    back = rng.uniform(0.0, 0.025)
    c, s = math.cos(slot.yaw), math.sin(slot.yaw)
    pos = slot.pos + lat * np.array([c, s, 0.0]) + back * np.array([-s, c, 0.0])
    return pos, slot.yaw + float(rng.normal(0.0, math.radians(2.0)))


def simulate(
    store: Store,
    image_times: list[float],
    session_windows: list[tuple[float, float]],
    map_view: Callable[[np.ndarray], tuple[float, float] | None],
    rng: np.random.Generator,
    cfg: EventConfig,
) -> World:
    """Simulate all placements; keeps only those present at one image time or more."""
    world = World(store)
    t_end = max(image_times)
    for fx in store.fixtures:
        world.add(kind="fixture", label=fx.label, context="fixture", slot=fx.name, pos=np.zeros(3), yaw=0.0,
                  placed=-2.0 * YEAR, removed=None, appearance=fx.name)
    cat = store.catalogue
    shelf = {sid: s for sid, s in store.slots.items() if s.kind == "shelf"}
    planogram = dict(store.planogram)  # the resets re-deal it
    resets = _reset_times(store, cfg, t_end, rng) if cfg.reset_weeks is not None else None
    _renewal(world, shelf, "shelf_stock", -25.0 * DAY, t_end, rng, cfg,
             planned=lambda sid: planogram[sid],
             pool=lambda s: store.by_label[s.label], moves=True,
             nightly=cfg.restock_nightly_h, resets=resets, planogram=planogram)
    if cfg.fixture_move_days is not None:
        _move_fixtures(world, t_end, rng, cfg.fixture_move_days)
    endcap = {sid: s for sid, s in store.slots.items() if s.kind == "endcap"}
    promo_pool = sorted(cat)
    _renewal(world, endcap, "promo", -3.0 * DAY, t_end, rng, cfg, planned=None,
             pool=lambda s: [i for i in promo_pool if _fits(cat[i].size, s)], moves=False)
    # promotional displays, each with its own promo positions
    disp = CONTEXTS["display"]
    for sid, spot in sorted((k, s) for k, s in store.slots.items() if s.kind == "display_spot"):
        t = -80.0 * DAY
        while t <= t_end:
            life = disp.life.sample(rng)
            d = world.add(kind="display", label="promo display", context="display", slot=sid, pos=spot.pos.copy(),
                          yaw=spot.yaw, placed=t, removed=t + life, appearance="display", variant=int(rng.integers(0, 4)))
            d.appearance = f"display-{d.variant}"
            if d.removed > -3.0 * DAY:
                sub = {s.id: s for s in store.display_slots(spot)}
                _renewal(world, sub, "promo", max(t, -3.0 * DAY), min(d.removed, t_end), rng, cfg, planned=None,
                         pool=lambda s: [i for i in promo_pool if _fits(cat[i].size, s)], moves=False,
                         parent=d)
            t = d.removed + rng.exponential(disp.restock_mean)
    # parked carts in the bays
    parked = CONTEXTS["parked"]
    for sid, bay in sorted((k, s) for k, s in store.slots.items() if s.kind == "corral"):
        t = -2.0 * DAY
        while t <= t_end:
            life = parked.life.sample(rng)
            pos = bay.pos + np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), 0.0])
            v = int(rng.integers(0, 12))
            world.add(kind="cart", label="shopping cart", context="parked", slot=sid, pos=pos,
                      yaw=bay.yaw + float(rng.normal(0, 0.04)), placed=t, removed=t + life, appearance=f"cart-{v}", variant=v)
            t = t + life + rng.exponential(parked.restock_mean)
    _roaming(world, session_windows, map_view, rng, cfg)
    return _keep_observed(world, image_times)


def _renewal(
    world: World,
    slots: dict[str, Slot],
    context: str,
    t0: float,
    t_end: float,
    rng: np.random.Generator,
    cfg: EventConfig,
    planned: Callable[[str], str] | None,
    pool: Callable[[Slot], list[str]],
    moves: bool,
    parent: Placement | None = None,
    nightly: float | None = None,
    resets: list[tuple[float, int]] | None = None,
    planogram: dict[str, str] | None = None,
) -> None:
    """Event-driven restocking of a set of slots between t0 and t_end (clipped at the parent's removal).

    ``planned``: the slot's planogram item, restocked with probability ``p_same`` (otherwise
    another item of the pool); None: the slot's previous item plays that role.
    ``nightly``: emptied slots refill at the next night restock (that hour after 10:00 of a day)
    instead of after an exponential delay. ``resets``: (time, face) category resets, which re-deal
    ``planogram`` (the dict ``planned`` reads) among the face's slots of each product kind.
    """
    ctx = CONTEXTS[context]
    cat = world.store.catalogue
    heap: list[tuple[float, int, str, str, int]] = []  # (time, seq, what, slot, placement)
    occupant: dict[str, Placement | None] = {}
    last_item: dict[str, str] = {}
    seq = 0
    t_stop = t_end if parent is None or parent.removed is None else min(t_end, parent.removed)

    def place(sid: str, item: str, t: float, moved_from: int | None = None) -> None:
        nonlocal seq
        slot = slots[sid]
        pos, yaw = _product_pose(slot, cat[item].size, rng, cfg.shelf_jitter)
        life = ctx.life.sample(rng)
        removed = t + life
        if parent is not None and parent.removed is not None:
            removed = min(removed, parent.removed)
        p = world.add(kind="product", label=cat[item].label, context=context, slot=sid, pos=pos, yaw=yaw,
                      placed=t, removed=removed, appearance=item, moved_from=moved_from,
                      parent=None if parent is None else parent.index,
                      parent_life=None if parent is None else "min")
        occupant[sid] = p
        last_item[sid] = item
        if removed < t_stop:
            heapq.heappush(heap, (removed, seq, "leave", sid, p.index))
            seq += 1

    for sid in sorted(slots):
        options = pool(slots[sid])
        if not options:
            continue
        place(sid, planned(sid) if planned else options[int(rng.integers(0, len(options)))], t0)
    by_label: dict[str | None, list[str]] = {}
    for sid in sorted(slots):
        by_label.setdefault(slots[sid].label, []).append(sid)
    for t_reset, face in resets or ():
        heapq.heappush(heap, (t_reset, seq, "reset", str(face), -1))
        seq += 1
    while heap:
        t, _, what, sid, pidx = heapq.heappop(heap)
        if t >= t_stop:
            break
        if what == "reset":
            assert planogram is not None
            _reset_face(world, slots, int(sid), t, rng, occupant, planogram, place)
            continue
        if what == "leave":
            p = world.placements[pidx]
            if occupant.get(sid) is not p:
                continue  # taken down earlier (a category reset): its own leave no longer applies
            occupant[sid] = None
            if moves and rng.random() < cfg.p_move:
                empty = [s for s in by_label[slots[sid].label] if s != sid and occupant.get(s) is None]
                if empty:
                    dest = empty[int(rng.integers(0, len(empty)))]
                    place(dest, p.appearance, t, moved_from=p.index)
            delay = _next_night(t, nightly) - t if nightly is not None else rng.exponential(ctx.restock_mean)
            heapq.heappush(heap, (t + delay, seq, "restock", sid, -1))
            seq += 1
        elif occupant.get(sid) is None:
            options = pool(slots[sid])
            prev = planned(sid) if planned else last_item.get(sid)
            if prev is not None and rng.random() < cfg.p_same:
                item = prev
            else:
                item = options[int(rng.integers(0, len(options)))]
            place(sid, item, t)


def _next_night(t: float, hour: float) -> float:
    """The first night restock (``hour`` after 10:00 of some day, e.g. -4: 06:00) after ``t``."""
    return (math.floor((t - hour * HOUR) / DAY) + 1) * DAY + hour * HOUR


def _reset_times(store: Store, cfg: EventConfig, t_end: float, rng: np.random.Generator) -> list[tuple[float, int]]:
    """(time, face) of every category reset up to t_end: per shelf face a period U(reset_weeks) and a
    phase U(0, period), so that faces reset at their own times; resets fall at 06:00 (before opening)."""
    assert cfg.reset_weeks is not None
    lo, hi = cfg.reset_weeks
    out = []
    for f in store.faces:
        period = rng.uniform(lo, hi) * 7.0 * DAY
        t = rng.uniform(0.0, period)
        while t <= t_end:
            out.append((_next_night(t, -4.0), f.index))
            t += period
    return sorted(out)


def _reset_face(world: World, slots: dict[str, Slot], face: int, t: float, rng: np.random.Generator,
                occupant: dict[str, Placement | None], planogram: dict[str, str],
                place: Callable[..., None]) -> None:
    """A category reset of one shelf face at ``t``: every item on it comes down, the face's planned
    items are dealt anew among its slots of the same product kind, and every slot is stocked."""
    on_face = sorted(sid for sid, s in slots.items() if s.face == face)
    by_label: dict[str | None, list[str]] = {}
    for sid in on_face:
        by_label.setdefault(slots[sid].label, []).append(sid)
    was_at: dict[str, Placement] = {}
    for sid in on_face:
        p = occupant.get(sid)
        if p is not None:
            p.removed = t
            was_at.setdefault(p.appearance, p)
            occupant[sid] = None
    for label in sorted(by_label, key=str):
        sids = by_label[label]
        items = [planogram[s] for s in sids]
        perm = rng.permutation(len(items))
        for sid, k in zip(sids, perm):
            planogram[sid] = items[int(k)]
    for sid in on_face:
        item = planogram[sid]
        old = was_at.get(item)
        place(sid, item, t, moved_from=None if old is None else old.index)


# Fixtures that a store moves now and then (fixture_move_days): name prefix -> the axis they slide along.
MOVABLE_FIXTURES = {"wall": 1, "aisle": 0}  # wall price boards slide along y, aisle signs along x


def _move_fixtures(world: World, t_end: float, rng: np.random.Generator, mean_days: float) -> None:
    """Relocate movable fixtures (a Poisson process per fixture): a new placement ``moved_from`` the
    old one, its mesh offset ``pos`` 0.5-1.5 m along its axis (kept inside the store)."""
    store = world.store
    size = (store.size_x, store.size_y)
    bounds = {f.name: (f.mesh.tris.reshape(-1, 3).min(0), f.mesh.tris.reshape(-1, 3).max(0)) for f in store.fixtures}
    for p in [q for q in world.placements if q.kind == "fixture"]:
        axis = next((a for pre, a in MOVABLE_FIXTURES.items() if p.appearance.startswith(pre)), None)
        if axis is None:
            continue
        lo, hi = bounds[p.appearance]
        cur = p
        t = rng.exponential(mean_days * DAY)
        while t <= t_end:
            t_move = _next_night(t, -4.0)
            shift = rng.uniform(0.5, 1.5) * (1.0 if rng.random() < 0.5 else -1.0)
            off = cur.pos.copy()
            lo_a, hi_a = lo[axis] + off[axis], hi[axis] + off[axis]
            if lo_a + shift < 0.3 or hi_a + shift > size[axis] - 0.3:
                shift = -shift  # towards the room there is
            off[axis] += shift
            cur.removed = t_move
            cur = world.add(kind="fixture", label=cur.label, context="fixture", slot=cur.slot, pos=off, yaw=0.0,
                            placed=t_move, removed=None, appearance=cur.appearance, moved_from=cur.index)
            t += rng.exponential(mean_days * DAY)


def _roaming(
    world: World,
    windows: list[tuple[float, float]],
    map_view: Callable[[np.ndarray], tuple[float, float] | None],
    rng: np.random.Generator,
    cfg: EventConfig,
) -> None:
    """Carts, baskets and shoppers along the shelf faces of the aisles (positions continuous in x)."""
    store = world.store
    cat = store.catalogue
    items = sorted(cat)
    half = {"cart": 0.45, "basket": 0.25, "person": 0.3, "restock": 0.45}
    taken: list[tuple[int, float, float, float, float]] = []  # (face, x, from, to, half length)
    lo, hi = store.x_start + 0.5, store.x_end - 0.5

    def line_y(face: int) -> float:
        f = store.faces[face]
        return f.y_face + math.copysign(0.45, store.aisles[f.aisle].y - f.y_face)

    def free(face: int, x: float, a: float, b: float, kind: str) -> bool:
        return all(f != face or b <= pa or a >= pb or abs(px - x) >= half[kind] + h + 0.15 for f, px, pa, pb, h in taken)

    def put(kind: str, face: int, x: float, a: float, life: float, forced: bool, cereal: bool = False,
            min_life: float | None = None) -> None:
        f = store.faces[face]
        out = math.copysign(1.0, store.aisles[f.aisle].y - f.y_face)
        b = a + life
        taken.append((face, x, a, b, half[kind]))
        slot = f"aisle.f{face}.x{x:.2f}"
        if kind in ("cart", "restock"):
            pos = np.array([x, f.y_face + out * 0.42, 0.0])
            yaw = (0.0 if rng.random() < 0.5 else math.pi) + rng.normal(0, 0.08)
            v = int(rng.integers(0, 12))
            c = world.add(kind="cart", label="shopping cart", context="cart", slot=slot, pos=pos, yaw=float(yaw),
                          placed=a, removed=b, appearance=f"cart-{v}", variant=v, forced=forced, min_life=min_life)
            n_items = 6 if kind == "restock" else int(rng.integers(2, 6))
            poses = store.cart_item_poses(pos, float(yaw), n_items, rng)
        elif kind == "basket":
            pos = np.array([x, f.y_face + out * 0.3, 0.0])
            yaw = float(rng.uniform(-0.4, 0.4))
            c = world.add(kind="basket", label="basket", context="cart", slot=slot, pos=pos, yaw=yaw,
                          placed=a, removed=b, appearance="basket", forced=forced, min_life=min_life)
            poses = store.basket_item_poses(pos, yaw, int(rng.integers(1, 4)), rng)
        else:
            pos = np.array([x, f.y_face + out * rng.uniform(0.36, 0.46), 0.0])
            facing_shelf = 0.0 if out > 0 else math.pi
            yaw = facing_shelf + (rng.choice([0.0, math.pi / 2, -math.pi / 2])) + rng.normal(0, 0.2)
            look = int(rng.integers(0, 24))
            c = world.add(kind="person", label="person", context="shopper", slot=slot, pos=pos, yaw=float(yaw),
                          placed=a, removed=b, appearance=f"shopper-{look}", variant=look, forced=forced,
                          min_life=min_life)
            poses = [store.hand_pose(pos, float(yaw))] if (forced or rng.random() < 0.6) else []
        ctx = "hand" if kind == "person" else "cart"
        for i, (p, y) in enumerate(poses):
            pool = items
            if kind == "person":  # something one can hold in one hand
                pool = [it for it in items if cat[it].size[2] < 0.3 and cat[it].size[0] < 0.2]
            item = pool[int(rng.integers(0, len(pool)))]
            if cereal and i == 0:
                item = store.by_label["cereal box"][int(rng.integers(0, len(store.by_label["cereal box"])))]
            world.add(kind="product", label=cat[item].label, context=ctx, slot=f"{slot}.{c.index}.{i}", pos=p,
                      yaw=y, placed=a, removed=b, appearance=item, parent=c.index, forced=forced,
                      min_life=min_life, parent_life="shared")

    kinds = (("cart", cfg.n_carts, cfg.force_carts), ("basket", cfg.n_baskets, cfg.force_baskets),
             ("person", cfg.n_shoppers, cfg.force_shoppers))
    if cfg.n_restock > 0 or cfg.force_restock > 0:
        kinds += (("restock", cfg.n_restock, cfg.force_restock),)
    # forced into the mapping walk's view: positions along the faces that the map cameras see
    cands = []
    for face in range(len(store.faces)):
        for x in np.arange(lo, hi + 1e-9, 0.1):
            v = map_view(np.array([x, line_y(face), 0.9]))
            if v is not None:
                cands.append((face, float(x), v))
    order = [cands[int(i)] for i in rng.permutation(len(cands))]
    for kind, _, n_force in kinds:
        ctx = CONTEXTS["shopper" if kind == "person" else "cart"]
        for j in range(n_force):
            for face, x, (t_first, t_last) in order:
                a = t_first - rng.uniform(20.0, 90.0)
                if free(face, x, a, t_last + 5.0, kind):
                    lower = t_last - a + 5.0
                    life = ctx.life.sample(rng, lower=lower)
                    put(kind, face, x, a, life, forced=True, cereal=(kind == "cart" and j == 0), min_life=lower)
                    break
    # Poisson arrivals around every session, anywhere along the shelf faces
    for kind, mean_n, _ in kinds:
        if mean_n <= 0:
            continue
        ctx = CONTEXTS["shopper" if kind == "person" else "cart"]
        rate = mean_n / ctx.life.mean()
        lead = 8.0 * ctx.q75
        for ts, te in windows:
            a = ts - lead
            while True:
                a += rng.exponential(1.0 / rate)
                if a > te:
                    break
                life = ctx.life.sample(rng)
                if a + life < ts:
                    continue
                for _ in range(10):
                    face = int(rng.integers(0, len(store.faces)))
                    x = float(rng.uniform(lo, hi))
                    if free(face, x, a, a + life, kind):
                        put(kind, face, x, a, life, forced=False)
                        break


def _keep_observed(world: World, image_times: list[float]) -> World:
    """Drop placements never present at an image time; renumber; assign track ids."""
    times = np.asarray(sorted(image_times))
    keep = []
    for p in world.placements:
        lo = np.searchsorted(times, p.placed, side="left")
        hi = len(times) if p.removed is None else np.searchsorted(times, p.removed, side="left")
        if hi > lo:
            keep.append(p)
    fixtures = [p for p in keep if p.kind == "fixture"]
    others = sorted((p for p in keep if p.kind != "fixture"), key=lambda p: (p.placed, p.slot, p.index))
    old_to_new: dict[int, int] = {}
    out = World(world.store)
    for p in fixtures + others:
        old_to_new[p.index] = len(out.placements)
        p.index = len(out.placements)
        p.track = f"t{p.index:05d}"
        out.placements.append(p)
    for p in out.placements:
        p.parent = old_to_new.get(p.parent) if p.parent is not None else None
        p.moved_from = old_to_new.get(p.moved_from) if p.moved_from is not None else None
    return out
