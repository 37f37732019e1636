"""The presist dataset format: loader, validator and writers.

```
DATASET/
  dataset.json     {"format": "presist-dataset", "version": 1, "name", "time_unit": "s"}
  cameras.json     {"<id>": {"model", "width", "height", "params": [...] | null}}
  images.jsonl     {"name", "session", "time", "camera", "role": "map"|"query", "cam_from_world": 3x4 | null}
  images/<name>    the image files
  masks/<name>.png uint16 instance ids (0 = none), same size as the image   (optional per image)
  masks/<name>.json {"instances": [{"id", "label", "track"}]}
  tracks.jsonl     {"track", "label", "context", "first_seen", "last_seen_present",
                    "first_seen_absent" | null, "true_q25", "true_q75"}          (optional)
  odometry.jsonl   {"image", "prior_cam_from_world": 3x4, "position_sigma_m", "rotation_sigma_deg"}
                   approximate map poses for SfM (optional; read by mapping.odometry, not here)
```
Every problem found is collected and reported at once as ``file:line: field: problem``.
"""
from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from presist.persistence.atomic import atomic_write_bytes, atomic_write_text
from presist.persistence.jsonl import read_jsonl_objects

FORMAT = "presist-dataset"
VERSION = 1
ROLES = ("map", "query")
# Parameter counts of the COLMAP camera models we accept.
CAMERA_MODELS: dict[str, int] = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
    "SIMPLE_RADIAL": 4,
    "RADIAL": 5,
    "OPENCV": 8,
    "OPENCV_FISHEYE": 8,
    "FULL_OPENCV": 12,
}


class DatasetError(ValueError):
    """A dataset failed validation; ``problems`` lists each ``file:line: field: problem``."""

    def __init__(self, root: Path, problems: list[str]):
        self.root = root
        self.problems = problems
        shown = problems[:25]
        more = f"\n  ... and {len(problems) - len(shown)} more" if len(problems) > len(shown) else ""
        super().__init__(
            f"invalid presist dataset {root} ({len(problems)} problem(s)):\n  "
            + "\n  ".join(shown)
            + more
        )


@dataclass
class Camera:
    id: str
    model: str
    width: int
    height: int
    params: list[float] | None  # None: unknown intrinsics, estimated and refined by SfM

    def to_json(self) -> dict[str, Any]:
        return {"model": self.model, "width": self.width, "height": self.height, "params": self.params}

    def K(self) -> np.ndarray:
        """3x3 OpenCV intrinsics (pinhole part only)."""
        if self.params is None:
            raise ValueError(f"camera {self.id!r} has unknown intrinsics (params: null)")
        p = self.params
        if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
            fx = fy = p[0]
            cx, cy = p[1], p[2]
        else:
            fx, fy, cx, cy = p[:4]
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)

    def dist_coeffs(self) -> np.ndarray:
        """OpenCV distortion coefficients (k1, k2, p1, p2[, k3, ...]) for this model."""
        p = self.params or []
        if self.model in ("SIMPLE_PINHOLE", "PINHOLE") or not p:
            return np.zeros(4)
        if self.model == "SIMPLE_RADIAL":
            return np.array([p[3], 0.0, 0.0, 0.0])
        if self.model == "RADIAL":
            return np.array([p[3], p[4], 0.0, 0.0])
        if self.model == "OPENCV":
            return np.array(p[4:8], dtype=np.float64)
        if self.model == "FULL_OPENCV":
            k1, k2, p1, p2, k3, k4, k5, k6 = p[4:12]
            return np.array([k1, k2, p1, p2, k3, k4, k5, k6], dtype=np.float64)
        raise ValueError(f"camera {self.id!r}: no OpenCV distortion for model {self.model}")


@dataclass
class ImageRecord:
    name: str
    session: str
    time: float
    camera: str
    role: str
    cam_from_world: np.ndarray | None = None  # 3x4 world->camera, OpenCV axes

    def to_json(self) -> dict[str, Any]:
        pose = None if self.cam_from_world is None else np.asarray(self.cam_from_world).tolist()
        return {
            "name": self.name,
            "session": self.session,
            "time": float(self.time),
            "camera": self.camera,
            "role": self.role,
            "cam_from_world": pose,
        }

    def camera_center(self) -> np.ndarray | None:
        if self.cam_from_world is None:
            return None
        R, t = self.cam_from_world[:, :3], self.cam_from_world[:, 3]
        return -R.T @ t


