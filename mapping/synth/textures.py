"""Textures of the synthetic store: real photographs + printed labels, packed in a mip-mapped atlas.

Every texture is built from the photographs that ship inside the scikit-image wheel
(``skimage/data/*.png|jpg``, read from the package directory with ``skimage.io.imread``;
never through a fetcher) plus text, price tags and barcode-like stripes printed with
``cv2.putText``/``cv2.rectangle``, so SIFT finds real structure on products, shelves,
floor and walls.

The atlas stores every texture as a *region*; mesh triangles carry region-local texel
coordinates (x right, y down, in level-0 texels) which are sampled with trilinear
mip-mapping (box-filtered levels, so the minified texture does not alias into unstable
SIFT features). A region either wraps (tiled floors, metal, walls) or clamps (labels).
"""
from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

# Photos that are inside the scikit-image wheel (no download needed).
COLOR_PHOTOS = (
    "astronaut.png",
    "chelsea.png",
    "coffee.png",
    "rocket.jpg",
    "motorcycle_left.png",
    "hubble_deep_field.jpg",
    "retina.jpg",
    "ihc.png",
    "logo.png",
)
GRAY_PHOTOS = (
    "camera.png",
    "coins.png",
    "horse.png",
    "moon.png",
    "brick.png",
    "gravel.png",
    "grass.png",
    "page.png",
    "text.png",
    "clock_motion.png",
)
FONTS = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_COMPLEX)
ALIGN = 8  # region sizes/positions are multiples of 2**(MIP_LEVELS-1) so box-filtered mips never mix regions
MIP_LEVELS = 4

_SYLLABLES = (
    "ka", "lo", "mi", "ra", "ve", "no", "su", "ta", "bri", "cor", "del", "fa", "gra", "hol", "ju",
    "ki", "lu", "mar", "nor", "pe", "qui", "ros", "sol", "tri", "ul", "vi", "wen", "xa", "yo", "zen",
)


def skimage_data_dir() -> Path:
    """The ``data`` folder inside the installed scikit-image package (without importing it)."""
    spec = importlib.util.find_spec("skimage")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("scikit-image is not installed; `pip install scikit-image` (it ships the photos)")
    return Path(list(spec.submodule_search_locations)[0]) / "data"


@lru_cache(maxsize=None)
def load_photo(name: str) -> np.ndarray:
    """RGB uint8 photo from skimage's bundled data (alpha composited on white)."""
    import skimage.io

    path = skimage_data_dir() / name
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: missing; the synthetic store needs the photos bundled in the scikit-image wheel"
        )
    a = np.asarray(skimage.io.imread(str(path)))
    if a.dtype != np.uint8:
        a = (a / max(1, a.max()) * 255).astype(np.uint8)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.shape[2] == 4:
        alpha = a[..., 3:4].astype(np.float32) / 255.0
        a = (a[..., :3] * alpha + 255.0 * (1 - alpha)).astype(np.uint8)
    a = np.ascontiguousarray(a[..., :3])
    a.setflags(write=False)
    return a


# ----------------------------------------------------------------------------- drawing helpers


def rand_color(rng: np.random.Generator, sat: tuple[float, float] = (0.5, 1.0), val: tuple[float, float] = (0.45, 0.95)) -> tuple[int, int, int]:
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(*sat) * 255, rng.uniform(*val) * 255]]], np.uint8)
    r, g, b = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0]
    return int(r), int(g), int(b)


def contrast_color(c: tuple[int, int, int]) -> tuple[int, int, int]:
    lum = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
    return (20, 20, 20) if lum > 140 else (250, 250, 245)


def shade_color(c: tuple[int, int, int], f: float) -> tuple[int, int, int]:
    return tuple(int(np.clip(v * f, 0, 255)) for v in c)  # type: ignore[return-value]


def brand_name(rng: np.random.Generator) -> str:
    n = int(rng.integers(2, 4))
    return "".join(_SYLLABLES[int(i)] for i in rng.integers(0, len(_SYLLABLES), n)).upper()


