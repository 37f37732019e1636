"""hloc's file formats: ``features.h5``, ``matches.h5``, pairs, query lists, results (h5py; no hloc needed).

The layouts (hloc ``extract_features`` / ``match_features`` / ``pairs_from_*``):

```
features.h5   /<image name>/keypoints    (N, 2) float   pixel centre at integer coordinates (OpenCV's);
                                                           hloc adds 0.5 before calling COLMAP
              /<image name>/descriptors  (D, N) float   one column per keypoint
              /<image name>/scores       (N,)  float    (optional)
              (a name with '/' is a nested group, as h5py makes it)
matches.h5    /<pair>/matches0           (N0,) int      keypoint of image 1 for each keypoint of image 0, -1: none
              /<pair>/matching_scores0   (N0,) float    (optional)
              <pair> = name0.replace('/', '-') + '/' + name1.replace('/', '-')   (hloc's names_to_pair);
              older files join with '_' (names_to_pair_old); a pair may be stored either way round
pairs.txt     one pair per line: "name0 name1" (blank lines and '#' comments skipped); as hloc's
              retrieval file: query name, then one retrieved map image per line
queries_with_intrinsics.txt   "name MODEL WIDTH HEIGHT PARAMS..." per line, COLMAP's camera convention
              (principal point with pixel centres at +0.5: as pycolmap.Camera takes it); hloc reads a
              glob pattern (e.g. "*_queries_with_intrinsics.txt") as every file it matches
results.txt   (localize_sfm's poses) "name qw qx qy qz tx ty tz" per query, cam_from_world
```
The extractor of a features.h5 is not stored by hloc: :func:`features_extractor` reads a root
attribute ``extractor`` when someone wrote one, else the name hloc gives the file
(``feats-<extractor>-...h5``, its ``extract_features.confs[...]["output"]``).
"""
from __future__ import annotations

import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import pycolmap


class HlocFormatError(ValueError):
    pass


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's key of a pair in matches.h5."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """The key older hloc versions wrote ('_' between the names)."""
    return names_to_pair(name0, name1, separator="_")


def _open(path: str | os.PathLike) -> Any:
    import h5py

    p = Path(path)
    if not p.is_file():
        raise HlocFormatError(f"{p}: no such file (expected an hloc .h5 output)")
    try:
        return h5py.File(p, "r")
    except OSError as e:
        raise HlocFormatError(f"{p}: not an HDF5 file ({e})") from None