@dataclass
class Instance:
    id: int
    label: str
    track: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "label": self.label, "track": self.track}


@dataclass
class Track:
    track: str
    label: str
    context: str | None = None
    first_seen: float | None = None
    last_seen_present: float | None = None
    first_seen_absent: float | None = None
    true_q25: float | None = None
    true_q75: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        d = {
            "track": self.track,
            "label": self.label,
            "context": self.context,
            "first_seen": self.first_seen,
            "last_seen_present": self.last_seen_present,
            "first_seen_absent": self.first_seen_absent,
            "true_q25": self.true_q25,
            "true_q75": self.true_q75,
        }
        d.update(self.extra)
        return d


@dataclass
class Dataset:
    root: Path
    name: str
    meta: dict[str, Any]
    cameras: dict[str, Camera]
    images: list[ImageRecord]
    tracks: dict[str, Track]
    _instances: dict[str, dict[int, Instance]] = field(default_factory=dict, repr=False)

    def image_path(self, name: str) -> Path:
        return self.root / "images" / name

    def mask_path(self, name: str) -> Path | None:
        p = self.root / "masks" / f"{name}.png"
        return p if p.exists() else None

    def load_image(self, name: str, gray: bool = False) -> np.ndarray:
        import cv2

        flag = cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR
        img = cv2.imread(str(self.image_path(name)), flag)
        if img is None:
            raise DatasetError(self.root, [f"images/{name}: cannot be read as an image"])
        return img

    def load_mask(self, name: str) -> np.ndarray | None:
        """uint16 instance ids, or None when the image has no mask."""
        p = self.mask_path(name)
        if p is None:
            return None
        return _read_mask_png(p)

    def instances(self, name: str) -> dict[int, Instance]:
        """Instances of an image's mask by id ({} without a mask)."""
        if name not in self._instances:
            p = self.root / "masks" / f"{name}.json"
            self._instances[name] = _read_instances(p)[0] if p.exists() else {}
        return self._instances[name]

    def by_role(self, role: str) -> list[ImageRecord]:
        return [im for im in self.images if im.role == role]

    def image(self, name: str) -> ImageRecord:
        for im in self.images:
            if im.name == name:
                return im
        raise KeyError(f"image {name!r} not in {self.root / 'images.jsonl'}")

    def has_masks(self, role: str | None = None) -> bool:
        ims = self.images if role is None else self.by_role(role)
        return any(self.mask_path(im.name) is not None for im in ims)

    def mask_keys(self, role: str | None = "map") -> list[tuple[str, int]]:
        """Every (image, mask_id) of the images with that role (None: all)."""
        ims = self.images if role is None else self.by_role(role)
        return [(im.name, i) for im in ims for i in sorted(self.instances(im.name))]

    @property
    def sessions(self) -> list[str]:
        return list(dict.fromkeys(im.session for im in self.images))


# ----------------------------------------------------------------------------- pixels


def colmap_to_opencv_px(xy: np.ndarray) -> np.ndarray:
    """COLMAP puts pixel centres at +0.5; OpenCV at integers."""
    return np.asarray(xy, dtype=np.float64) - 0.5


def opencv_to_colmap_px(xy: np.ndarray) -> np.ndarray:
    return np.asarray(xy, dtype=np.float64) + 0.5


def principal_point_index(model: str) -> int:
    """Index of cx in a COLMAP camera model's params (cy follows it)."""
    return 1 if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else 2


def colmap_to_opencv_params(model: str, params: Iterable[float]) -> list[float]:
    """Camera params as COLMAP / pycolmap / hloc write them -> cameras.json's (principal point − 0.5)."""
    p = [float(v) for v in params]
    i = principal_point_index(model)
    p[i], p[i + 1] = colmap_to_opencv_px(np.array(p[i: i + 2])).tolist()
    return p


def opencv_to_colmap_params(model: str, params: Iterable[float]) -> list[float]:
    """cameras.json params -> COLMAP's (principal point + 0.5)."""
    p = [float(v) for v in params]
    i = principal_point_index(model)
    p[i], p[i + 1] = opencv_to_colmap_px(np.array(p[i: i + 2])).tolist()
    return p


# ----------------------------------------------------------------------------- reading


