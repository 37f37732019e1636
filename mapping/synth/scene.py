"""Geometry of the synthetic store: textured triangle meshes, layout, catalogue, camera paths.

World frame: metres, z up, x along the aisles (back wall x=0, entrance side x=size_x),
y across the store. Shelving runs (gondolas) lie along x between a back area and a front
area; the outer runs stand against the side walls (one shelf face each), inner runs are
double-sided with a promotional endcap at both ends. Each run is a row of 1.4 m shelf
units (fixtures) with five boards whose front edges carry printed price tags.

A mesh is a bag of triangles; each triangle carries its texture region, region-local
texel coordinates per vertex, its texel density (texels per metre, for mip selection)
and a flag for unshaded (emissive) surfaces. Products are boxes or 12-sided cylinders in
a local frame with x to the right of a viewer facing the product's front, y from the
front to the back and z up; ``yaw`` turns that frame about z (front normal
``(sin yaw, -cos yaw, 0)``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import textures as tx

PRODUCT_DENSITY = 520.0  # texels per metre on product artwork
BOARD_TOPS = (0.10, 0.45, 0.80, 1.15, 1.50)
BOARD_THICK = 0.05
SHELF_DEPTH = 0.45
UNIT_HEIGHT = 1.90
ENDCAP_TOPS = (0.10, 0.55, 1.00, 1.45)


# ----------------------------------------------------------------------------- meshes


@dataclass
class MeshPart:
    tris: np.ndarray  # (n, 3, 3) float32 world coordinates
    uv: np.ndarray  # (n, 3, 2) float32 region-local texel coordinates
    region: np.ndarray  # (n,) int32
    density: np.ndarray  # (n,) float32 texels per metre
    flat: np.ndarray  # (n,) bool: unshaded

    def __len__(self) -> int:
        return len(self.region)

    @staticmethod
    def concat(parts: list[MeshPart]) -> MeshPart:
        parts = [p for p in parts if len(p)]
        if not parts:
            return MeshPart(
                np.zeros((0, 3, 3), np.float32), np.zeros((0, 3, 2), np.float32),
                np.zeros(0, np.int32), np.zeros(0, np.float32), np.zeros(0, bool),
            )
        return MeshPart(
            np.concatenate([p.tris for p in parts]),
            np.concatenate([p.uv for p in parts]),
            np.concatenate([p.region for p in parts]),
            np.concatenate([p.density for p in parts]),
            np.concatenate([p.flat for p in parts]),
        )


@dataclass(frozen=True)
class Fit:
    """Stretch a whole region over a face."""

    region: int


@dataclass(frozen=True)
class Tile:
    """Repeat a wrapping region over a face at ``density`` texels per metre."""

    region: int
    density: float
    offset: tuple[float, float] = (0.0, 0.0)


Face = Fit | Tile | None


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class MeshBuilder:
    """Accumulates textured quads/boxes/cylinders into a MeshPart."""

    def __init__(self, sizes: tx.AtlasBuilder, flat: bool = False):
        self.sizes = sizes
        self.flat = flat
        self.tris: list[np.ndarray] = []
        self.uvs: list[np.ndarray] = []
        self.regions: list[int] = []

    def quad(self, corners: np.ndarray, face: Face) -> None:
        """corners: bottom-left, bottom-right, top-right, top-left seen from the front."""
        if face is None:
            return
        c = np.asarray(corners, np.float64)
        if isinstance(face, Fit):
            w, h = self.sizes.size(face.region)
            uv = np.array([[0, h], [w, h], [w, 0], [0, 0]], np.float64)
        else:
            lw = np.linalg.norm(c[1] - c[0])
            lh = np.linalg.norm(c[3] - c[0])
            ox, oy = face.offset
            d = face.density
            uv = np.array([[0, lh], [lw, lh], [lw, 0], [0, 0]]) * d + [ox, oy]
        self.tris += [c[[0, 1, 2]], c[[0, 2, 3]]]
        self.uvs += [uv[[0, 1, 2]], uv[[0, 2, 3]]]
        self.regions += [face.region, face.region]

    def tri(self, corners: np.ndarray, uv: np.ndarray, region: int) -> None:
        self.tris.append(np.asarray(corners, np.float64))
        self.uvs.append(np.asarray(uv, np.float64))
        self.regions.append(region)

    def box(self, pos: np.ndarray, yaw: float, size: tuple[float, float, float], faces: dict[str, Face]) -> None:
        """Box with bottom centre at pos; faces: front/back/left/right/top/bottom."""
        w, d, h = size
        a, b = w / 2, d / 2
        local = {
            "front": [(-a, -b, 0), (a, -b, 0), (a, -b, h), (-a, -b, h)],
            "back": [(a, b, 0), (-a, b, 0), (-a, b, h), (a, b, h)],
            "right": [(a, -b, 0), (a, b, 0), (a, b, h), (a, -b, h)],
            "left": [(-a, b, 0), (-a, -b, 0), (-a, -b, h), (-a, b, h)],
            "top": [(-a, -b, h), (a, -b, h), (a, b, h), (-a, b, h)],
            "bottom": [(-a, b, 0), (a, b, 0), (a, -b, 0), (-a, -b, 0)],
        }
        R = rot_z(yaw)
        for name, corners in local.items():
            f = faces.get(name)
            if f is not None:
                self.quad(np.asarray(corners) @ R.T + pos, f)

    def cylinder(self, pos: np.ndarray, yaw: float, r: float, h: float, side: int, cap: int, n: int = 12) -> None:
        """Vertical prism; the side region wraps once around, its centre column facing front."""
        R = rot_z(yaw)
        sw, sh = self.sizes.size(side)
        cw, ch = self.sizes.size(cap)
        ang = -math.pi + 2 * math.pi * np.arange(n + 1) / n
        ring = np.stack([r * np.sin(ang), -r * np.cos(ang)], axis=1)
        for j in range(n):
            (x0, y0), (x1, y1) = ring[j], ring[j + 1]
            c = np.array([(x0, y0, 0), (x1, y1, 0), (x1, y1, h), (x0, y0, h)]) @ R.T + pos
            u0, u1 = sw * j / n, sw * (j + 1) / n
            uv = np.array([[u0, sh], [u1, sh], [u1, 0], [u0, 0]])
            self.tris += [c[[0, 1, 2]], c[[0, 2, 3]]]
            self.uvs += [uv[[0, 1, 2]], uv[[0, 2, 3]]]
            self.regions += [side, side]
        for z in (0.0, h):
            centre = np.array([0.0, 0.0, z]) @ R.T + pos
            for j in range(n):
                p0 = np.array([*ring[j], z]) @ R.T + pos
                p1 = np.array([*ring[j + 1], z]) @ R.T + pos
                uvc = [(cw / 2, ch / 2)] + [
                    (cw / 2 * (1 + ring[k][0] / r), ch / 2 * (1 + ring[k][1] / r)) for k in (j, j + 1)
                ]
                self.tri(np.array([centre, p0, p1]), np.array(uvc), cap)

    def build(self) -> MeshPart:
        if not self.tris:
            return MeshPart.concat([])
        tris = np.asarray(self.tris, np.float64)
        uv = np.asarray(self.uvs, np.float64)
        e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
        area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
        f1, f2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
        uv_area = 0.5 * np.abs(f1[:, 0] * f2[:, 1] - f1[:, 1] * f2[:, 0])
        density = np.sqrt(uv_area / np.maximum(area, 1e-12))
        return MeshPart(
            tris.astype(np.float32),
            uv.astype(np.float32),
            np.asarray(self.regions, np.int32),
            density.astype(np.float32),
            np.full(len(self.regions), self.flat),
        )


# ----------------------------------------------------------------------------- catalogue


@dataclass(frozen=True)
class ProductKind:
    label: str
    shape: str  # "box" | "cyl"
    size: tuple[float, float, float]  # (w, d, h); cylinders: (2r, 2r, h)
    names: tuple[str, ...]
    metal: bool = False


PRODUCT_KINDS: dict[str, ProductKind] = {
    k.label: k
    for k in (
        ProductKind("cereal box", "box", (0.19, 0.07, 0.28), ("CORN FLAKES", "HONEY OATS", "CHOCO PUFFS", "MUESLI", "GRANOLA", "RICE CRISP")),
        ProductKind("tea box", "box", (0.15, 0.08, 0.09), ("GREEN TEA", "EARL GREY", "CHAMOMILE", "MINT TEA", "ROOIBOS")),
        ProductKind("coffee jar", "cyl", (0.10, 0.10, 0.15), ("ESPRESSO", "GOLD BLEND", "DECAF", "MOCHA", "ARABICA")),
        ProductKind("pasta box", "box", (0.17, 0.06, 0.24), ("SPAGHETTI", "PENNE", "FUSILLI", "LASAGNE", "ORZO")),
        ProductKind("rice bag", "box", (0.15, 0.07, 0.22), ("BASMATI", "JASMINE", "ARBORIO", "WILD RICE", "BROWN RICE")),
        ProductKind("soup can", "cyl", (0.08, 0.08, 0.11), ("TOMATO", "CHICKEN", "LENTIL", "MUSHROOM", "MINESTRONE"), metal=True),
        ProductKind("cracker box", "box", (0.22, 0.06, 0.15), ("SALTINES", "CHEESE BITES", "RYE CRISPS", "WHEAT THINS", "SESAME")),
        ProductKind("juice carton", "box", (0.09, 0.09, 0.24), ("ORANGE", "APPLE", "MANGO", "CRANBERRY", "MULTIVITAMIN")),
        ProductKind("detergent bottle", "box", (0.17, 0.09, 0.27), ("ULTRA CLEAN", "FRESH LINEN", "COLOR CARE", "SENSITIVE", "OCEAN")),
        ProductKind("dish soap", "box", (0.08, 0.05, 0.21), ("LEMON", "LIME", "ALOE", "POWER GEL", "CITRUS")),
        ProductKind("sponge pack", "box", (0.13, 0.05, 0.10), ("SCRUB PRO", "SOFT TOUCH", "MULTI 5", "ECO SPONGE", "DUO")),
    )
}

SUBCATEGORIES: dict[str, tuple[str, ...]] = {
    "BREAKFAST": ("CEREALS", "TEA", "COFFEE", "MUESLI", "GRANOLA", "HOT DRINKS", "OATS"),
    "PANTRY": ("PASTA", "RICE", "SOUPS", "GRAINS", "NOODLES", "CANNED", "WORLD FOODS"),
    "SNACKS & DRINKS": ("CRACKERS", "JUICES", "SNACKS", "BISCUITS", "SOFT DRINKS", "FAMILY PACKS", "KIDS"),
    "HOUSEHOLD": ("LAUNDRY", "DISHWASHING", "CLEANING", "SPONGES", "KITCHEN", "ECO RANGE", "HOME CARE"),
}

FACE_CATEGORIES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("BREAKFAST", ("cereal box", "tea box", "coffee jar")),
    ("PANTRY", ("pasta box", "rice bag", "soup can")),
    ("SNACKS & DRINKS", ("cracker box", "juice carton", "cereal box")),
    ("HOUSEHOLD", ("detergent bottle", "dish soap", "sponge pack")),
)


@dataclass
class CatalogueItem:
    """One product appearance; every copy on the shelves looks exactly like this."""

    id: str
    label: str
    shape: str
    size: tuple[float, float, float]
    brand: str
    name: str
    faces: dict[str, int] = field(default_factory=dict)  # face -> atlas region


def build_catalogue(rng: np.random.Generator, atlas: tx.AtlasBuilder, labels: list[str], per_label: int, photos: tx.PhotoDealer) -> dict[str, CatalogueItem]:
    items: dict[str, CatalogueItem] = {}
    for label in labels:
        kind = PRODUCT_KINDS[label]
        names = list(kind.names)
        rng.shuffle(names)
        for i in range(per_label):
            scale = rng.uniform(0.92, 1.08)
            w, d, h = (v * scale for v in kind.size)
            brand = tx.brand_name(rng)
            name = names[i % len(names)]
            color = tx.rand_color(rng)
            item = CatalogueItem(f"{label.replace(' ', '-')}-{i + 1:02d}", label, kind.shape, (w, d, h), brand, name)
            if kind.shape == "box":
                px = (int(w * PRODUCT_DENSITY), int(d * PRODUCT_DENSITY), int(h * PRODUCT_DENSITY))
                art = tx.product_box_art(rng, px, brand, name, color, photos)
                item.faces = {
                    "front": atlas.add(art.front),
                    "back": atlas.add(art.back),
                    "side": atlas.add(art.side),
                    "top": atlas.add(art.top),
                }
            else:
                r = w / 2
                px = (int(2 * math.pi * r * PRODUCT_DENSITY), int(2 * r * PRODUCT_DENSITY), int(h * PRODUCT_DENSITY))
                art = tx.product_can_art(rng, px, brand, name, color, photos, kind.metal)
                item.faces = {"side": atlas.add(art.front, wrap=True), "cap": atlas.add(art.top)}
            items[item.id] = item
    return items


def product_mesh(b: MeshBuilder, item: CatalogueItem, pos: np.ndarray, yaw: float) -> None:
    if item.shape == "box":
        f = item.faces
        b.box(pos, yaw, item.size, {
            "front": Fit(f["front"]), "back": Fit(f["back"]), "left": Fit(f["side"]), "right": Fit(f["side"]),
            "top": Fit(f["top"]), "bottom": Fit(f["top"]),
        })
    else:
        b.cylinder(pos, yaw, item.size[0] / 2, item.size[2], item.faces["side"], item.faces["cap"])


# ----------------------------------------------------------------------------- layout


@dataclass(frozen=True)
class LayoutConfig:
    n_aisles: int = 2
    n_segments: int = 5
    seg_len: float = 1.4
    aisle_width: float = 2.0
    back_area: float = 1.5
    front_area: float = 2.8
    height: float = 3.2
    n_displays: int = 2
    n_corral: int = 3
    catalogue_per_label: int = 20
    # Texture budget of a real store (busy preset): floor, walls and ceiling nearly plain, no wall
    # posters or murals, so products carry most of the features. False keeps the default's bytes.
    plain_structure: bool = False


@dataclass
class ShelfFace:
    index: int
    run: int
    side: int  # +1: products face +y, -1: face -y
    y_face: float  # plane of the board fronts
    aisle: int
    category: str
    labels: tuple[str, ...]


@dataclass
class Slot:
    """A place that holds one object at a time (shelf position, promo position, parking bay...)."""

    id: str
    kind: str  # "shelf" | "endcap" | "display" | "corral" | "display_spot"
    pos: np.ndarray  # bottom centre of the object
    yaw: float
    width: float = 0.0  # shelf slots: the widest product that fits
    label: str | None = None  # shelf slots: the product kind of the board
    max_h: float = 10.0
    face: int = -1


@dataclass
class Fixture:
    label: str
    name: str
    mesh: MeshPart


@dataclass
class Aisle:
    index: int
    y: float
    faces: tuple[int, int]  # (face at lower y, face at higher y)


WALL_COLOURS = ((215, 208, 190), (190, 205, 215), (214, 200, 200), (200, 214, 196))  # base paint per wall


def _floor_quad(sx: float, sy: float) -> np.ndarray:
    return np.array([(0, sy, 0), (sx, sy, 0), (sx, 0, 0), (0, 0, 0)])


def _wall_quads(sx: float, sy: float, H: float) -> list[np.ndarray]:
    """The four walls' corners seen from inside the store: bottom-left, bottom-right, top-right, top-left."""
    return [
        np.array([(sx, 0, 0), (0, 0, 0), (0, 0, H), (sx, 0, H)]),
        np.array([(sx, sy, 0), (sx, 0, 0), (sx, 0, H), (sx, sy, H)]),
        np.array([(0, sy, 0), (sx, sy, 0), (sx, sy, H), (0, sy, H)]),
        np.array([(0, 0, 0), (0, sy, 0), (0, sy, H), (0, 0, H)]),
    ]


