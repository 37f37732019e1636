"""Ray-cast renderer of the synthetic store (open3d RaycastingScene on the CPU).

One RaycastingScene is built per distinct set of present objects (the world state of an
image) from a single triangle soup whose per-triangle arrays say which placement a
triangle belongs to (-1: floor, walls, ceiling, posters), its texture region and texel
coordinates. For every pixel centre (OpenCV convention: pixel (u, v) is the ray through
``K^-1 [u, v, 1]``) the nearest hit gives

* the instance: the placement of the hit triangle (so masks agree with occlusion exactly);
* the colour: the barycentric texel coordinate sampled trilinearly from the atlas, the
  mip level chosen from the texel footprint (distance, incidence, texel density), times
  Lambert shading (hemisphere ambient + one directional light; the ceiling is unshaded).

The camera then applies the session's exposure gain and white balance, a mild optical
blur, vignetting and Gaussian sensor noise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .events import Placement, World
from .scene import MeshBuilder, MeshPart, product_mesh

LIGHT = np.array([0.25, 0.35, 1.0]) / np.linalg.norm([0.25, 0.35, 1.0])


@dataclass(frozen=True)
class Look:
    """Per-session camera response (and a per-image exposure jitter on top)."""

    gain: float = 1.0
    wb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    noise: float = 2.0  # sigma on 0..255
    blur: float = 0.5  # gaussian sigma in pixels
    vignette: float = 0.2

    @staticmethod
    def random(rng: np.random.Generator) -> Look:
        return Look(
            gain=float(rng.uniform(0.72, 1.2)),
            wb=tuple(float(v) for v in rng.uniform(0.88, 1.12, 3)),  # type: ignore[arg-type]
            noise=float(rng.uniform(1.5, 4.0)),
            blur=float(rng.uniform(0.35, 0.75)),
            vignette=float(rng.uniform(0.1, 0.3)),
        )


@dataclass
class SceneState:
    scene: object  # open3d.t.geometry.RaycastingScene
    mesh: MeshPart
    tri_obj: np.ndarray  # (n,) int32 placement index per triangle, -1 background
    attr: np.ndarray  # (n, 10) float32 per triangle: uv (3x2), density, region, flat, object


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Unit ray directions in the camera frame for every pixel centre, row-major (H*W, 3)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1).reshape(-1, 3)
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def make_scene(parts: list[MeshPart]) -> object:
    """A RaycastingScene with one geometry per part (geometry id = position in ``parts``)."""
    import open3d as o3d
    import open3d.core as o3c

    scene = o3d.t.geometry.RaycastingScene()
    for p in parts:
        v = np.ascontiguousarray(p.tris.reshape(-1, 3), dtype=np.float32)
        f = np.arange(len(v), dtype=np.uint32).reshape(-1, 3)
        scene.add_triangles(o3c.Tensor.from_numpy(v), o3c.Tensor.from_numpy(f))
    return scene


def cast(scene: object, center: np.ndarray, dirs_world: np.ndarray) -> dict[str, np.ndarray]:
    import open3d.core as o3c

    rays = np.concatenate([np.broadcast_to(center, dirs_world.shape), dirs_world], axis=1).astype(np.float32)
    ans = scene.cast_rays(o3c.Tensor.from_numpy(np.ascontiguousarray(rays)))  # type: ignore[attr-defined]
    return {k: ans[k].numpy() for k in ("t_hit", "geometry_ids", "primitive_ids", "primitive_uvs", "primitive_normals")}


def is_static_fixture(p: Placement) -> bool:
    """A fixture that stands where it was built for the whole history: part of the static scene.
    Relocated fixtures (their placements end or start at a move) are drawn with the objects."""
    return p.kind == "fixture" and p.removed is None and p.moved_from is None


class Renderer:
    def __init__(self, world: World, K: np.ndarray, width: int, height: int):
        self.world = world
        self.store = world.store
        self.K = K
        self.width, self.height = width, height
        self.rays_cam = pixel_rays(K, width, height)
        self._meshes: dict[int, MeshPart] = {}
        fixtures = {f.name: f for f in self.store.fixtures}
        static_parts = [self.store.background]
        static_obj = [np.full(len(self.store.background), -1, np.int32)]
        self._fixtures = fixtures
        for p in world.placements:
            if is_static_fixture(p):
                m = fixtures[p.appearance].mesh
                self._meshes[p.index] = m
                static_parts.append(m)
                static_obj.append(np.full(len(m), p.index, np.int32))
        self.static = MeshPart.concat(static_parts)
        self.static_obj = np.concatenate(static_obj)
        self._state_key: tuple[int, ...] | None = None
        self._state: SceneState | None = None
        self._r2: np.ndarray | None = None

    def _vignette(self, strength: float) -> np.ndarray:
        if self._r2 is None:
            yy, xx = np.mgrid[0 : self.height, 0 : self.width].astype(np.float32)
            self._r2 = ((xx - self.K[0, 2]) ** 2 + (yy - self.K[1, 2]) ** 2) / (self.K[0, 2] ** 2 + self.K[1, 2] ** 2)
        return (1.0 - np.float32(strength) * self._r2)[..., None].astype(np.float32)

    def object_mesh(self, p: Placement) -> MeshPart:
        """World-space mesh of one placement (cached; fixtures come from the store)."""
        m = self._meshes.get(p.index)
        if m is not None:
            return m
        s = self.store
        b = MeshBuilder(s.atlas_builder)
        if p.kind == "product":
            product_mesh(b, s.catalogue[p.appearance], p.pos, p.yaw)
        elif p.kind == "cart":
            s.cart_mesh(b, p.pos, p.yaw, p.variant)
        elif p.kind == "basket":
            s.basket_mesh(b, p.pos, p.yaw)
        elif p.kind == "person":
            s.person_mesh(b, p.pos, p.yaw, p.variant)
        elif p.kind == "display":
            s.display_mesh(b, s.slots[p.slot], p.variant)
        elif p.kind == "fixture":  # a relocated one (events.fixture_move_days): the fixture's mesh, offset
            base = self._fixtures[p.appearance].mesh
            m = MeshPart(base.tris + np.asarray(p.pos, np.float32), base.uv, base.region, base.density, base.flat)
            self._meshes[p.index] = m
            return m
        else:
            raise ValueError(f"placement {p.index}: unknown kind {p.kind!r}")
        m = b.build()
        self._meshes[p.index] = m
        return m

    def state(self, present: list[Placement]) -> SceneState:
        dyn = sorted(p.index for p in present if not is_static_fixture(p))
        key = tuple(dyn)
        if key != self._state_key or self._state is None:
            parts = [self.static] + [self.object_mesh(self.world.placements[i]) for i in dyn]
            obj = [self.static_obj] + [np.full(len(parts[k + 1]), i, np.int32) for k, i in enumerate(dyn)]
            mesh = MeshPart.concat(parts)
            tri_obj = np.concatenate(obj)
            attr = np.concatenate([
                mesh.uv.reshape(-1, 6), mesh.density[:, None], mesh.region[:, None].astype(np.float32),
                mesh.flat[:, None].astype(np.float32), tri_obj[:, None].astype(np.float32),
            ], axis=1).astype(np.float32)
            self._state = SceneState(make_scene([mesh]), mesh, tri_obj, np.ascontiguousarray(attr))
            self._state_key = key
        return self._state

    def render(self, cam_from_world: np.ndarray, present: list[Placement], look: Look, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """RGB uint8 image (H, W, 3) and placement index per pixel (H, W) int32 (-1: background)."""
        st = self.state(present)
        R = np.ascontiguousarray(cam_from_world[:, :3], dtype=np.float32)  # a strided R makes @ 50x slower
        center = -R.T.astype(np.float64) @ cam_from_world[:, 3]
        dirs = self.rays_cam @ R  # rows: R^T d
        hit = cast(st.scene, center, dirs)
        th = hit["t_hit"]
        ok = np.isfinite(th)
        tri = np.where(ok, hit["primitive_ids"], 0)
        A = st.attr[tri]  # (N, 10): uv0, uv1, uv2, density, region, flat, object
        obj = np.where(ok, A[:, 9].astype(np.int32), -1)
        b = hit["primitive_uvs"]
        b0, b1, b2 = 1.0 - b[:, 0] - b[:, 1], b[:, 0], b[:, 1]
        u = b0 * A[:, 0] + b1 * A[:, 2] + b2 * A[:, 4]
        v = b0 * A[:, 1] + b1 * A[:, 3] + b2 * A[:, 5]
        n = hit["primitive_normals"]
        cos = np.einsum("ij,ij->i", n, dirs)
        n = n * -np.sign(cos + 1e-12)[:, None]  # face the camera: quads are two-sided
        dist = np.where(ok, th, 1.0)
        footprint = A[:, 6] * dist / np.float32(self.K[0, 0]) / np.sqrt(np.maximum(np.abs(cos), 0.08))
        lod = np.log2(np.maximum(footprint, 1e-6))
        hw = (self.height, self.width)
        img = self.store.atlas.sample(A[:, 7].astype(np.int32).reshape(hw), u.reshape(hw), v.reshape(hw), lod.reshape(hw))
        shade = 0.5 + 0.18 * n[:, 2] + 0.4 * np.maximum(n @ LIGHT.astype(np.float32), 0.0)
        shade = np.where(A[:, 8] > 0, np.float32(1.0), shade)
        shade[~ok] = 0.0
        img *= shade.reshape(hw)[..., None]
        gain = look.gain * float(rng.uniform(0.97, 1.03))
        img *= (gain * np.asarray(look.wb, np.float32))[None, None]
        if look.blur > 0:
            img = cv2.GaussianBlur(img, (0, 0), look.blur)
        img *= self._vignette(look.vignette)
        # triangular noise (sum of two uniforms, std sqrt(1/6)): Gaussian-looking at a tenth of the cost
        tri_noise = rng.random(img.shape, dtype=np.float32) + rng.random(img.shape, dtype=np.float32) - np.float32(1.0)
        img += tri_noise * np.float32(look.noise / math.sqrt(1.0 / 6.0))
        rgb = np.clip(img + 0.5, 0, 255).astype(np.uint8)
        return rgb, obj.reshape(self.height, self.width).astype(np.int32)