def _read_mask_png(path: Path) -> np.ndarray:
    import cv2

    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise ValueError(f"{path}: cannot be read as a PNG")
    if m.ndim != 2 or m.dtype not in (np.uint16, np.uint8):
        raise ValueError(f"{path}: expected a single-channel uint16 PNG, got shape {m.shape} {m.dtype}")
    return m.astype(np.uint16, copy=False)


def _image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from the file header, without decoding pixels."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return im.size
    except Exception:
        return None


def _read_instances(path: Path) -> tuple[dict[int, Instance], list[str]]:
    rel = f"masks/{path.name}"
    problems: list[str] = []
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        return {}, [f"{rel}: not valid JSON ({e})"]
    items = doc.get("instances") if isinstance(doc, dict) else None
    if not isinstance(items, list):
        return {}, [f"{rel}: instances: missing or not a list (expected {{\"instances\": [...]}})"]
    out: dict[int, Instance] = {}
    for j, it in enumerate(items):
        where = f"{rel}: instances[{j}]"
        if not isinstance(it, dict) or not isinstance(it.get("id"), int) or isinstance(it.get("id"), bool):
            problems.append(f"{where}: id: missing or not an integer")
            continue
        if it["id"] <= 0 or it["id"] > 65535:
            problems.append(f"{where}: id: {it['id']} outside 1..65535 (0 means 'no instance')")
            continue
        if it["id"] in out:
            problems.append(f"{where}: id: {it['id']} listed twice")
            continue
        label = it.get("label")
        if not isinstance(label, str) or not label:
            problems.append(f"{where}: label: missing or not a non-empty string")
            continue
        track = it.get("track")
        if track is not None and not isinstance(track, str):
            problems.append(f"{where}: track: must be a string or null")
            continue
        out[it["id"]] = Instance(it["id"], label, track)
    return out, problems


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _parse_cameras(doc: Any, problems: list[str]) -> dict[str, Camera]:
    cams: dict[str, Camera] = {}
    if not isinstance(doc, dict) or not doc:
        problems.append("cameras.json: expected a non-empty object {\"<camera id>\": {...}}")
        return cams
    for cid, c in doc.items():
        where = f"cameras.json: {cid}"
        if not isinstance(c, dict):
            problems.append(f"{where}: expected an object with model, width, height, params")
            continue
        model = c.get("model")
        if model not in CAMERA_MODELS:
            problems.append(f"{where}: model: {model!r} is not one of {', '.join(CAMERA_MODELS)}")
            continue
        w, h = c.get("width"), c.get("height")
        if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
            problems.append(f"{where}: width/height: expected positive integers, got {w!r}, {h!r}")
            continue
        params = c.get("params")
        if params is not None:
            if not isinstance(params, list) or not all(_finite(v) for v in params):
                problems.append(f"{where}: params: expected a list of numbers or null")
                continue
            if len(params) != CAMERA_MODELS[model]:
                problems.append(
                    f"{where}: params: {model} takes {CAMERA_MODELS[model]} values, got {len(params)}"
                )
                continue
            params = [float(v) for v in params]
        cams[str(cid)] = Camera(str(cid), model, w, h, params)
    return cams