class Store:
    """Static store: atlas, background mesh (floor, walls, ceiling, posters), fixtures, slots."""

    def __init__(self, cfg: LayoutConfig, rng_tex: np.random.Generator, rng_plan: np.random.Generator):
        self.cfg = cfg
        self.atlas_builder = tx.AtlasBuilder()
        self.x_start = cfg.back_area
        self.x_end = cfg.back_area + cfg.n_segments * cfg.seg_len
        self.size_x = self.x_end + cfg.front_area
        self.rng = rng_tex
        self.plan_rng = rng_plan
        self._runs()
        labels = sorted({lab for f in self.faces for lab in f.labels})
        self.photos = tx.PhotoDealer(rng_tex)
        self.catalogue = build_catalogue(rng_tex, self.atlas_builder, labels, cfg.catalogue_per_label, self.photos)
        self.by_label: dict[str, list[str]] = {}
        for it in self.catalogue.values():
            self.by_label.setdefault(it.label, []).append(it.id)
        self._common_textures()
        self.slots: dict[str, Slot] = {}
        self.fixtures: list[Fixture] = []
        self.planogram: dict[str, str] = {}  # shelf slot -> catalogue item initially stocked
        self._queues: dict[str, list[str]] = {}
        self.background = self._background()
        self._shelves()
        self._endcaps()
        self._signs()
        self._floor_places()
        self.atlas = self.atlas_builder.build()

    # -- layout ---------------------------------------------------------------
    def _runs(self) -> None:
        cfg = self.cfg
        self.faces: list[ShelfFace] = []
        self.aisles: list[Aisle] = []
        self.runs: list[tuple[float, float, bool]] = []  # (y0, y1, double)
        y = 0.0
        cats = list(FACE_CATEGORIES)
        for r in range(cfg.n_aisles + 1):
            double = 0 < r < cfg.n_aisles
            depth = 2 * SHELF_DEPTH + 0.1 if double else SHELF_DEPTH + 0.05
            self.runs.append((y, y + depth, double))
            if r > 0:  # face toward the aisle below
                self.faces.append(ShelfFace(len(self.faces), r, -1, y, r - 1, *cats[len(self.faces) % len(cats)]))
            if r < cfg.n_aisles:  # face toward the aisle above
                self.faces.append(ShelfFace(len(self.faces), r, +1, y + depth, r, *cats[len(self.faces) % len(cats)]))
            y += depth
            if r < cfg.n_aisles:
                lower = len(self.faces) - 1
                self.aisles.append(Aisle(r, y + cfg.aisle_width / 2, (lower, lower + 1)))
                y += cfg.aisle_width
        self.size_y = y

    # -- textures shared by many surfaces --------------------------------------
    def _common_textures(self) -> None:
        rng, A = self.rng, self.atlas_builder
        # tiled surfaces are kept low-contrast: a repeated texture would make repeated SIFT features
        self.t_board = A.add(tx.mottled(rng, 64, 64, (212, 214, 216), 0.03, blur=2.5), wrap=True)
        self.t_metal = A.add(tx.metal(rng, 32, 128, (120, 124, 130)), wrap=True)
        self.t_dark = A.add(tx.mottled(rng, 64, 64, (60, 62, 66), 0.04, blur=2.5), wrap=True)
        self.t_wire = A.add(tx.wire_mesh(rng, 168, 96, None), wrap=True)
        self.t_cart_fronts = [A.add(tx.wire_mesh(rng, 112, 96, f"No {n}")) for n in rng.permutation(90)[:12] + 10]
        self.t_red = A.add(tx.plastic(rng, 64, 64, (190, 30, 35), False), wrap=True)
        self.t_basket = A.add(tx.plastic(rng, 96, 48, (200, 35, 40), True), wrap=True)
        self.t_skin = A.add(tx.mottled(rng, 32, 32, (205, 160, 130), 0.05), wrap=True)
        self.t_hair = A.add(tx.mottled(rng, 32, 32, (70, 50, 35), 0.15, "grass.png", 0.5), wrap=True)
        self.t_faces = [A.add(tx.face(rng, 48, 64)) for _ in range(3)]
        self.t_shirts = [A.add(tx.clothing(rng, 96, 128, self.photos), wrap=True) for _ in range(8)]
        self.t_pants = [A.add(tx.mottled(rng, 64, 128, c, 0.1, "grass.png", 0.7), wrap=True)
                        for c in ((45, 60, 110), (40, 40, 45), (120, 100, 80), (70, 80, 60))]
        self.t_display_skirts = [
            A.add(tx.poster(rng, 176, 160, t, self.photos)) for t in ("WEEKLY DEAL", "TRY ME", "SUMMER", "2 FOR 1")
        ]
        self.t_display_cards = [
            A.add(tx.sign_board(rng, 128, 80, [t, f"{rng.integers(1, 9)}.99"], tx.rand_color(rng, val=(0.6, 0.9))))
            for t in ("DEAL", "PROMO", "HOT", "TASTE")
        ]

    # -- background: floor, ceiling, walls, posters (pixels with no instance) -------
    def _background(self) -> MeshPart:
        rng, A = self.rng, self.atlas_builder
        sx, sy, H = self.size_x, self.size_y, self.cfg.height
        b = MeshBuilder(A)
        if self.cfg.plain_structure:
            return self._plain_background(b)
        floor = A.add(tx.floor_texture(rng, int(sx * 100), int(sy * 100), 50))
        b.quad(_floor_quad(sx, sy), Fit(floor))
        for i, c in enumerate(_wall_quads(sx, sy, H)):
            base = WALL_COLOURS[i]
            length = float(np.linalg.norm(c[1] - c[0]))
            reg = A.add(tx.wall_texture(rng, int(length * 80), int(H * 80), base, 80))  # unique: no repeats along a wall
            b.quad(c, Fit(reg))
            along = (c[1] - c[0]) / length
            normal = np.cross(along, np.array([0, 0, 1.0]))  # into the store
            # posters 1 cm in front of the wall: a high row everywhere, an eye-level row where no shelving hides it
            for band in ("high", "eye"):
                n_post = max(1, int(length / (2.6 if band == "high" else 1.15)))
                for k in range(n_post):
                    pw, ph = (rng.uniform(0.8, 1.25), rng.uniform(0.55, 0.85)) if band == "high" else (rng.uniform(0.7, 1.0), rng.uniform(0.6, 0.9))
                    s0 = (k + 0.5) * length / n_post - pw / 2 + rng.uniform(-0.25, 0.25)
                    s0 = float(np.clip(s0, 0.05, length - pw - 0.05))
                    mid = c[0] + along * (s0 + pw / 2)
                    if band == "eye":
                        behind_shelves = (self.x_start - 0.2 < mid[0] < self.x_end + 0.2) and i in (0, 2)
                        if behind_shelves:
                            continue
                        z0 = rng.uniform(0.75, 1.2)
                    else:
                        z0 = rng.uniform(2.0, H - ph - 0.15)
                    p0 = c[0] + along * s0 + normal * 0.01
                    reg = A.add(tx.poster(rng, int(pw * 200), int(ph * 200), tx.poster_text(rng), self.photos))
                    up = np.array([0, 0, 1.0])
                    b.quad(np.array([p0 + up * z0, p0 + along * pw + up * z0, p0 + along * pw + up * (z0 + ph), p0 + up * (z0 + ph)]), Fit(reg))
        # murals on the side walls of the back and front areas (nothing else hides those walls)
        for yw, nrm in ((0.0, 1.0), (sy, -1.0)):
            for xa, xb_ in ((0.15, self.x_start - 0.3), (self.x_end + 0.3, sx - 0.15)):
                if xb_ - xa < 0.6:
                    continue
                z0, z1 = 0.95, min(H - 0.35, 2.75)
                reg = A.add(tx.poster(rng, int((xb_ - xa) * 160), int((z1 - z0) * 160), tx.poster_text(rng), self.photos))
                y = yw + nrm * 0.012
                xl, xr = (xb_, xa) if nrm > 0 else (xa, xb_)  # left/right as seen from inside
                b.quad(np.array([(xl, y, z0), (xr, y, z0), (xr, y, z1), (xl, y, z1)]), Fit(reg))
        bg = b.build()
        ceil = MeshBuilder(A, flat=True)
        reg = A.add(tx.ceiling_texture(rng, int(sx * 50), int(sy * 50), 50))
        ceil.quad(np.array([(0, 0, H), (sx, 0, H), (sx, sy, H), (0, sy, H)]), Fit(reg))
        return MeshPart.concat([bg, ceil.build()])

    # -- shelf units -----------------------------------------------------------
    def _plain_background(self, b: MeshBuilder) -> MeshPart:
        """Floor, walls and ceiling of low-contrast paint (mottled, few SIFT features), nothing on the walls."""
        rng, A = self.rng, self.atlas_builder
        sx, sy, H = self.size_x, self.size_y, self.cfg.height
        floor = A.add(tx.mottled(rng, int(sx * 40), int(sy * 40), (200, 194, 182), 0.03, blur=4.0))
        b.quad(_floor_quad(sx, sy), Fit(floor))
        for i, c in enumerate(_wall_quads(sx, sy, H)):
            base = WALL_COLOURS[i]
            length = float(np.linalg.norm(c[1] - c[0]))
            b.quad(c, Fit(A.add(tx.mottled(rng, int(length * 30), int(H * 30), base, 0.03, blur=4.0))))
        bg = b.build()
        ceil = MeshBuilder(A, flat=True)
        reg = A.add(tx.mottled(rng, int(sx * 20), int(sy * 20), (205, 205, 200), 0.02, blur=4.0))
        ceil.quad(np.array([(0, 0, H), (sx, 0, H), (sx, sy, H), (0, sy, H)]), Fit(reg))
        return MeshPart.concat([bg, ceil.build()])

    def _face_frame(self, face: ShelfFace) -> tuple[float, float]:
        """(yaw of products on that face, direction from the face plane into the shelf along y)."""
        return (math.pi if face.side > 0 else 0.0), -float(face.side)

    def _deal(self, label: str, rng: np.random.Generator) -> str:
        q = self._queues.setdefault(label, [])
        if not q:
            q.extend(self.by_label[label][i] for i in rng.permutation(len(self.by_label[label])))
        return q.pop()

    def _shelves(self) -> None:
        cfg, rng, prng, A = self.cfg, self.rng, self.plan_rng, self.atlas_builder
        strip_colors = ((250, 214, 60), (240, 240, 236), (120, 170, 230), (250, 190, 80), (200, 225, 120))
        for r, (y0, y1, double) in enumerate(self.runs):
            faces = [f for f in self.faces if f.run == r]
            for j in range(cfg.n_segments):
                x0 = self.x_start + j * cfg.seg_len
                x1 = x0 + cfg.seg_len
                xc = (x0 + x1) / 2
                b = MeshBuilder(A)
                for face in faces:
                    yaw, inward = self._face_frame(face)
                    y_back = face.y_face + inward * (SHELF_DEPTH + 0.03)
                    # back panel (divider) seen from the aisle
                    reg = A.add(tx.back_panel(rng, int(cfg.seg_len * 150), int(UNIT_HEIGHT * 150)))
                    b.box(np.array([xc, y_back + inward * 0.01, 0.0]), yaw, (cfg.seg_len, 0.02, UNIT_HEIGHT), {"front": Fit(reg), "top": Tile(self.t_metal, 200)})
                    # header sign with the category
                    color = tx.rand_color(rng, (0.6, 1.0), (0.35, 0.7))
                    sub = SUBCATEGORIES.get(face.category, ("GOODS",))
                    title = sub[(j + 2 * face.index) % len(sub)]
                    reg = A.add(tx.header_sign(rng, int(cfg.seg_len * 300), 80, title, f"{face.aisle + 1}{'ABCDEFGH'[face.index % 8]}-{j + 1:02d}", color, self.photos))
                    b.box(np.array([xc, y_back, UNIT_HEIGHT]), yaw, (cfg.seg_len, 0.03, 0.26), {"front": Fit(reg), "top": Tile(self.t_dark, 100), "left": Tile(self.t_dark, 100), "right": Tile(self.t_dark, 100)})
                    # uprights at both ends of the unit, in front of the back panel
                    for xe in (x0 + 0.02, x1 - 0.02):
                        b.box(np.array([xe, y_back - inward * 0.02, 0.0]), yaw, (0.04, 0.03, UNIT_HEIGHT), {k: Tile(self.t_metal, 200) for k in ("front", "left", "right")})
                    # kick plate
                    b.box(np.array([xc, face.y_face + inward * SHELF_DEPTH / 2, 0.0]), yaw, (cfg.seg_len - 0.02, SHELF_DEPTH, 0.05), {"front": Tile(self.t_dark, 100), "top": Tile(self.t_dark, 100)})
                    for bi, top in enumerate(BOARD_TOPS):
                        label = face.labels[(bi + j // 2) % len(face.labels)]
                        kind_w = max(self.catalogue[i].size[0] for i in self.by_label[label])
                        slot_w = kind_w + 0.03
                        n = max(1, int((cfg.seg_len - 0.08) / slot_w))
                        span = n * slot_w
                        centres = xc - span / 2 + slot_w * (np.arange(n) + 0.5)
                        if face.side < 0:
                            centres = centres[::-1]  # keep tags left-to-right as seen from the aisle
                        texel = 600.0
                        w_tex = int(cfg.seg_len * texel)
                        # price tags under each slot, left to right as seen from the aisle
                        tag_x = []
                        for c in centres:
                            u = (x1 - c) if face.side > 0 else (c - x0)
                            t0 = int((u - 0.045) * texel)
                            tag_x.append((max(0, t0), min(w_tex, t0 + int(0.09 * texel))))
                        strip_color = strip_colors[int(rng.integers(0, len(strip_colors)))]
                        reg = A.add(tx.price_strip(rng, w_tex, 32, sorted(tag_x), strip_color))
                        b.box(np.array([xc, face.y_face + inward * SHELF_DEPTH / 2, top - BOARD_THICK]), yaw, (cfg.seg_len - 0.02, SHELF_DEPTH, BOARD_THICK),
                              {"front": Fit(reg), "top": Tile(self.t_board, 100), "bottom": Tile(self.t_board, 100)})
                        # planogram: blocks of 2-4 facings per item, items dealt from a per-label queue so
                        # that (as in a real store) an item rarely shows up in two places
                        k = 0
                        while k < n:
                            item = self._deal(label, prng)
                            for _ in range(int(prng.integers(1, 3))):
                                if k >= n:
                                    break
                                sid = f"f{face.index}.u{j}.b{bi}.s{k}"
                                self.slots[sid] = Slot(
                                    sid, "shelf", np.array([centres[k], face.y_face + inward * 0.06, top]), yaw,
                                    width=slot_w, label=label, max_h=0.33, face=face.index,
                                )
                                self.planogram[sid] = item
                                k += 1
                # end panels of the run carry printed graphics, like real gondola ends
                for xe, first in ((x0, j == 0), (x1, j == cfg.n_segments - 1)):
                    if first:
                        art = Fit(A.add(tx.poster(rng, int((y1 - y0) * 200), int(UNIT_HEIGHT * 200), tx.poster_text(rng), self.photos)))
                        b.box(np.array([xe + (0.01 if xe == x0 else -0.01), (y0 + y1) / 2, 0.0]), 0.0, (0.02, y1 - y0, UNIT_HEIGHT),
                              {"left": art, "right": art, "top": Tile(self.t_metal, 200)})
                self.fixtures.append(Fixture("shelf unit", f"run{r}.unit{j}", b.build()))

    def _endcaps(self) -> None:
        rng, A = self.rng, self.atlas_builder
        for r, (y0, y1, double) in enumerate(self.runs):
            if not double:
                continue
            for end, (xb, sign) in enumerate(((self.x_start, -1.0), (self.x_end, +1.0))):
                yaw = -math.pi / 2 if sign < 0 else math.pi / 2  # front faces -x / +x
                yc = (y0 + y1) / 2
                width = y1 - y0
                b = MeshBuilder(A)
                reg = A.add(tx.back_panel(rng, int(width * 150), int(UNIT_HEIGHT * 150)))
                b.box(np.array([xb + sign * 0.01, yc, 0.0]), yaw, (width, 0.02, UNIT_HEIGHT), {"front": Fit(reg)})
                xf = xb + sign * SHELF_DEPTH  # board fronts
                b.box(np.array([xb + sign * SHELF_DEPTH / 2, yc, 0.0]), yaw, (width, SHELF_DEPTH, 0.05), {"front": Tile(self.t_dark, 100), "top": Tile(self.t_dark, 100)})
                for side in (-1, 1):  # side panels carry printed graphics (seen from the front/back areas)
                    art = Fit(A.add(tx.poster(rng, int(SHELF_DEPTH * 240), int(UNIT_HEIGHT * 240), tx.poster_text(rng), self.photos)))
                    b.box(np.array([xb + sign * SHELF_DEPTH / 2, yc + side * (width / 2 - 0.01), 0.0]), yaw, (0.02, SHELF_DEPTH, UNIT_HEIGHT),
                          {"left": art, "right": art, "top": Tile(self.t_metal, 200), "front": Tile(self.t_metal, 200)})
                slot_w = 0.235
                n = int((width - 0.06) / slot_w)
                for bi, top in enumerate(ENDCAP_TOPS):
                    tags = [(int((0.03 + k * slot_w + 0.07) * 600), int((0.03 + k * slot_w + 0.16) * 600)) for k in range(n)]
                    reg = A.add(tx.price_strip(rng, int(width * 600), 32, tags, (235, 60, 50)))
                    b.box(np.array([xb + sign * SHELF_DEPTH / 2, yc, top - BOARD_THICK]), yaw, (width - 0.04, SHELF_DEPTH, BOARD_THICK),
                          {"front": Fit(reg), "top": Tile(self.t_board, 100), "bottom": Tile(self.t_board, 100)})
                    for k in range(n):
                        # along the endcap, left-to-right as seen from the front
                        off = -width / 2 + 0.03 + (k + 0.5) * slot_w
                        ys = yc + sign * off
                        sid = f"endcap{r}.{end}.b{bi}.s{k}"
                        self.slots[sid] = Slot(sid, "endcap", np.array([xf - sign * 0.07, ys, top]), yaw, width=slot_w, max_h=0.42)
                self.fixtures.append(Fixture("shelf unit", f"endcap{r}.{end}", b.build()))
                s = MeshBuilder(A)
                slogan = ("SPECIAL OFFER", "HOT DEALS", "CLEARANCE", "BEST BUY")[(2 * r + end) % 4]
                reg = A.add(tx.sign_board(rng, 240, 80, [slogan, f"ALL {rng.integers(2, 5)} FOR {rng.integers(5, 10)}.00"], (215, 30, 40)))
                s.box(np.array([xb + sign * 0.12, yc, UNIT_HEIGHT + 0.03]), yaw, (min(0.9, width - 0.1), 0.03, 0.3),
                      {"front": Fit(reg), "back": Fit(reg), "top": Tile(self.t_dark, 100)})
                self.fixtures.append(Fixture("price sign", f"endcap{r}.{end}.sign", s.build()))

    def _signs(self) -> None:
        rng, A = self.rng, self.atlas_builder
        H = self.cfg.height
        for a in self.aisles:
            cats = " / ".join(dict.fromkeys(self.faces[f].category for f in a.faces))
            reg = A.add(tx.sign_board(rng, 300, 100, [f"AISLE {a.index + 1}", cats], (25, 55, 120)))
            b = MeshBuilder(A)
            xc = (self.x_start + self.x_end) / 2
            b.box(np.array([xc, a.y, H - 0.75]), math.pi / 2, (1.2, 0.04, 0.4), {"front": Fit(reg), "back": Fit(reg), "top": Tile(self.t_dark, 100), "bottom": Tile(self.t_dark, 100)})
            for dy in (-0.5, 0.5):  # hanging wires
                b.box(np.array([xc, a.y + dy, H - 0.35]), 0.0, (0.01, 0.01, 0.35), {k: Tile(self.t_dark, 100) for k in ("front", "back", "left", "right")})
            self.fixtures.append(Fixture("aisle sign", f"aisle{a.index}.sign", b.build()))
        # wall-mounted price boards on the back and front walls
        for k, (x, yaw) in enumerate(((0.02, math.pi / 2), (self.size_x - 0.02, -math.pi / 2))):
            y = self.size_y * (0.3 if k == 0 else 0.7)
            lines = ["LOW PRICES", "EVERY DAY"] if k == 0 else ["MEMBER PRICE", f"{rng.integers(1, 9)}.{rng.integers(10, 99)}"]
            reg = A.add(tx.sign_board(rng, 256, 128, lines, (240, 200, 30)))
            b = MeshBuilder(A)
            b.box(np.array([x, y, 1.35]), yaw, (1.0, 0.03, 0.5), {"front": Fit(reg), "left": Tile(self.t_dark, 100), "right": Tile(self.t_dark, 100), "top": Tile(self.t_dark, 100)})
            self.fixtures.append(Fixture("price sign", f"wall{k}.sign", b.build()))

    def _floor_places(self) -> None:
        """Display spots and parking bays in the front area (aisle objects stand anywhere along a face)."""
        cfg = self.cfg
        xd = self.size_x - 1.0
        ys = [a.y for a in self.aisles][: cfg.n_displays]
        for k, y in enumerate(ys):
            sid = f"display{k}"
            self.slots[sid] = Slot(sid, "display_spot", np.array([xd, y, 0.0]), -math.pi / 2)
        if cfg.n_aisles >= 2:
            yc = self.runs[1][0] / 2 + self.runs[1][1] / 2
        else:
            yc = self.aisles[0].y + 0.7
        for k in range(cfg.n_corral):
            y = yc + (k - (cfg.n_corral - 1) / 2) * 0.6
            sid = f"corral{k}"
            self.slots[sid] = Slot(sid, "corral", np.array([self.size_x - 0.65, y, 0.0]), 0.0)

    # -- movable things -----------------------------------------------------------
    def display_slots(self, spot: Slot) -> list[Slot]:
        out = []
        for i, dx in enumerate((-0.2, 0.0, 0.2)):
            for k, dy in enumerate((-0.17, 0.17)):
                p = spot.pos + np.array([dx, dy, 0.65])
                out.append(Slot(f"{spot.id}.s{i}{k}", "display", p, -math.pi / 2, width=0.19, max_h=0.5))
        return out

    def display_mesh(self, b: MeshBuilder, spot: Slot, variant: int) -> None:
        skirt = Fit(self.t_display_skirts[variant % len(self.t_display_skirts)])
        b.box(spot.pos, spot.yaw, (0.72, 0.72, 0.65), {"front": skirt, "back": skirt, "left": skirt, "right": skirt, "top": Tile(self.t_board, 100)})
        b.box(spot.pos + np.array([-0.3, 0, 0.65]), 0.0, (0.025, 0.025, 0.95), {k: Tile(self.t_metal, 200) for k in ("front", "back", "left", "right")})
        card = Fit(self.t_display_cards[variant % len(self.t_display_cards)])
        b.box(spot.pos + np.array([-0.3, 0, 1.45]), spot.yaw, (0.5, 0.02, 0.3), {"front": card, "back": card})

    def cart_mesh(self, b: MeshBuilder, pos: np.ndarray, yaw: float, variant: int = 0) -> None:
        """Shopping cart, length along its local x (handle at -x); wire basket open at the top."""
        R = rot_z(yaw)
        L, W, z0, z1 = 0.84, 0.54, 0.45, 0.95
        a, c = L / 2, W / 2
        wire = Tile(self.t_wire, 200)
        walls = {
            "side1": [(-a, -c, z0), (a, -c, z0), (a, -c, z1), (-a, -c, z1)],
            "side2": [(a, c, z0), (-a, c, z0), (-a, c, z1), (a, c, z1)],
            "back": [(-a, c, z0), (-a, -c, z0), (-a, -c, z1), (-a, c, z1)],
            "bottom": [(-a, c, z0), (a, c, z0), (a, -c, z0), (-a, -c, z0)],
            "rack": [(-a, c, 0.16), (a, c, 0.16), (a, -c, 0.16), (-a, -c, 0.16)],
        }
        for corners in walls.values():
            b.quad(np.asarray(corners) @ R.T + pos, wire)
        b.quad(np.array([(a, -c, z0), (a, c, z0), (a, c, z1), (a, -c, z1)]) @ R.T + pos, Fit(self.t_cart_fronts[variant % len(self.t_cart_fronts)]))
        red = Tile(self.t_red, 200)
        b.box(pos + R @ np.array([-a - 0.06, 0, 1.0]), yaw + math.pi / 2, (W, 0.04, 0.04), {k: red for k in ("front", "back", "top", "bottom")})
        dark = Tile(self.t_dark, 100)
        for sx in (-1, 1):
            for sy in (-1, 1):
                p = pos + R @ np.array([sx * (a - 0.05), sy * (c - 0.04), 0.0])
                b.box(p, yaw, (0.025, 0.025, z0), {k: Tile(self.t_metal, 200) for k in ("front", "back", "left", "right")})
                b.box(p, yaw, (0.08, 0.04, 0.09), {k: dark for k in ("front", "back", "left", "right", "top")})
            p = pos + R @ np.array([-a - 0.03, sx * (c - 0.03), z0])
            b.box(p, yaw, (0.025, 0.025, 0.56), {k: Tile(self.t_metal, 200) for k in ("front", "back", "left", "right")})

    def cart_item_poses(self, pos: np.ndarray, yaw: float, n: int, rng: np.random.Generator) -> list[tuple[np.ndarray, float]]:
        R = rot_z(yaw)
        out = []
        cells = [(x, y) for x in (-0.24, 0.0, 0.24) for y in (-0.13, 0.13)]
        for k in rng.permutation(len(cells))[:n]:
            x, y = cells[int(k)]
            out.append((pos + R @ np.array([x, y, 0.455]), yaw + float(rng.uniform(-0.6, 0.6))))
        return out

    def basket_mesh(self, b: MeshBuilder, pos: np.ndarray, yaw: float) -> None:
        R = rot_z(yaw)
        a, c, h = 0.23, 0.16, 0.24
        side = Tile(self.t_basket, 200)
        quads = [
            [(-a, -c, 0.01), (a, -c, 0.01), (a, -c, h), (-a, -c, h)],
            [(a, c, 0.01), (-a, c, 0.01), (-a, c, h), (a, c, h)],
            [(-a, c, 0.01), (-a, -c, 0.01), (-a, -c, h), (-a, c, h)],
            [(a, -c, 0.01), (a, c, 0.01), (a, c, h), (a, -c, h)],
            [(-a, c, 0.01), (a, c, 0.01), (a, -c, 0.01), (-a, -c, 0.01)],
        ]
        for q in quads:
            b.quad(np.asarray(q) @ R.T + pos, side)
        for sy in (-1, 1):  # handles folded down on the rims
            b.box(pos + R @ np.array([0, sy * (c - 0.01), h]), yaw, (0.3, 0.02, 0.02), {k: Tile(self.t_dark, 100) for k in ("front", "back", "top")})

    def basket_item_poses(self, pos: np.ndarray, yaw: float, n: int, rng: np.random.Generator) -> list[tuple[np.ndarray, float]]:
        R = rot_z(yaw)
        cells = [(-0.11, 0.0), (0.0, -0.05), (0.11, 0.04)]
        return [(pos + R @ np.array([x, y, 0.015]), yaw + float(rng.uniform(-0.3, 0.3))) for x, y in cells[:n]]

    def person_mesh(self, b: MeshBuilder, pos: np.ndarray, yaw: float, look: int) -> None:
        """A shopper made of boxes; ``look`` picks shirt, trousers and face."""
        R = rot_z(yaw)
        shirt = Tile(self.t_shirts[look % len(self.t_shirts)], 200)
        pants = Tile(self.t_pants[(look // 3) % len(self.t_pants)], 200)
        skin, hair = Tile(self.t_skin, 200), Tile(self.t_hair, 200)
        all6 = ("front", "back", "left", "right", "top", "bottom")
        for sx in (-0.1, 0.1):
            b.box(pos + R @ np.array([sx, 0, 0]), yaw, (0.16, 0.2, 0.86), {k: pants for k in all6})
        b.box(pos + R @ np.array([0, 0, 0.86]), yaw, (0.42, 0.24, 0.62), {k: shirt for k in all6})
        for sx in (-0.26, 0.26):
            b.box(pos + R @ np.array([sx, 0, 0.9]), yaw, (0.09, 0.11, 0.58), {k: shirt for k in all6})
        b.box(pos + R @ np.array([0, 0, 1.48]), yaw, (0.08, 0.08, 0.05), {k: skin for k in ("front", "back", "left", "right")})
        face = Fit(self.t_faces[look % len(self.t_faces)])
        b.box(pos + R @ np.array([0, 0, 1.53]), yaw, (0.18, 0.21, 0.24), {"front": face, "back": hair, "left": hair, "right": hair, "top": hair})

    def hand_pose(self, pos: np.ndarray, yaw: float) -> tuple[np.ndarray, float]:
        # Held beside the hip, outside the arm: visible whether the shopper faces the camera or not.
        R = rot_z(yaw)
        return pos + R @ np.array([0.36, 0.0, 0.8]), yaw


# ----------------------------------------------------------------------------- cameras


def look_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """cam_from_world rotation (OpenCV axes) for a camera looking along yaw/pitch (radians)."""
    f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    r = np.cross(f, np.array([0.0, 0.0, 1.0]))
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    if roll:
        c, s = math.cos(roll), math.sin(roll)
        r, d = c * r + s * d, -s * r + c * d
    return np.stack([r, d, f])


def pose_matrix(center: np.ndarray, yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    R = look_rotation(yaw, pitch, roll)
    return np.concatenate([R, (-R @ center)[:, None]], axis=1)


@dataclass
class PathKey:
    x: float
    y: float
    yaw: float  # degrees


def mapping_keys(store: Store, yaw_off: float = 35.0, turns: bool = True) -> list[list[PathKey]]:
    """Legs of the mapping walk: each aisle down and back (looking at one face each way), turns between.

    Front turns are a loop into the front area that turns the view through 180 degrees towards
    the middle of the store (counter-clockwise for aisles in the lower half, clockwise in the
    upper half), so the turning views face displays, parking bays and endcaps rather than a
    bare side wall. Back turns orbit the endcap between two aisles at a safe distance.
    """
    xs, xe = store.x_start, store.x_end
    mid = store.size_y / 2
    legs: list[list[PathKey]] = []
    if not turns:  # each aisle down and back without the turns (tiny stores: every view on shelves)
        for a in store.aisles:  # stop short of the end each pass looks towards
            legs.append([PathKey(xs + 0.3, a.y, -yaw_off), PathKey(xe - 0.6, a.y, -yaw_off)])
            legs.append([PathKey(xe - 0.3, a.y, 180.0 - yaw_off), PathKey(xs + 0.9, a.y, 180.0 - yaw_off)])
        return legs
    for i, a in enumerate(store.aisles):
        y = a.y
        legs.append([PathKey(xs + 0.3, y, -yaw_off), PathKey(xe - 0.3, y, -yaw_off)])  # east, faces lower-y shelf
        sigma = 1.0 if y <= mid + 1e-6 else -1.0  # +1: counter-clockwise
        # an elliptic loop (1.2 m x 0.9 m) so that the camera translates while it turns: a turn on
        # the spot has no parallax and COLMAP cannot triangulate what it newly sees
        turn = []
        for s in np.linspace(0.0, 1.0, 13):
            phi = math.pi + sigma * 2.0 * math.pi * s
            turn.append(PathKey(xe + 0.3 + 0.6 * math.cos(phi), y + 0.45 * math.sin(phi), -yaw_off + sigma * 180.0 * s))
        legs.append(turn)
        end_yaw = -yaw_off + sigma * 180.0
        legs.append([PathKey(xe - 0.3, y, end_yaw), PathKey(xs + 0.3, y, end_yaw)])  # west, faces higher-y shelf
        if i + 1 < len(store.aisles):
            y2 = store.aisles[i + 1].y
            cx, cy, r = xs + 0.3, (y + y2) / 2, (y2 - y) / 2
            orbit = []
            for th in np.linspace(-90.0, -270.0, 9):
                t = math.radians(th)
                orbit.append(PathKey(cx + r * math.cos(t), cy + r * math.sin(t), th - 90.0 - yaw_off))  # looks ahead and inwards
            legs.append(orbit)
    return legs


def sample_path(legs: list[list[PathKey]], n: int, rot_weight: float = 2.0, connect: bool = True) -> np.ndarray:
    """n samples (x, y, yaw_deg) spaced evenly by distance + rot_weight * turned angle (radians).

    ``connect=False``: the legs are separate walks; frames are shared out in proportion to
    their lengths and nothing is interpolated between the end of one leg and the next.
    """
    if not connect:
        costs = [_leg_cost(leg, rot_weight) for leg in legs]
        counts = np.maximum(2, np.round(n * np.array(costs) / sum(costs)).astype(int))
        while counts.sum() > n:
            counts[int(np.argmax(counts))] -= 1
        while counts.sum() < n:
            counts[int(np.argmin(counts))] += 1
        return np.concatenate([sample_path([leg], int(k), rot_weight) for leg, k in zip(legs, counts)])
    P = np.array([(k.x, k.y, k.yaw) for leg in legs for k in leg], np.float64)
    P[:, 2] = np.rad2deg(np.unwrap(np.deg2rad(P[:, 2])))
    keep = np.concatenate([[True], np.abs(np.diff(P, axis=0)).max(axis=1) > 1e-9])
    P = P[keep]
    seg = np.hypot(np.diff(P[:, 0]), np.diff(P[:, 1])) + rot_weight * np.abs(np.deg2rad(np.diff(P[:, 2])))
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, P[:, i]) for i in range(3)], axis=1)


def _leg_cost(leg: list[PathKey], rot_weight: float) -> float:
    P = np.array([(k.x, k.y, k.yaw) for k in leg], np.float64)
    return float((np.hypot(np.diff(P[:, 0]), np.diff(P[:, 1])) + rot_weight * np.abs(np.deg2rad(np.diff(P[:, 2])))).sum())