def photo_crop(rng: np.random.Generator, w: int, h: int, name: str | None = None, tint: tuple[int, int, int] | None = None, native: bool = True) -> np.ndarray:
    """A random crop of a bundled photo resized to w x h (gray photos tinted).

    ``native``: the crop is taken at (about) the photo's own scale, so two crops of the same
    photo rarely share content (a downscaled whole photo would repeat the same SIFT features
    on every surface printed with it); it is mirrored at random for the same reason.
    """
    if name is None:
        pool = COLOR_PHOTOS + GRAY_PHOTOS[:4]
        name = pool[int(rng.integers(0, len(pool)))]
    img = load_photo(name)
    H, W = img.shape[:2]
    aspect = w / h
    if native:
        s = rng.uniform(1.0, 1.6)
        cw, ch = int(w * s), int(h * s)
        if cw > W or ch > H:
            f = min(W / cw, H / ch)
            cw, ch = int(cw * f), int(ch * f)
    else:
        frac = rng.uniform(0.35, 0.9)
        ch = int(min(H, W / aspect) * frac)
        cw = int(ch * aspect)
    ch, cw = max(ch, 8), max(cw, 8)
    y0 = int(rng.integers(0, max(1, H - ch + 1)))
    x0 = int(rng.integers(0, max(1, W - cw + 1)))
    crop = cv2.resize(img[y0 : y0 + ch, x0 : x0 + cw], (w, h), interpolation=cv2.INTER_AREA)
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    if tint is None and name in GRAY_PHOTOS:
        tint = rand_color(rng, (0.3, 0.8), (0.7, 1.0))
    if tint is not None:
        g = crop.astype(np.float32).mean(axis=2, keepdims=True) / 255.0
        crop = (g * np.array(tint, np.float32)[None, None] + (1 - g) * 25).astype(np.uint8)
    return crop


class PhotoDealer:
    """Hands out distinct photo patches: grid cells of the bundled photos with enough texture,
    shuffled, each given out once per round (mirrored in odd rounds), so no two printed
    surfaces carry the same picture."""

    SOURCES = COLOR_PHOTOS + ("camera.png", "coins.png", "horse.png", "moon.png", "gravel.png", "grass.png", "clock_motion.png")

    def __init__(self, rng: np.random.Generator, cell: int = 96, min_std: float = 22.0):
        self.rng = rng
        self.cell = cell
        cells = []
        for name in self.SOURCES:
            img = load_photo(name)
            H, W = img.shape[:2]
            for y in range(0, H - cell + 1, cell):
                for x in range(0, W - cell + 1, cell):
                    if img[y : y + cell, x : x + cell].mean(axis=2).std() > min_std:
                        cells.append((name, x, y))
        self.cells = cells
        self.queue: list[tuple[str, int, int]] = []
        self.round = -1

    def take(self, w: int, h: int) -> np.ndarray:
        """A w x h RGB patch (gray sources tinted)."""
        if not self.queue:
            self.round += 1
            self.queue = [self.cells[i] for i in self.rng.permutation(len(self.cells))]
        name, x, y = self.queue.pop()
        c = self.cell
        aspect = w / h
        cw, ch = (c, int(c / aspect)) if aspect >= 1 else (int(c * aspect), c)
        cw, ch = max(cw, 4), max(ch, 4)
        ox, oy = int(self.rng.integers(0, c - cw + 1)), int(self.rng.integers(0, c - ch + 1))
        patch = load_photo(name)[y + oy : y + oy + ch, x + ox : x + ox + cw]
        if self.round % 2 == 1:
            patch = patch[:, ::-1]
        out = cv2.resize(patch, (w, h), interpolation=cv2.INTER_AREA if cw > w else cv2.INTER_CUBIC)
        if name not in COLOR_PHOTOS:
            tint = np.array(rand_color(self.rng, (0.4, 0.9), (0.7, 1.0)), np.float32)
            g = out.astype(np.float32).mean(axis=2, keepdims=True) / 255.0
            out = (g * tint[None, None] + (1 - g) * 25).astype(np.uint8)
        return out


def collage(photos: PhotoDealer, w: int, h: int, cell: int = 110) -> np.ndarray:
    """A large print made of several distinct photo cells at about their native scale (sharp, unique)."""
    nx, ny = max(1, round(w / cell)), max(1, round(h / cell))
    xs = np.linspace(0, w, nx + 1).astype(int)
    ys = np.linspace(0, h, ny + 1).astype(int)
    out = np.full((h, w, 3), 245, np.uint8)
    for j in range(ny):
        for i in range(nx):
            x0, x1, y0, y1 = xs[i], xs[i + 1], ys[j], ys[j + 1]
            gap = 1 if nx * ny > 1 else 0
            out[y0 + gap : y1 - gap, x0 + gap : x1 - gap] = photos.take(x1 - x0 - 2 * gap, y1 - y0 - 2 * gap)
    return out