def _parse_pose(value: Any) -> np.ndarray | None | str:
    """3x4 array, None, or a string describing what is wrong."""
    if value is None:
        return None
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return "expected a 3x4 array of numbers [[r00,r01,r02,tx],...] or null"
    if a.shape != (3, 4):
        return f"expected shape 3x4 (world->camera [R|t]), got {list(a.shape)}"
    if not np.all(np.isfinite(a)):
        return "contains NaN or inf"
    R = a[:, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        return "the left 3x3 block is not a rotation matrix (orthonormal, det +1)"
    return a


def load(path: str | os.PathLike, check_files: bool = True) -> Dataset:
    """Load and validate a dataset; raises DatasetError listing every problem.

    ``check_files`` also checks that every image exists and every mask matches its
    image's size and lists all its ids in the JSON (reads headers and mask PNGs).
    """
    root = Path(path)
    problems: list[str] = []
    if not root.is_dir():
        raise DatasetError(root, [f"{root}: not a directory (expected a presist dataset folder)"])
    for req in ("dataset.json", "cameras.json", "images.jsonl"):
        if not (root / req).is_file():
            problems.append(f"{req}: missing (every presist dataset has dataset.json, cameras.json, images.jsonl)")
    if problems:
        raise DatasetError(root, problems)

    try:
        meta = json.loads((root / "dataset.json").read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(root, [f"dataset.json: not valid JSON ({e})"]) from None
    if not isinstance(meta, dict):
        meta = {}
        problems.append("dataset.json: expected an object")
    if meta.get("format") != FORMAT:
        problems.append(f"dataset.json: format: expected {FORMAT!r}, got {meta.get('format')!r}")
    if meta.get("version") != VERSION:
        problems.append(f"dataset.json: version: expected {VERSION}, got {meta.get('version')!r}")
    if meta.get("time_unit", "s") != "s":
        problems.append(f"dataset.json: time_unit: only 's' (seconds) is supported, got {meta.get('time_unit')!r}")

    try:
        cams = _parse_cameras(json.loads((root / "cameras.json").read_text()), problems)
    except json.JSONDecodeError as e:
        problems.append(f"cameras.json: not valid JSON ({e})")
        cams = {}

    images: list[ImageRecord] = []
    seen: dict[str, int] = {}
    for lineno, row in read_jsonl_objects(root / "images.jsonl", "images.jsonl", problems):
        where = f"images.jsonl:{lineno}"
        bad = False
        name = row.get("name")
        if not isinstance(name, str) or not name or name.startswith("/") or ".." in Path(name).parts:
            problems.append(f"{where}: name: expected a relative path under images/, got {name!r}")
            continue
        if name in seen:
            problems.append(f"{where}: name: {name!r} already listed on line {seen[name]}")
            continue
        seen[name] = lineno
        session = row.get("session")
        if not isinstance(session, str) or not session:
            problems.append(f"{where}: session: expected a non-empty string")
            bad = True
        t = row.get("time")
        if not _finite(t):
            problems.append(f"{where}: time: expected a finite number of seconds, got {t!r}")
            bad = True
        cam = row.get("camera")
        if str(cam) not in cams:
            problems.append(f"{where}: camera: {cam!r} is not defined in cameras.json")
            bad = True
        role = row.get("role")
        if role not in ROLES:
            problems.append(f"{where}: role: expected 'map' or 'query', got {role!r}")
            bad = True
        pose = _parse_pose(row.get("cam_from_world"))
        if isinstance(pose, str):
            problems.append(f"{where}: cam_from_world: {pose}")
            bad = True
        if bad:
            continue
        images.append(ImageRecord(name, session, float(t), str(cam), role, pose))
    if not images and not any(p.startswith("images.jsonl") for p in problems):
        problems.append("images.jsonl: no images listed")

    tracks: dict[str, Track] = {}
    if (root / "tracks.jsonl").exists():
        known = {f.name for f in Track.__dataclass_fields__.values()} - {"extra"}
        for lineno, row in read_jsonl_objects(root / "tracks.jsonl", "tracks.jsonl", problems):
            where = f"tracks.jsonl:{lineno}"
            tid, label = row.get("track"), row.get("label")
            if not isinstance(tid, str) or not isinstance(label, str):
                problems.append(f"{where}: track/label: expected strings")
                continue
            if tid in tracks:
                problems.append(f"{where}: track: {tid!r} listed twice")
                continue
            nums = {}
            for key in ("first_seen", "last_seen_present", "first_seen_absent", "true_q25", "true_q75"):
                v = row.get(key)
                if v is not None and not _finite(v):
                    problems.append(f"{where}: {key}: expected a number or null, got {v!r}")
                nums[key] = float(v) if _finite(v) else None
            q25, q75 = nums["true_q25"], nums["true_q75"]
            if q25 is not None and q75 is not None and not (0 < q25 < q75):
                problems.append(f"{where}: true_q25/true_q75: need 0 < q25 < q75, got {q25}, {q75}")
            tracks[tid] = Track(
                tid,
                label,
                row.get("context"),
                **nums,
                extra={k: v for k, v in row.items() if k not in known},
            )

    ds = Dataset(root, str(meta.get("name", root.name)), meta, cams, images, tracks)
    if check_files:
        _check_files(ds, problems)
    if problems:
        raise DatasetError(root, problems)
    return ds


def as_dataset(dataset: Dataset | str | os.PathLike) -> Dataset:
    """A loaded dataset as it is, a DATASET path loaded (and checked)."""
    return dataset if isinstance(dataset, Dataset) else load(dataset)


def has_image_files(ds: Dataset) -> bool:
    """False for a dataset that says it has none (``dataset.json`` ``"image_files": false``, as
    ``presist dataset from-hloc`` writes without ``--images``): its images are listed for their
    cameras and times, for localizing given correspondences, and are never read."""
    return ds.meta.get("image_files", True) is not False


def _check_files(ds: Dataset, problems: list[str]) -> None:
    files = has_image_files(ds)
    for im in ds.images:
        p = ds.image_path(im.name)
        if not p.is_file():
            if files:
                problems.append(f"images/{im.name}: missing (listed in images.jsonl)")
            continue
        size = _image_size(p)
        cam = ds.cameras[im.camera]
        if size is None:
            problems.append(f"images/{im.name}: cannot be read as an image")
            continue
        if size != (cam.width, cam.height):
            problems.append(
                f"images/{im.name}: size {size[0]}x{size[1]} differs from camera {im.camera!r} "
                f"({cam.width}x{cam.height}) in cameras.json"
            )
        mp = ds.mask_path(im.name)
        jp = ds.root / "masks" / f"{im.name}.json"
        if mp is None:
            if jp.exists():
                problems.append(f"masks/{im.name}.json: has no masks/{im.name}.png beside it")
            continue
        if not jp.exists():
            problems.append(f"masks/{im.name}.png: has no masks/{im.name}.json listing its instances")
            continue
        inst, inst_problems = _read_instances(jp)
        problems.extend(inst_problems)
        ds._instances[im.name] = inst
        try:
            m = _read_mask_png(mp)
        except ValueError as e:
            problems.append(f"masks/{im.name}.png: {e}")
            continue
        if (m.shape[1], m.shape[0]) != size:
            problems.append(
                f"masks/{im.name}.png: size {m.shape[1]}x{m.shape[0]} differs from its image {size[0]}x{size[1]}"
            )
        ids = np.unique(m)
        missing = sorted(int(i) for i in ids if i != 0 and int(i) not in inst)
        if missing:
            problems.append(
                f"masks/{im.name}.png: ids {missing[:10]} are not listed in masks/{im.name}.json "
                "(add them to \"instances\" or set those pixels to 0)"
            )
        for tid in {i.track for i in inst.values() if i.track is not None}:
            if ds.tracks and tid not in ds.tracks:
                problems.append(f"masks/{im.name}.json: track {tid!r} is not in tracks.jsonl")


# ----------------------------------------------------------------------------- writing


def write_jsonl(path: Path, rows: Iterable[dict[str, Any]]) -> None:
    atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in rows))