class HlocFeatures:
    """Keypoints (and descriptors) per image from an hloc ``features.h5``; use as a context manager."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._f = _open(self.path)

    def __enter__(self) -> HlocFeatures:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._f.close()

    def __contains__(self, name: str) -> bool:
        return name in self._f and "keypoints" in self._f[name]

    def _group(self, name: str) -> Any:
        if name not in self:
            raise HlocFormatError(f"{self.path}: no group {name!r} with 'keypoints' (image names must match "
                                  "the model's / the dataset's exactly)")
        return self._f[name]

    def keypoints(self, name: str, dtype: type | None = np.float64) -> np.ndarray:
        """(N, 2) float64, hloc's pixel convention (centre at integer coordinates, = OpenCV's);
        ``dtype=None``: as stored (float16 when hloc extracted ``as_half``, as hloc's own reader gives them)."""
        kp = np.asarray(self._group(name)["keypoints"], dtype=dtype)
        if kp.ndim != 2 or kp.shape[1] != 2:
            raise HlocFormatError(f"{self.path}: {name}/keypoints has shape {kp.shape}, expected (N, 2)")
        return kp

    def descriptors(self, name: str) -> np.ndarray:
        """(N, D) float32: hloc stores (D, N), one column per keypoint."""
        g = self._group(name)
        if "descriptors" not in g:
            raise HlocFormatError(f"{self.path}: {name} has no 'descriptors' (extract with descriptors kept)")
        d = np.asarray(g["descriptors"], dtype=np.float32)
        n = g["keypoints"].shape[0]
        if d.ndim != 2 or d.shape[1] != n:
            raise HlocFormatError(f"{self.path}: {name}/descriptors has shape {d.shape}, expected (D, {n})")
        return np.ascontiguousarray(d.T)


class HlocMatches:
    """Pairwise keypoint matches from an hloc ``matches.h5``; use as a context manager."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._f = _open(self.path)

    def __enter__(self) -> HlocMatches:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._f.close()

    def _find(self, name0: str, name1: str) -> tuple[str, bool] | None:
        for key, rev in ((names_to_pair(name0, name1), False), (names_to_pair(name1, name0), True),
                         (names_to_pair_old(name0, name1), False), (names_to_pair_old(name1, name0), True)):
            if key in self._f and "matches0" in self._f[key]:
                return key, rev
        return None

    def has(self, name0: str, name1: str) -> bool:
        return self._find(name0, name1) is not None

    def matches(self, name0: str, name1: str) -> np.ndarray:
        """(K, 2) int64 keypoint index pairs (row in image 0, row in image 1)."""
        found = self._find(name0, name1)
        if found is None:
            # hloc's own words (utils.io.find_pair), so both readers fail alike on a missing pair
            raise HlocFormatError(f"{self.path}: Could not find pair {(name0, name1)} (looked for "
                                  f"{names_to_pair(name0, name1)!r}, the reverse and the old '_' keys); "
                                  "were the matches made from another pairs file?")
        key, rev = found
        m0 = np.asarray(self._f[key]["matches0"]).reshape(-1).astype(np.int64)
        idx = np.flatnonzero(m0 > -1)
        out = np.stack([idx, m0[idx]], axis=1)
        return out[:, ::-1].copy() if rev else out


def read_pairs(path: str | os.PathLike) -> list[tuple[str, str]]:
    """Pairs of an hloc pairs file, in file order; a malformed line is an error naming it."""
    p = Path(path)
    if not p.is_file():
        raise HlocFormatError(f"{p}: no such pairs file")
    out = []
    for i, line in enumerate(p.read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 2:
            raise HlocFormatError(f"{p}:{i}: expected 'name0 name1', got {s!r}")
        out.append((parts[0], parts[1]))
    return out


@dataclass
class HlocQuery:
    """One line of hloc's queries_with_intrinsics.txt: a query image and its camera (COLMAP params)."""

    name: str
    model: str
    width: int
    height: int
    params: list[float]  # COLMAP convention: principal point with pixel centres at +0.5

    def camera(self) -> pycolmap.Camera:
        """The pycolmap camera hloc's parse_image_list makes of the line."""
        import pycolmap

        return pycolmap.Camera(model=self.model, width=self.width, height=self.height,
                               params=np.array(self.params, dtype=np.float64))


def query_list_files(path: str | os.PathLike) -> list[Path]:
    """The files of an hloc query list: the file itself, or every file its name matches as a glob
    pattern in its folder (hloc's parse_image_lists), sorted."""
    p = Path(path)
    if p.is_file():
        return [p]
    files = sorted(f for f in p.parent.glob(p.name) if f.is_file()) if any(c in p.name for c in "*?[") else []
    if not files:
        raise HlocFormatError(f"{p}: no such query list (hloc's queries_with_intrinsics.txt, or a glob pattern "
                              "matching such files)")
    return files


def read_queries_with_intrinsics(path: str | os.PathLike) -> list[HlocQuery]:
    """The queries of an hloc ``queries_with_intrinsics.txt`` (or every file a glob pattern matches),
    in file order; a malformed line is an error naming it."""
    import pycolmap

    out: list[HlocQuery] = []
    seen: dict[str, str] = {}
    for f in query_list_files(path):
        for i, line in enumerate(f.read_text().splitlines(), 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            where = f"{f}:{i}"
            parts = s.split()
            if len(parts) < 5:
                raise HlocFormatError(f"{where}: expected 'name MODEL WIDTH HEIGHT PARAMS...', got {s!r}")
            name, model, w, h, *params = parts
            if model not in pycolmap.CameraModelId.__members__ or model == "INVALID":
                raise HlocFormatError(f"{where}: camera model {model!r} is not a COLMAP camera model")
            n_params = len(pycolmap.Camera.create_from_model_name(0, model, 1.0, 1, 1).params)
            try:
                width, height, values = int(w), int(h), [float(v) for v in params]
            except ValueError:
                raise HlocFormatError(f"{where}: WIDTH HEIGHT must be integers and PARAMS numbers, got {s!r}") from None
            if width <= 0 or height <= 0:
                raise HlocFormatError(f"{where}: WIDTH HEIGHT must be positive, got {width} {height}")
            if len(values) != n_params:
                raise HlocFormatError(f"{where}: {model} takes {n_params} params, got {len(values)}")
            if not all(np.isfinite(values)):
                raise HlocFormatError(f"{where}: params are not all finite")
            if name in seen:
                raise HlocFormatError(f"{where}: query {name!r} already listed ({seen[name]})")
            seen[name] = where
            out.append(HlocQuery(name, model, width, height, values))
    if not out:
        raise HlocFormatError(f"{path}: no queries listed")
    return out


def read_retrieval(path: str | os.PathLike) -> dict[str, list[str]]:
    """query -> retrieved map images, in file order, from an hloc pairs / retrieval file."""
    out: dict[str, list[str]] = {}
    for q, db in read_pairs(path):
        out.setdefault(q, []).append(db)
    return out


def write_poses(poses: Mapping[str, pycolmap.Rigid3d], path: str | os.PathLike,
                prepend_camera_name: bool = False) -> Path:
    """hloc's results file (``hloc.utils.io.write_poses``): ``name qw qx qy qz tx ty tz`` per query,
    the name's last path part (with ``prepend_camera_name``, its folder too); written atomically."""
    from presist.persistence.atomic import atomic_write_text

    lines = []
    for query, t in poses.items():
        qvec = " ".join(map(str, t.rotation.quat[[3, 0, 1, 2]]))  # pycolmap: x y z w
        tvec = " ".join(map(str, t.translation))
        name = query.split("/")[-1]
        if prepend_camera_name:
            name = query.split("/")[-2] + "/" + name
        lines.append(f"{name} {qvec} {tvec}\n")
    atomic_write_text(path, "".join(lines))
    return Path(path)


def read_poses(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """name -> cam_from_world 3x4 from an hloc results file (``name qw qx qy qz tx ty tz``)."""
    import pycolmap

    p = Path(path)
    if not p.is_file():
        raise HlocFormatError(f"{p}: no such results file")
    out: dict[str, np.ndarray] = {}
    for i, line in enumerate(p.read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        try:
            if len(parts) != 8:
                raise ValueError
            qw, qx, qy, qz, tx, ty, tz = map(float, parts[1:])
        except ValueError:
            raise HlocFormatError(f"{p}:{i}: expected 'name qw qx qy qz tx ty tz', got {s!r}") from None
        rig = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([qx, qy, qz, qw])), np.array([tx, ty, tz]))
        out[parts[0]] = np.asarray(rig.matrix())
    return out


_HLOC_OUTPUT = re.compile(r"^feats-([A-Za-z0-9_]+)")


def features_extractor(path: str | os.PathLike) -> tuple[str | None, str | None]:
    """(extractor name, where it came from) of an hloc features.h5, or (None, None) when unknown.

    A root attribute ``extractor`` wins; else hloc's output name ``feats-<extractor>[-...].h5``
    (``feats-sift.h5`` -> sift, ``feats-superpoint-n4096-r1024.h5`` -> superpoint)."""
    p = Path(path)
    with HlocFeatures(p) as f:
        v = f._f.attrs.get("extractor")
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, str) and v.strip():
        return v.strip().lower(), f"{p.name}: attribute 'extractor'"
    m = _HLOC_OUTPUT.match(p.stem)
    if m:
        return m.group(1).lower(), f"file name {p.name} (hloc's feats-<extractor> output name)"
    return None, None


def point3D_ids_per_keypoint(image: pycolmap.Image) -> np.ndarray:
    """(N,) int64 point3D id of each 2D point of a pycolmap image (-1: none)."""
    pts = image.points2D
    return np.fromiter((p.point3D_id if p.has_point3D() else -1 for p in pts), dtype=np.int64, count=len(pts))


def correspondences_from_hloc(
    reconstruction: pycolmap.Reconstruction,
    features: str | os.PathLike | HlocFeatures,
    matches: str | os.PathLike | HlocMatches,
    pairs: Iterable[tuple[str, str]] | str | os.PathLike,
    queries: Sequence[str] | None = None,
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per query: (points2D (K, 2) OpenCV pixels, point3D ids (K,)), as hloc's ``pose_from_cluster``
    builds them: every (query keypoint, 3D point) reached through a matched map-image keypoint, once.

    ``pairs`` lists (query, map image); map images not in the model are skipped (hloc warns the same).
    ``queries``: the query names to return (default: every first name of a pair that is not a model image).
    """
    feats = features if isinstance(features, HlocFeatures) else HlocFeatures(features)
    mats = matches if isinstance(matches, HlocMatches) else HlocMatches(matches)
    try:
        plist = read_pairs(pairs) if isinstance(pairs, (str, os.PathLike)) else list(pairs)
        by_name = {im.name: im for im in reconstruction.images.values()}
        if queries is None:
            queries = list(dict.fromkeys(q for q, _ in plist if q not in by_name))
        wanted = set(queries)
        db_of: dict[str, list[str]] = {q: [] for q in queries}
        for q, db in plist:
            if q in wanted and db in by_name:
                db_of[q].append(db)
            elif db in wanted and q in by_name:  # pair written the other way round
                db_of[db].append(q)
        ids_cache: dict[str, np.ndarray] = {}
        out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for q in queries:
            kpq = feats.keypoints(q)
            q_idx, p_ids = [], []
            for db in dict.fromkeys(db_of[q]):
                if db not in ids_cache:
                    ids_cache[db] = point3D_ids_per_keypoint(by_name[db])
                ids = ids_cache[db]
                m = mats.matches(q, db)
                if len(m) and m[:, 1].max() >= len(ids):
                    raise HlocFormatError(f"{mats.path}: pair ({q}, {db}) matches keypoint {int(m[:, 1].max())} "
                                          f"but the model's image {db} has {len(ids)} 2D points "
                                          "(features.h5 and the model must come from the same run)")
                pid = ids[m[:, 1]]
                ok = pid != -1
                q_idx.append(m[ok, 0])
                p_ids.append(pid[ok])
            qi = np.concatenate(q_idx) if q_idx else np.zeros(0, np.int64)
            pi = np.concatenate(p_ids) if p_ids else np.zeros(0, np.int64)
            if len(qi):
                # One row per distinct (keypoint, 3D point), first occurrence order as hloc's lists.
                _, first = np.unique(np.stack([qi, pi], 1), axis=0, return_index=True)
                first.sort()
                qi, pi = qi[first], pi[first]
            if len(qi) and qi.max() >= len(kpq):
                raise HlocFormatError(f"{mats.path}: query {q} matches keypoint {int(qi.max())}, "
                                      f"{feats.path} has {len(kpq)}")
            out[q] = (kpq[qi], pi.astype(np.int64))
        return out
    finally:
        if not isinstance(features, HlocFeatures):
            feats.close()
        if not isinstance(matches, HlocMatches):
            mats.close()