def fit_text(
    img: np.ndarray,
    text: str,
    box: tuple[int, int, int, int],
    color: tuple[int, int, int],
    font: int = cv2.FONT_HERSHEY_DUPLEX,
    thickness: int = 1,
    align: str = "center",
) -> None:
    """Print ``text`` as large as fits into box (x0, y0, x1, y1), in place."""
    x0, y0, x1, y1 = box
    bw, bh = max(1, x1 - x0), max(1, y1 - y0)
    (tw, th), base = cv2.getTextSize(text, font, 1.0, thickness)
    scale = min(bw / max(tw, 1), bh / max(th + base, 1))
    if scale <= 0.12:
        return
    thick = max(1, int(round(thickness * scale))) if thickness > 1 else 1
    (tw, th), base = cv2.getTextSize(text, font, scale, thick)
    x = x0 + (bw - tw) // 2 if align == "center" else x0
    y = y0 + (bh + th - base) // 2 + base // 2
    cv2.putText(img, text, (int(x), int(y)), font, scale, color, thick, cv2.LINE_AA)


def barcode(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """White patch with random black bars and digits: barcode-like stripes."""
    img = np.full((h, w, 3), 250, np.uint8)
    x = 2
    bar_h = int(h * 0.72)
    while x < w - 3:
        bw = int(rng.integers(1, 4))
        if rng.random() < 0.55:
            img[1:bar_h, x : x + bw] = 15
        x += bw + int(rng.integers(1, 3))
    digits = "".join(str(int(d)) for d in rng.integers(0, 10, 12))
    fit_text(img, digits, (1, bar_h, w - 1, h), (15, 15, 15), cv2.FONT_HERSHEY_SIMPLEX)
    return img


def mottled(rng: np.random.Generator, w: int, h: int, base: tuple[int, int, int], amp: float, source: str = "gravel.png", blur: float = 3.0) -> np.ndarray:
    """A flat colour with low-contrast texture from a photo (paint, plastic, concrete)."""
    g = photo_crop(rng, w, h, source, tint=(255, 255, 255)).astype(np.float32).mean(axis=2)
    if blur > 0:
        g = cv2.GaussianBlur(g, (0, 0), blur)
    g = (g - g.mean()) / (g.std() + 1e-6)
    out = np.array(base, np.float32)[None, None] * (1 + amp * g[..., None])
    return np.clip(out, 0, 255).astype(np.uint8)


def round_up(v: float, a: int = ALIGN) -> int:
    return max(a, int(np.ceil(v / a)) * a)


def text_block(rng: np.random.Generator, img: np.ndarray, box: tuple[int, int, int, int], color: tuple[int, int, int], rows: int) -> None:
    """Rows of small pseudo-text (ingredients, nutrition table)."""
    x0, y0, x1, y1 = box
    rh = (y1 - y0) / max(rows, 1)
    for r in range(rows):
        words = " ".join(brand_name(rng).lower()[: int(rng.integers(3, 7))] for _ in range(4))
        fit_text(img, words, (x0, int(y0 + r * rh), x1, int(y0 + (r + 1) * rh)), color, cv2.FONT_HERSHEY_SIMPLEX, align="left")


# ----------------------------------------------------------------------------- atlas


@dataclass
class Atlas:
    """Mip-mapped texture atlas; ``table[i] = (x0, y0, w, h, wrap)`` in level-0 texels.

    Every region is stored with a PAD-texel border (a wrapped copy for tiling regions,
    the replicated edge otherwise), so bilinear taps at any mip level never reach into a
    neighbouring region; sampling is ``cv2.remap`` per mip level, blended by LOD.
    """

    levels: list[np.ndarray]  # (H_l, W_l, 3) uint8
    table: np.ndarray  # (n, 5) float32: inner x0, y0, w, h, wrap

    def sample(self, region: np.ndarray, u: np.ndarray, v: np.ndarray, lod: np.ndarray) -> np.ndarray:
        """Trilinear lookup; region ids, region-local texel coords u, v and lod are (H, W) -> (H, W, 3) float32."""
        R = self.table[region]
        w, h, wrap = R[..., 2], R[..., 3], R[..., 4] > 0
        uu = np.where(wrap, np.mod(u, w), np.clip(u, 0, w))
        vv = np.where(wrap, np.mod(v, h), np.clip(v, 0, h))
        X = R[..., 0] + uu
        Y = R[..., 1] + vv
        lod = np.clip(lod, 0.0, len(self.levels) - 1.0).astype(np.float32)
        out = np.zeros(lod.shape + (3,), np.float32)
        lo, hi = int(np.floor(lod.min())), int(np.ceil(lod.max()))
        for L in range(lo, hi + 1):
            wgt = np.maximum(0.0, 1.0 - np.abs(lod - L))
            if not wgt.any():
                continue
            s = np.float32(2.0**-L)
            smp = cv2.remap(self.levels[L], X * s - 0.5, Y * s - 0.5, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            out += smp.astype(np.float32) * wgt[..., None]
        return out


PAD = ALIGN  # texels of border around every region (>= 1 texel at the coarsest level)


class AtlasBuilder:
    """Collects textures, then shelf-packs them into one atlas with box-filtered mip levels."""

    def __init__(self, width: int = 4096):
        self.width = width
        self.images: list[np.ndarray] = []
        self.wrap: list[bool] = []

    def add(self, img: np.ndarray, wrap: bool = False) -> int:
        """Register an RGB uint8 texture (resized to multiples of ALIGN); returns its region id."""
        h, w = img.shape[:2]
        W, H = min(round_up(w), self.width - 2 * PAD), round_up(h)
        if (W, H) != (w, h):
            img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA if W * H < w * h else cv2.INTER_LINEAR)
        self.images.append(np.ascontiguousarray(img[..., :3], dtype=np.uint8))
        self.wrap.append(wrap)
        return len(self.images) - 1

    def size(self, region: int) -> tuple[int, int]:
        """(w, h) in level-0 texels of a registered region."""
        h, w = self.images[region].shape[:2]
        return w, h

    def build(self) -> Atlas:
        order = sorted(range(len(self.images)), key=lambda i: (-self.images[i].shape[0], i))
        table = np.zeros((len(self.images), 5), np.float32)
        blocks = {}
        x = y = row_h = 0
        for i in order:
            h, w = self.images[i].shape[:2]
            bw, bh = w + 2 * PAD, h + 2 * PAD
            if x + bw > self.width:
                x, y = 0, y + row_h
                row_h = 0
            blocks[i] = (x, y)
            table[i] = (x + PAD, y + PAD, w, h, float(self.wrap[i]))
            x += bw
            row_h = max(row_h, bh)
        H = round_up(y + row_h)
        base = np.zeros((H, self.width, 3), np.uint8)
        for i, (bx, by) in blocks.items():
            img = self.images[i]
            border = cv2.BORDER_WRAP if self.wrap[i] else cv2.BORDER_REPLICATE
            block = cv2.copyMakeBorder(img, PAD, PAD, PAD, PAD, border)
            base[by : by + block.shape[0], bx : bx + block.shape[1]] = block
        levels = [base]
        for _ in range(1, MIP_LEVELS):
            p = levels[-1].astype(np.float32)
            p = 0.25 * (p[0::2, 0::2] + p[1::2, 0::2] + p[0::2, 1::2] + p[1::2, 1::2])
            levels.append(np.ascontiguousarray(np.round(p).astype(np.uint8)))
        return Atlas(levels=levels, table=table)


# ----------------------------------------------------------------------------- product artwork


@dataclass
class ProductArt:
    """Printed faces of one catalogue item (RGB images, region ids filled when registered)."""

    front: np.ndarray
    back: np.ndarray
    side: np.ndarray
    top: np.ndarray


def product_box_art(rng: np.random.Generator, size_px: tuple[int, int, int], brand: str, name: str, color: tuple[int, int, int], photos: PhotoDealer) -> ProductArt:
    """Box artwork: front (w x h), back (w x h), side (d x h), top (w x d) in texels."""
    w, d, h = size_px
    ink = contrast_color(color)
    accent = rand_color(rng)
    front = mottled(rng, w, h, color, 0.05)
    font = FONTS[int(rng.integers(0, len(FONTS)))]
    if h >= w:  # tall box: band, photo, name, weight
        band = (0, 0, w, int(0.22 * h))
        front[band[1] : band[3]] = shade_color(color, 0.6)
        fit_text(front, brand, (3, 2, w - 3, band[3] - 2), contrast_color(shade_color(color, 0.6)), font, 2)
        py0, py1 = int(0.26 * h), int(0.70 * h)
        px0, px1 = int(0.08 * w), int(0.92 * w)
        front[py0:py1, px0:px1] = photos.take(px1 - px0, py1 - py0)
        cv2.rectangle(front, (px0, py0), (px1 - 1, py1 - 1), accent, 2)
        fit_text(front, name, (3, int(0.72 * h), w - 3, int(0.86 * h)), ink, font, 1)
        fit_text(front, f"{int(rng.integers(2, 20)) * 50} g", (3, int(0.88 * h), w // 2, h - 2), ink, cv2.FONT_HERSHEY_SIMPLEX)
        cv2.circle(front, (int(0.78 * w), int(0.92 * h)), max(3, h // 22), accent, -1)
    else:  # wide box: photo on the left, text on the right
        px1 = int(0.48 * w)
        front[3 : h - 3, 3:px1] = photos.take(px1 - 3, h - 6)
        cv2.rectangle(front, (3, 3), (px1, h - 4), accent, 2)
        fit_text(front, brand, (px1 + 3, 2, w - 2, int(0.45 * h)), ink, font, 2)
        fit_text(front, name, (px1 + 3, int(0.5 * h), w - 2, int(0.78 * h)), ink, font, 1)
        fit_text(front, f"{int(rng.integers(2, 20)) * 25} g", (px1 + 3, int(0.8 * h), w - 2, h - 2), ink, cv2.FONT_HERSHEY_SIMPLEX)
    back = mottled(rng, w, h, shade_color(color, 1.1), 0.04)
    cv2.rectangle(back, (3, 3), (w - 4, int(0.62 * h)), (245, 245, 240), -1)
    text_block(rng, back, (5, 5, w - 5, int(0.6 * h)), (30, 30, 30), max(3, h // 14))
    bh = max(10, int(0.22 * h))
    bw = max(16, int(0.6 * w))
    back[h - bh - 3 : h - 3, 3 : 3 + bw] = barcode(rng, bw, bh)
    side = mottled(rng, max(d, 8), h, shade_color(color, 0.85), 0.05)
    rot = np.ascontiguousarray(np.rot90(side, 1))  # print along the long edge, like real boxes
    fit_text(rot, brand, (2, 1, rot.shape[1] - 2, rot.shape[0] - 1), ink, font, 1)
    side = np.ascontiguousarray(np.rot90(rot, -1))
    top = mottled(rng, w, max(d, 8), shade_color(color, 0.9), 0.05)
    fit_text(top, brand, (2, 1, w - 2, top.shape[0] - 1), ink, cv2.FONT_HERSHEY_SIMPLEX)
    return ProductArt(front, back, side, top)


def product_can_art(rng: np.random.Generator, size_px: tuple[int, int, int], brand: str, name: str, color: tuple[int, int, int], photos: PhotoDealer, metal: bool) -> ProductArt:
    """Cylinder artwork: wrap-around label (circumference x h) and a cap (2r x 2r)."""
    circ, cap, h = size_px
    ink = contrast_color(color)
    label = mottled(rng, circ, h, color, 0.05)
    font = FONTS[int(rng.integers(0, len(FONTS)))]
    c = circ // 2  # u = circ/2 faces the aisle
    pw = int(min(circ * 0.4, h * 1.1))
    py0, py1 = int(0.30 * h), int(0.72 * h)
    label[py0:py1, c - pw // 2 : c + pw // 2] = photos.take(2 * (pw // 2), py1 - py0)
    band = shade_color(color, 0.55)
    label[: int(0.26 * h)] = band
    fit_text(label, brand, (c - pw // 2 - 6, 1, c + pw // 2 + 6, int(0.26 * h) - 1), contrast_color(band), font, 2)
    fit_text(label, name, (c - pw // 2 - 4, int(0.74 * h), c + pw // 2 + 4, int(0.9 * h)), ink, font, 1)
    bw = max(16, circ // 5)
    bh = max(10, h // 4)
    label[h - bh - 2 : h - 2, 2 : 2 + bw] = barcode(rng, bw, bh)
    text_block(rng, label, (c + pw // 2 + 4, int(0.3 * h), circ - 4, int(0.9 * h)), ink, 4)
    if metal:
        top = mottled(rng, cap, cap, (185, 185, 190), 0.12, "coins.png", blur=0.8)
        cv2.circle(top, (cap // 2, cap // 2), cap // 2 - 2, (120, 120, 125), 1)
        cv2.circle(top, (cap // 2, cap // 2), cap // 3, (150, 150, 155), 1)
    else:
        lid = rand_color(rng, (0.4, 0.9), (0.3, 0.8))
        top = mottled(rng, cap, cap, lid, 0.08)
        fit_text(top, brand, (2, cap // 3, cap - 2, 2 * cap // 3), contrast_color(lid), font)
    return ProductArt(label, label, label, top)


# ----------------------------------------------------------------------------- store artwork


def floor_texture(rng: np.random.Generator, w: int, h: int, tile_px: int) -> np.ndarray:
    """Unique floor: each tile a tinted crop of gravel/brick/moon, dark grout, scuffs."""
    img = np.zeros((h, w, 3), np.uint8)
    sources = ("gravel.png", "moon.png", "brick.png", "grass.png")
    for ty in range(0, h, tile_px):
        for tx in range(0, w, tile_px):
            th, tw = min(tile_px, h - ty), min(tile_px, w - tx)
            src = sources[int(rng.integers(0, len(sources)))]
            tint = shade_color((218, 206, 188), rng.uniform(0.8, 1.05))
            tile = photo_crop(rng, tw, th, src, tint=tint).astype(np.float32)
            tile = 0.55 * tile + 0.45 * np.array(tint, np.float32)
            img[ty : ty + th, tx : tx + tw] = np.clip(tile, 0, 255).astype(np.uint8)
    # grout barely darker than the tiles: a high-contrast grid repeats the same corner everywhere
    for t in range(0, max(w, h), tile_px):
        cv2.line(img, (t, 0), (t, h - 1), (170, 162, 150), 1)
        cv2.line(img, (0, t), (w - 1, t), (170, 162, 150), 1)
    for _ in range(int(w * h / 4000)):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.ellipse(img, c, (int(rng.integers(2, 9)), int(rng.integers(1, 4))), float(rng.uniform(0, 180)), 0, 360, shade_color((150, 140, 125), rng.uniform(0.6, 1.0)), -1)
    return img


def ceiling_texture(rng: np.random.Generator, w: int, h: int, px_per_m: float) -> np.ndarray:
    img = mottled(rng, w, h, (205, 205, 200), 0.04)
    step = int(0.6 * px_per_m)
    for t in range(0, max(w, h), step):
        cv2.line(img, (t, 0), (t, h - 1), (188, 188, 183), 1)
        cv2.line(img, (0, t), (w - 1, t), (188, 188, 183), 1)
    for ty in range(step, h - step, 3 * step):
        for tx in range(step, w - 2 * step, 4 * step):
            lit = shade_color((252, 252, 248), rng.uniform(0.8, 1.0))
            cv2.rectangle(img, (tx + 2, ty + 2), (tx + 2 * step - 2, ty + step - 2), lit, -1)
    for _ in range(int(w * h / 3000)):
        x, y = int(rng.integers(0, w - step)), int(rng.integers(0, h - step))
        cv2.rectangle(img, (x, y), (x + step // 2, y + step // 2), (120, 120, 120), 1)
    return img


def wall_texture(rng: np.random.Generator, w: int, h: int, base: tuple[int, int, int], px_per_m: float) -> np.ndarray:
    """Painted wall with a tiled wainscot (0.12-0.95 m), a colour stripe and a dark skirting."""
    img = mottled(rng, w, h, base, 0.05, "brick.png", blur=1.0)
    y_top = int(h - 0.95 * px_per_m)
    y_skirt = int(h - 0.12 * px_per_m)
    tile = int(0.2 * px_per_m)
    for ty in range(y_top, y_skirt, tile):
        for tx_ in range(0, w, tile):
            c = shade_color((225, 222, 214), rng.uniform(0.82, 1.02))
            patch = photo_crop(rng, min(tile, w - tx_), min(tile, y_skirt - ty), "gravel.png", tint=c)
            img[ty : ty + patch.shape[0], tx_ : tx_ + patch.shape[1]] = (0.35 * patch + 0.65 * np.array(c)).astype(np.uint8)
    for ty in range(y_top, y_skirt, tile):
        cv2.line(img, (0, ty), (w - 1, ty), (190, 188, 182), 1)
    for tx_ in range(0, w, tile):
        cv2.line(img, (tx_, y_top), (tx_, y_skirt), (190, 188, 182), 1)
    img[y_top - int(0.1 * px_per_m) : y_top] = shade_color(base, 0.55)
    img[y_skirt:] = (70, 70, 72)
    return img


POSTER_TEXTS = (
    "FRESH EVERY DAY", "SAVE 30%", "NEW ARRIVALS", "LOCAL FARMS", "BAKERY", "ORGANIC",
    "BUY 2 GET 1", "WEEKLY DEALS", "COFFEE BAR", "SEASON SALE", "THANK YOU", "MEMBERS CLUB",
)


def poster_text(rng: np.random.Generator) -> str:
    """A slogan that no other poster in the store carries."""
    word = POSTER_TEXTS[int(rng.integers(0, len(POSTER_TEXTS)))]
    extra = ("NOW", "TODAY", f"{int(rng.integers(10, 60))}%", brand_name(rng)[:6], f"FROM {int(rng.integers(1, 9))}.{int(rng.integers(10, 99))}")
    return f"{word} {extra[int(rng.integers(0, len(extra)))]}"


def poster(rng: np.random.Generator, w: int, h: int, text: str, photos: PhotoDealer) -> np.ndarray:
    color = rand_color(rng)
    img = np.full((h, w, 3), color, np.uint8)
    m = max(4, w // 30)
    split = int(0.64 * h)
    img[m:split, m : w - m] = collage(photos, w - 2 * m, split - m)
    fit_text(img, text, (m, split + 2, w - m, h - m), contrast_color(color), FONTS[int(rng.integers(0, 4))], 3)
    return img


def sign_board(rng: np.random.Generator, w: int, h: int, lines: list[str], color: tuple[int, int, int]) -> np.ndarray:
    img = np.full((h, w, 3), color, np.uint8)
    ink = contrast_color(color)
    cv2.rectangle(img, (2, 2), (w - 3, h - 3), ink, 2)
    n = len(lines)
    for i, s in enumerate(lines):
        y0 = int(h * (0.08 + 0.84 * i / n))
        y1 = int(h * (0.08 + 0.84 * (i + 1) / n))
        fit_text(img, s, (int(0.05 * w), y0, int(0.95 * w), y1), ink, cv2.FONT_HERSHEY_DUPLEX, 2 if i == 0 else 1)
    return img


def header_sign(rng: np.random.Generator, w: int, h: int, title: str, sub: str, color: tuple[int, int, int], photos: PhotoDealer) -> np.ndarray:
    """Shelf-unit header: sub-category, bay code and a photo banner, different on every unit."""
    img = np.full((h, w, 3), color, np.uint8)
    ink = contrast_color(color)
    pw = int(0.3 * w)
    side = int(rng.integers(0, 2))
    px0 = 4 if side == 0 else w - pw - 4
    img[4 : h - 4, px0 : px0 + pw] = photos.take(pw, h - 8)
    tx0 = pw + 10 if side == 0 else 6
    tx1 = w - 6 if side == 0 else w - pw - 10
    fit_text(img, title, (tx0, 4, tx1, int(0.62 * h)), ink, FONTS[int(rng.integers(0, len(FONTS)))], 2)
    fit_text(img, sub, (tx0, int(0.64 * h), tx1, h - 4), ink, cv2.FONT_HERSHEY_SIMPLEX, 1)
    return img


TAG_COLORS = ((250, 250, 245), (255, 236, 150), (255, 205, 210), (205, 240, 205), (210, 225, 255), (255, 215, 170))


def price_strip(rng: np.random.Generator, w: int, h: int, tag_x: list[tuple[int, int]], color: tuple[int, int, int]) -> np.ndarray:
    """Shelf-edge strip with one price tag per slot (x ranges in texels).

    Tags vary in colour, width, font and flags: identical tag corners all along the store
    would give COLMAP thousands of look-alike features.
    """
    img = mottled(rng, w, h, color, 0.04)
    for x0, x1 in tag_x:
        shrink = int(rng.integers(0, max(1, (x1 - x0) // 5)))
        x0, x1 = x0 + shrink // 2, x1 - (shrink - shrink // 2)
        tw = x1 - x0
        tag = TAG_COLORS[int(rng.integers(0, len(TAG_COLORS)))]
        y0 = int(rng.integers(1, 4))
        cv2.rectangle(img, (x0, y0), (x1 - 1, h - 2), tag, -1)
        font = FONTS[int(rng.integers(0, len(FONTS)))]
        price = f"{rng.integers(0, 9)}.{rng.integers(0, 99):02d}"
        fit_text(img, price, (x0 + 2, y0, x0 + int(0.62 * tw), int(0.72 * h)), (20, 20, 20), font, 2)
        code = brand_name(rng)[:5] + str(int(rng.integers(10, 99)))
        fit_text(img, code, (x0 + 2, int(0.7 * h), x0 + int(0.62 * tw), h - 2), (60, 60, 60), cv2.FONT_HERSHEY_SIMPLEX)
        bw = max(8, int(0.34 * tw))
        img[3 : h - 3, x1 - bw - 2 : x1 - 2] = barcode(rng, bw, h - 6)
        if rng.random() < 0.25:  # sale flag
            cv2.rectangle(img, (x0, y0), (x0 + tw // 3, y0 + h // 4), (220, 30, 40), -1)
    return img


def back_panel(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    img = mottled(rng, w, h, (196, 198, 200), 0.06, "moon.png", blur=2.0)
    for _ in range(int(rng.integers(2, 5))):  # planogram stickers and scuffs
        x, y = int(rng.integers(0, w - 24)), int(rng.integers(0, h - 12))
        cv2.rectangle(img, (x, y), (x + int(rng.integers(10, 24)), y + int(rng.integers(6, 12))), rand_color(rng, (0.1, 0.5), (0.8, 1.0)), -1)
    return img


def metal(rng: np.random.Generator, w: int, h: int, base: tuple[int, int, int]) -> np.ndarray:
    """Brushed metal, plain: a regular slot pattern on every upright would be a repeated feature."""
    return mottled(rng, w, h, base, 0.08, "gravel.png", blur=1.0)


def wire_mesh(rng: np.random.Generator, w: int, h: int, text: str | None) -> np.ndarray:
    # thin wires over what is behind them: low contrast, fine pitch (few stable SIFT features)
    img = np.full((h, w, 3), (105, 108, 112), np.uint8)
    for x in range(0, w, 4):
        cv2.line(img, (x, 0), (x, h - 1), (150, 152, 156), 1)
    for y in range(0, h, 4):
        cv2.line(img, (0, y), (w - 1, y), (140, 142, 147), 1)
    cv2.rectangle(img, (0, 0), (w - 1, 5), (200, 200, 205), -1)
    if text:
        pw, ph = int(0.36 * w), int(0.3 * h)
        x0, y0 = (w - pw) // 2, int(0.3 * h)
        cv2.rectangle(img, (x0, y0), (x0 + pw, y0 + ph), (200, 30, 35), -1)
        fit_text(img, text, (x0 + 2, y0 + 2, x0 + pw - 2, y0 + ph - 2), (250, 250, 250), cv2.FONT_HERSHEY_DUPLEX, 2)
    return img


def plastic(rng: np.random.Generator, w: int, h: int, color: tuple[int, int, int], holes: bool) -> np.ndarray:
    img = mottled(rng, w, h, color, 0.05)
    if holes:
        for y in range(6, h - 6, 10):
            for x in range(6, w - 10, 14):
                cv2.rectangle(img, (x, y), (x + 8, y + 4), shade_color(color, 0.4), -1)
    return img


def clothing(rng: np.random.Generator, w: int, h: int, photos: PhotoDealer) -> np.ndarray:
    base = rand_color(rng, (0.2, 0.9), (0.25, 0.9))
    kind = int(rng.integers(0, 3))
    if kind == 0:
        img = mottled(rng, w, h, base, 0.08, "grass.png", blur=0.8)
    elif kind == 1:  # stripes
        img = mottled(rng, w, h, base, 0.05)
        col = rand_color(rng)
        for y in range(0, h, 10):
            img[y : y + 4] = col
    else:  # printed shirt
        img = mottled(rng, w, h, base, 0.05)
        pw, ph = w // 2, h // 3
        img[h // 5 : h // 5 + ph, (w - pw) // 2 : (w - pw) // 2 + pw] = photos.take(pw, ph)
    return img


def face(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A head's front: the astronaut's face region, cropped with a little jitter."""
    img = load_photo("astronaut.png")
    x0 = int(rng.integers(150, 175))
    y0 = int(rng.integers(40, 60))
    return cv2.resize(img[y0 : y0 + 190, x0 : x0 + 140], (w, h), interpolation=cv2.INTER_AREA)