def write_dataset(
    root: str | os.PathLike,
    name: str,
    cameras: dict[str, Camera] | Iterable[Camera],
    images: Iterable[ImageRecord],
    tracks: Iterable[Track] | None = None,
    extra_meta: dict[str, Any] | None = None,
) -> Path:
    """Write the metadata files (images and masks are written by the caller)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    meta = {"format": FORMAT, "version": VERSION, "name": name, "time_unit": "s", **(extra_meta or {})}
    atomic_write_text(root / "dataset.json", json.dumps(meta, indent=2) + "\n")
    cams = cameras.values() if isinstance(cameras, dict) else cameras
    atomic_write_text(root / "cameras.json", json.dumps({c.id: c.to_json() for c in cams}, indent=2) + "\n")
    write_jsonl(root / "images.jsonl", (im.to_json() for im in images))
    if tracks is not None:
        write_jsonl(root / "tracks.jsonl", (t.to_json() for t in tracks))
    return root


def write_mask(root: str | os.PathLike, name: str, ids: np.ndarray, instances: Iterable[Instance]) -> None:
    """Write masks/<name>.png (uint16) and masks/<name>.json atomically."""
    import cv2

    root = Path(root)
    ids = np.asarray(ids)
    if ids.ndim != 2:
        raise ValueError(f"mask for {name}: expected a 2-D array of instance ids, got shape {ids.shape}")
    ok, buf = cv2.imencode(".png", ids.astype(np.uint16))
    if not ok:
        raise ValueError(f"mask for {name}: PNG encoding failed")
    atomic_write_bytes(root / "masks" / f"{name}.png", buf.tobytes())
    doc = {"instances": [i.to_json() for i in instances]}
    atomic_write_text(root / "masks" / f"{name}.json", json.dumps(doc) + "\n")
