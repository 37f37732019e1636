"""hloc: the h5 reader on files in hloc's layout, the user's path (attach an hloc model, `presist
dataset from-hloc`, `presist localize --hloc`, `localize_sfm`), and PersistenceQueryLocalizer.

hloc is not on PyPI. Its localization steps run here as presist's port (reloc.hloc_port, which
follows hloc v1.5: config honoured, a missing pair raises "Could not find pair"); when `import hloc`
works, every test marked with a backend runs against hloc's own QueryLocalizer / pose_from_cluster /
main() too, and test_localize_sfm_gives_hlocs_main_results compares with hloc's main() itself."""
from __future__ import annotations

import datetime as dt
import json
import pickle

import numpy as np
import pycolmap
import pytest

from presist.mapping import PersistentMap
from presist.mapping.dataset import load
from presist.mapping.hloc_io import (
    HlocFeatures,
    HlocFormatError,
    HlocMatches,
    correspondences_from_hloc,
    read_pairs,
    read_poses,
    read_queries_with_intrinsics,
)
from presist.mapping.times import TimesError
from presist.reloc import hloc as H
from presist.reloc import hloc_port
from presist.reloc.cli import main
from presist.reloc.correspondences import filter_correspondences
from tests.hloc_files import hloc_files as _hloc_files
from tests.hloc_files import iso

h5py = pytest.importorskip("h5py")

try:
    import hloc.localize_sfm as hloc_L
except ImportError:
    hloc_L = None
BACKENDS = ["port", pytest.param("hloc", marks=pytest.mark.skipif(
    hloc_L is None, reason="hloc is not importable (not on PyPI): its steps ran as presist's port"))]
SEEDED = {"estimation": {"ransac": {"max_error": 12.0, "random_seed": 0}}}


@pytest.fixture(scope="module")
def hf(tmp_path_factory):
    return _hloc_files(tmp_path_factory)


@pytest.fixture(scope="module")
def attached(hf, tmp_path_factory):
    """The user's map: the hloc model attached from its image folder, the map images' times and features.h5."""
    out = tmp_path_factory.mktemp("hloc_attach") / "map"
    assert main(["attach", str(hf.sfm), "--images", str(hf.images), "--times", str(hf.map_times),
                 "--hloc-features", str(hf.features), "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def qds(hf, tmp_path_factory):
    """`presist dataset from-hloc` of hloc's query list and ISO times, without images."""
    out = tmp_path_factory.mktemp("hloc_qds") / "queries"
    assert main(["dataset", "from-hloc", str(hf.queries), "--times", str(hf.query_times), "--out", str(out)]) == 0
    return out


def backend(which):
    return H.hloc_backend(which)


def _later(pm):
    return float(pm.meta["map_time"]) + 3 * 86400.0  # late enough that some points are pruned


# ----------------------------------------------------------------------------- reading hloc's files


def test_reader_layout(hf, tmp_path):
    pl = read_pairs(hf.pairs)
    commented = tmp_path / "pairs.txt"
    commented.write_text("# query map\n\n" + hf.pairs.read_text())
    assert read_pairs(commented) == pl
    commented.write_text("a.jpg b.jpg c.jpg\n")
    with pytest.raises(HlocFormatError, match=r"pairs\.txt:1: expected 'name0 name1'"):
        read_pairs(commented)
    assert len(pl) >= len(hf.corr) and all(q in hf.corr for q, _ in pl)
    q = sorted(hf.corr)[0]
    with HlocFeatures(hf.features) as f:
        np.testing.assert_array_equal(f.keypoints(q), hf.corr[q].points2D)
        some = pl[0][1]
        assert f.descriptors(some).shape == (len(f.keypoints(some)), 4)  # (D, N) on disk -> (N, D)
        with pytest.raises(HlocFormatError, match="no group 'nope.jpg'"):
            f.keypoints("nope.jpg")
    with HlocMatches(hf.matches) as m:
        for a, b in pl:
            assert m.has(a, b) and m.has(b, a)
            ab, ba = m.matches(a, b), m.matches(b, a)
            assert len(ab) > 0 and {tuple(r) for r in ab.tolist()} == {tuple(r) for r in ba[:, ::-1].tolist()}
        with pytest.raises(ValueError, match="Could not find pair"):  # hloc's words; HlocFormatError is a ValueError
            m.matches(q, "nope.jpg")


def test_correspondences_from_hloc_are_the_matches_they_were_built_from(hf):
    rec = PersistentMap.load(hf.mapdir).reconstruction
    got = correspondences_from_hloc(rec, hf.features, hf.matches, hf.pairs)
    assert set(got) == set(hf.corr)
    for q, c in hf.corr.items():
        pts, ids = got[q]
        want = {(tuple(p), int(i)) for p, i in zip(c.points2D.tolist(), c.point3D_ids.tolist())}
        have = {(tuple(p), int(i)) for p, i in zip(pts.tolist(), ids.tolist())}
        assert have == want and len(ids) == len(c.point3D_ids)


def test_queries_with_intrinsics_reader(hf, tmp_path):
    qs = read_queries_with_intrinsics(hf.queries)
    assert [q.name for q in qs] == sorted(hf.corr) and qs[0].model == "PINHOLE"
    cam = qs[0].camera()
    assert (cam.width, cam.height) == (qs[0].width, qs[0].height) and list(cam.params) == qs[0].params
    # hloc reads a glob pattern as all the files it matches
    (tmp_path / "a_queries_with_intrinsics.txt").write_text(f"{qs[0].name} SIMPLE_PINHOLE 320 240 250 160 120\n")
    (tmp_path / "b_queries_with_intrinsics.txt").write_text("# none\nq/x.jpg SIMPLE_RADIAL 320 240 250 160 120 0.01\n")
    got = read_queries_with_intrinsics(tmp_path / "*_queries_with_intrinsics.txt")
    assert [q.name for q in got] == [qs[0].name, "q/x.jpg"]
    bad = tmp_path / "bad.txt"
    for text, msg in [("q.jpg PINHOLE 320 240 250 250 160\n", r"bad\.txt:1: PINHOLE takes 4 params, got 3"),
                      ("q.jpg NOPE 320 240 1 2 3\n", "'NOPE' is not a COLMAP camera model"),
                      ("q.jpg PINHOLE 320 x 1 2 3 4\n", "must be integers"),
                      ("q.jpg\n", "expected 'name MODEL WIDTH HEIGHT PARAMS"),
                      ("", "no queries listed")]:
        bad.write_text(text)
        with pytest.raises(HlocFormatError, match=msg):
            read_queries_with_intrinsics(bad)
    with pytest.raises(HlocFormatError, match="no such query list"):
        read_queries_with_intrinsics(tmp_path / "nope.txt")


# ----------------------------------------------------------------------------- presist dataset from-hloc


def test_dataset_from_hloc_converts_the_principal_point_and_needs_no_images(hf, qds):
    ds, ref = load(qds), load(hf.dataset)
    assert ds.meta["image_files"] is False and not (qds / "images").exists()
    want = {im.name: im for im in ref.by_role("query")}
    assert {im.name for im in ds.images} == set(want) and all(im.role == "query" for im in ds.images)
    for im in ds.images:
        assert im.time == want[im.name].time  # the ISO times file, read as UTC
        # hloc's COLMAP params back in cameras.json's OpenCV convention: the store's own camera, exactly
        assert ds.cameras[im.camera].params == ref.cameras[want[im.name].camera].params
    assert len(ds.cameras) == 1


def test_dataset_from_hloc_with_images_errors_and_rerun(hf, qds, tmp_path, capsys):
    out = tmp_path / "withimg"
    assert main(["dataset", "from-hloc", str(hf.queries), "--times", str(hf.query_times), "--images", str(hf.images),
                 "--out", str(out)]) == 0
    ds = load(out)  # load() checks the files: symlinks to the images, sizes match the intrinsics
    assert ds.meta["image_files"] is True and all(ds.image_path(im.name).is_file() for im in ds.images)
    assert "principal point -0.5" in capsys.readouterr().out
    # a rerun replaces the dataset it made
    assert main(["dataset", "from-hloc", str(hf.queries), "--times", str(hf.query_times), "--out", str(out)]) == 0
    assert load(out).meta["image_files"] is False

    def err(*argv):
        assert main(["dataset", "from-hloc", *map(str, argv)]) == 2
        return capsys.readouterr().err

    some = tmp_path / "some.csv"
    names = [q.name for q in read_queries_with_intrinsics(hf.queries)]
    some.write_text(f"name,time\n{names[0]},2024-05-03T07:00:00\n")
    assert "5 of the 6 queries have no time" in err(hf.queries, "--times", some, "--out", tmp_path / "x")
    assert "give --times TIMES" in err(hf.queries, "--out", tmp_path / "x")
    assert "are not there" in err(hf.queries, "--times", hf.query_times, "--images", tmp_path, "--out", tmp_path / "x")
    wrong = tmp_path / "wrong.txt"
    wrong.write_text(hf.queries.read_text().replace(" 320 240 ", " 640 480 ", 1))
    assert "differs from camera" in err(wrong, "--times", hf.query_times, "--images", hf.images, "--out", tmp_path / "x")
    fish = tmp_path / "fish.txt"
    fish.write_text(f"{names[0]} FOV 320 240 250 250 160 120 0.1\n")
    assert "FOV is not one presist datasets take" in err(fish, "--times", hf.query_times, "--out", tmp_path / "x")
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    assert "is not a dataset" in err(hf.queries, "--times", hf.query_times, "--out", other)
    assert (other / "keep.txt").read_text() == "mine" and not (tmp_path / "x").exists()


# ----------------------------------------------------------------------------- presist localize --hloc


def _rows(path):
    return {r["image"]: r for r in map(json.loads, path.read_text().splitlines())}


def test_localize_hloc_on_a_from_hloc_dataset(hf, attached, qds, tmp_path, capsys):
    """The path as a user runs it: the attached hloc model, the dataset from hloc's query list (no
    images), hloc's h5 files. Same poses as with the store's own dataset (its cameras, its images)."""
    argv = ["--hloc", str(hf.features), str(hf.matches), str(hf.pairs)]
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    assert main(["localize", str(attached), str(qds), "--out", str(a), *argv]) == 0, capsys.readouterr().err
    assert main(["localize", str(attached), str(hf.dataset), "--out", str(b), *argv]) == 0
    ra, rb = _rows(a), _rows(b)
    assert set(ra) == set(rb) == set(hf.corr)
    assert all(ra[q]["n_matches"] == len(c.point3D_ids) for q, c in hf.corr.items())
    assert sum(r["success"] for r in ra.values()) >= 3
    for q in ra:
        assert ra[q]["time"] == rb[q]["time"]
        for k in ("n_kept", "n_inliers", "iterations", "success", "cam_from_map"):
            assert ra[q][k] == rb[q][k], (q, k)


def test_localize_refuses_a_dataset_without_queries(hf, attached, tmp_path, capsys):
    att_ds = json.loads((attached / "map.json").read_text())["dataset"]["path"]  # the attach's: map images only
    for extra in ([], ["--hloc", str(hf.features), str(hf.matches), str(hf.pairs)]):
        assert main(["localize", str(attached), att_ds, "--out", str(tmp_path / "r.jsonl"), *extra]) == 2
        err = capsys.readouterr().err
        assert "lists no query images" in err and "presist dataset from-hloc" in err
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    assert main(["localize", str(attached), att_ds, "--out", str(tmp_path / "r.jsonl"), "--correspondences",
                 str(empty)]) == 2
    assert "no queries in it: nothing to localize" in capsys.readouterr().err
    assert not (tmp_path / "r.jsonl").exists()


def test_plain_localize_says_what_a_dataset_without_images_needs(hf, tmp_path, qds, capsys):
    assert main(["localize", str(hf.mapdir), str(qds), "--out", str(tmp_path / "r.jsonl")]) == 2
    assert "has no image files" in capsys.readouterr().err


# ----------------------------------------------------------------------------- descriptor kinds


def _features_with(tmp_path, name, hf, make, attrs=None):
    """A copy of features.h5 whose map-image descriptors are make(n) (D, n)."""
    p = tmp_path / name
    rec = PersistentMap.load(hf.mapdir).reconstruction
    with h5py.File(p, "w") as f:
        for k, v in (attrs or {}).items():
            f.attrs[k] = v
        for im in rec.images.values():
            g = f.create_group(im.name)
            g.create_dataset("keypoints", data=np.array([p_.xy for p_ in im.points2D]) - 0.5)
            g.create_dataset("descriptors", data=make(im))
    return p


def test_descriptor_kind_recorded_and_plain_localize_refuses_non_sift(hf, tmp_path, capsys):
    pm = PersistentMap.load(hf.mapdir)
    rng = np.random.default_rng(0)
    row_of = {int(i): r for r, i in enumerate(pm.point_ids)}
    sift = pm.descriptors.astype(np.float32)

    def hardnet_like(im):  # 128-D, unit-L2 and signed, as HardNet / SOSNet
        d = rng.normal(size=(128, len(im.points2D))).astype(np.float32)
        return d / np.linalg.norm(d, axis=0)

    def sift_like(im):  # each observed keypoint carries its point's SIFT descriptor (non-negative)
        d = np.zeros((128, len(im.points2D)), np.float32)
        for j, p in enumerate(im.points2D):
            if p.has_point3D():
                d[:, j] = sift[row_of[int(p.point3D_id)]]
        return d

    base = ["attach", str(hf.sfm), "--images", str(hf.images), "--times", str(hf.map_times)]
    cases = [("feats-sosnet.h5", hardnet_like, None, [], "sosnet", "file name feats-sosnet.h5"),
             ("features.h5", hardnet_like, {"extractor": "HardNet"}, [], "hardnet", "attribute 'extractor'"),
             ("features.h5", hardnet_like, None, [], "unknown", "names no extractor"),
             ("features.h5", sift_like, None, ["--descriptor-kind", "sift"], "sift", "--descriptor-kind")]
    for i, (fname, make, attrs, extra, kind, source) in enumerate(cases):
        (tmp_path / str(i)).mkdir()
        feats = _features_with(tmp_path / str(i), fname, hf, make, attrs)
        out = tmp_path / str(i) / "map"
        assert main([*base, "--hloc-features", str(feats), "--out", str(out), *extra]) == 0, capsys.readouterr().err
        d = PersistentMap.load(out).meta["descriptors"]
        assert d["extractor"] == kind and source in d["extractor_from"], d
        rc = main(["localize", str(out), str(hf.dataset), "--out", str(tmp_path / str(i) / "r.jsonl"),
                   "--images", sorted(hf.corr)[0]])
        err = capsys.readouterr().err
        if kind == "sift":
            assert rc == 0, err  # SIFT: plain localize matches them
        else:
            assert rc == 2 and "plain presist localize matches SIFT" in err and "--hloc FEATURES_H5" in err, err
            assert (kind if kind != "unknown" else "unknown extractor") in err

    # SIFT's bins are non-negative: a SIFT kind on signed descriptors is an error, not a silent mismatch
    (tmp_path / "neg").mkdir()
    feats = _features_with(tmp_path / "neg", "feats-sift.h5", hf, hardnet_like)
    assert main([*base, "--hloc-features", str(feats), "--out", str(tmp_path / "neg" / "map")]) == 2
    assert "negative values, so they are not SIFT" in capsys.readouterr().err
    assert main([*base, "--descriptor-kind", "sift", "--out", str(tmp_path / "neg" / "m2")]) == 2
    assert "give --hloc-features too" in capsys.readouterr().err


def test_maps_without_a_recorded_extractor():
    from presist.mapping.features import descriptor_extractor

    assert descriptor_extractor({"descriptors": {"kind": "mean of track SIFT descriptors, unit-L2, x512, uint8 "
                                                         "(COLMAP database format)", "dtype": "uint8"}}) == "sift"
    assert descriptor_extractor({"descriptors": {"kind": "none"}}) == "none"
    assert descriptor_extractor({}) == "sift"  # a map built in memory: the format's SIFT
    assert descriptor_extractor({"descriptors": {"kind": "mean of track hloc descriptors, unit-L2, float32, 128-D",
                                                 "dtype": "float32"}}) == "unknown"


# ----------------------------------------------------------------------------- the adapter


def _query(hf, pm):
    q = max(hf.corr, key=lambda n: len(hf.corr[n].point3D_ids))
    c = hf.corr[q]
    camera = next(iter(pm.reconstruction.cameras.values()))
    return q, c, c.points2D + 0.5, list(range(len(c.point3D_ids))), c.point3D_ids.tolist(), camera


@pytest.mark.parametrize("which", BACKENDS)
def test_persistence_query_localizer_prunes_and_scatters_the_inlier_mask(hf, which, monkeypatch):
    pm = PersistentMap.load(hf.mapdir)
    base = backend(which).query_localizer
    cls = H.make_persistence_localizer(base)
    assert issubclass(cls, base) and H.make_persistence_localizer(base) is cls
    q, c, kpq, idxs, ids, camera = _query(hf, pm)
    t = _later(pm)
    loc = cls(pm.reconstruction, SEEDED, persistent_map=hf.mapdir, threshold=0.25)
    calls = []
    orig = base.localize

    def recorded(self, p2d, p_idx, p3d, cam):  # what reaches the base class's localize
        calls.append((list(p_idx), list(p3d)))
        return orig(self, p2d, p_idx, p3d, cam)

    monkeypatch.setattr(base, "localize", recorded)
    ret = loc.localize(kpq, idxs, ids, camera, query_time=t)
    monkeypatch.undo()
    keep = filter_correspondences(pm, c.points2D, c.point3D_ids, t, 0.25).keep
    assert 0 < keep.sum() < len(keep)
    assert calls[-1] == (np.flatnonzero(keep).tolist(), c.point3D_ids[keep].tolist())
    assert ret["cam_from_world"] is not None and ret["num_inliers"] >= 12
    mask = ret["inlier_mask"]
    assert mask.shape == (len(keep),) and not mask[~keep].any() and mask.sum() == ret["num_inliers"]
    np.testing.assert_array_equal(ret["persistence"]["keep"], keep)
    # hloc's own localize on the kept entries: the same pose and inliers
    plain = base(pm.reconstruction, SEEDED).localize(kpq, np.flatnonzero(keep).tolist(),
                                                      c.point3D_ids[keep].tolist(), camera)
    np.testing.assert_array_equal(plain["cam_from_world"].matrix(), ret["cam_from_world"].matrix())
    np.testing.assert_array_equal(np.asarray(plain["inlier_mask"]), mask[keep])


@pytest.mark.parametrize("which", BACKENDS)
def test_threshold_zero_is_the_base_localizer_and_config_is_honoured(hf, which):
    pm = PersistentMap.load(hf.mapdir)
    base = backend(which).query_localizer
    q, c, kpq, idxs, ids, camera = _query(hf, pm)
    ours = H.make_persistence_localizer(base)(pm.reconstruction, SEEDED, persistent_map=pm, threshold=0.0)
    ret = ours.localize(kpq, idxs, ids, camera, query_time=_later(pm))
    plain = base(pm.reconstruction, SEEDED).localize(kpq, idxs, ids, camera)
    assert ret["persistence"]["keep"].all()
    np.testing.assert_array_equal(plain["cam_from_world"].matrix(), ret["cam_from_world"].matrix())
    np.testing.assert_array_equal(np.asarray(plain["inlier_mask"]), ret["inlier_mask"])
    # the config reaches pycolmap: a 0.05 px inlier threshold keeps fewer inliers than 12 px
    tight = base(pm.reconstruction, {"estimation": {"ransac": {"max_error": 0.05, "random_seed": 0}}})
    got = tight.localize(kpq, idxs, ids, camera)
    assert got is None or got["num_inliers"] < plain["num_inliers"]


@pytest.mark.parametrize("which", BACKENDS)
def test_everything_pruned_still_returns_a_dict(hf, which):
    pm = PersistentMap.load(hf.mapdir)
    q, c, kpq, idxs, ids, camera = _query(hf, pm)
    strict = H.make_persistence_localizer(backend(which).query_localizer)(
        pm.reconstruction, SEEDED, persistent_map=pm, threshold=1.0)
    ret = strict.localize(kpq, idxs, ids, camera, query_time=_later(pm))
    assert ret["cam_from_world"] is None and ret["num_inliers"] == 0
    assert ret["inlier_mask"].shape == (len(ids),) and not ret["inlier_mask"].any()
    assert ret["persistence"]["n_kept"] == 0 and not ret["persistence"]["keep"].any()
    empty = strict.localize(kpq, [], [], camera, query_time=0.0)  # no correspondence at all
    assert empty["cam_from_world"] is None and empty["inlier_mask"].shape == (0,)


def test_query_time_takes_what_times_files_take(hf):
    pm = PersistentMap.load(hf.mapdir)
    q, c, kpq, idxs, ids, camera = _query(hf, pm)
    loc = H.make_persistence_localizer(hloc_port.QueryLocalizer)(pm.reconstruction, SEEDED, persistent_map=pm)
    t = _later(pm)
    want = loc.localize(kpq, idxs, ids, camera, query_time=t)
    for v in (iso(t), iso(t) + "Z", dt.datetime.fromtimestamp(t, dt.timezone.utc), str(t), np.float32(t)):
        got = loc.localize(kpq, idxs, ids, camera, query_time=v)
        assert got["persistence"]["query_time"] == t, v
        np.testing.assert_array_equal(got["persistence"]["keep"], want["persistence"]["keep"])
    with pytest.raises(TimesError, match="query_time: time 'tomorrow' is neither seconds nor an ISO 8601"):
        loc.localize(kpq, idxs, ids, camera, query_time="tomorrow")
    with pytest.raises(TypeError, match="query_time=t"):
        loc.localize(kpq, idxs, ids, camera)


@pytest.mark.parametrize("which", BACKENDS)
def test_pose_from_cluster_runs_the_adapter_and_missing_pairs_raise(hf, which, tmp_path):
    """Through pose_from_cluster's kwargs: the inlier mask lines up with hloc's log of the query."""
    be = backend(which)
    pm = PersistentMap.load(hf.mapdir)
    loc = H.make_persistence_localizer(be.query_localizer)(pm.reconstruction, SEEDED, persistent_map=pm)
    t = _later(pm)
    q, c, kpq, idxs, ids, camera = _query(hf, pm)
    db = {n for a, n in read_pairs(hf.pairs) if a == q}
    db_ids = [i for i, im in pm.reconstruction.images.items() if im.name in db]
    ret, log = be.pose_from_cluster(loc, q, camera, db_ids, hf.features, hf.matches, query_time=t)
    keep = filter_correspondences(pm, log["keypoints_query"] - 0.5, np.array(log["points3D_ids"]), t).keep
    assert len(log["points3D_ids"]) == len(c.point3D_ids) and 0 < keep.sum() < len(keep)
    assert ret["inlier_mask"].shape == (len(log["points3D_ids"]),) and not ret["inlier_mask"][~keep].any()
    assert ret["num_inliers"] >= 12 and ret["inlier_mask"].sum() == ret["num_inliers"]
    assert ret["camera"] is camera and log["num_matches"] >= len(c.point3D_ids)
    # a retrieved pair that matches.h5 lacks fails as in hloc (not skipped)
    import shutil

    from presist.mapping.hloc_io import HlocMatches as M

    fewer = tmp_path / "fewer.h5"
    shutil.copyfile(hf.matches, fewer)
    with M(hf.matches) as m:
        key, _ = m._find(q, pm.reconstruction.images[db_ids[0]].name)
    with h5py.File(fewer, "a") as f:
        del f[key]
    with pytest.raises(ValueError, match="Could not find pair"):
        be.pose_from_cluster(loc, q, camera, db_ids, hf.features, fewer, query_time=t)


@pytest.mark.skipif(hloc_L is None, reason="hloc is not importable (not on PyPI)")
def test_port_follows_hloc(hf):
    """The port gives hloc's correspondences, log and clusters."""
    pm = PersistentMap.load(hf.mapdir)
    rec = pm.reconstruction
    loc = hloc_L.QueryLocalizer(rec, SEEDED)
    camera = next(iter(rec.cameras.values()))
    for q in sorted(hf.corr):
        db = {n for a, n in read_pairs(hf.pairs) if a == q}
        db_ids = [i for i, im in rec.images.items() if im.name in db]
        r1, l1 = hloc_L.pose_from_cluster(loc, q, camera, db_ids, hf.features, hf.matches)
        r2, l2 = hloc_port.pose_from_cluster(loc, q, camera, db_ids, hf.features, hf.matches)
        assert l1["points3D_ids"] == l2["points3D_ids"] and l1["num_matches"] == l2["num_matches"]
        np.testing.assert_array_equal(l1["keypoints_query"], l2["keypoints_query"])
        assert l1["keypoint_index_to_db"][0] == l2["keypoint_index_to_db"][0]
        assert [(j, list(d)) for j, d in l1["keypoint_index_to_db"][1]] == l2["keypoint_index_to_db"][1]
        np.testing.assert_array_equal(r1["cam_from_world"].matrix(), r2["cam_from_world"].matrix())
        assert hloc_L.do_covisibility_clustering(db_ids, rec) == hloc_port.covisibility_clusters(db_ids, rec)


# ----------------------------------------------------------------------------- localize_sfm


def _sfm(hf, results, which, **kw):
    kw.setdefault("config", SEEDED)
    kw.setdefault("prepend_camera_name", True)  # the store's queries share basenames across sessions
    return H.localize_sfm(hf.sfm, hf.queries, hf.pairs, hf.features, hf.matches, results,
                          persistent_map=kw.pop("pmap", hf.mapdir), times=kw.pop("times", hf.query_times),
                          backend=which, log=lambda s: None, **kw)


@pytest.mark.parametrize("which", BACKENDS)
def test_localize_sfm_writes_hlocs_results_and_logs(hf, tmp_path, which):
    res = _sfm(hf, tmp_path / "results.txt", which, threshold=0.25)
    assert res.backend.startswith("hloc" if which == "hloc" else "presist.reloc.hloc_port")
    poses = read_poses(tmp_path / "results.txt")
    assert set(poses) == set(res.poses) == set(hf.corr) and res.n_queries == len(hf.corr)
    assert len(res.localized) >= 3
    for q in res.localized:
        np.testing.assert_allclose(poses[q], res.poses[q].matrix(), atol=1e-12)
    with open(tmp_path / "results.txt_logs.pkl", "rb") as f:
        logs = pickle.load(f)
    assert logs["persistence"]["threshold"] == 0.25 and set(logs["loc"]) == set(hf.corr)
    ds = load(hf.dataset)
    for q, qlog in logs["loc"].items():
        assert qlog["query_time"] == ds.image(q).time  # the ISO times file
        r = qlog["PnP_ret"]
        assert r["inlier_mask"].shape == (len(qlog["points3D_ids"]),)
        assert not r["inlier_mask"][~r["persistence"]["keep"]].any()
    # everything pruned: hloc's fallback pose (the first retrieved image's), nothing localized, no crash
    none = _sfm(hf, tmp_path / "none.txt", which, threshold=1.0)
    assert none.localized == [] and len(read_poses(tmp_path / "none.txt")) == len(hf.corr)
    # covisibility clustering: the same queries localized
    cl = _sfm(hf, tmp_path / "cl.txt", which, threshold=0.25, covisibility_clustering=True)
    assert set(cl.localized) == set(res.localized)


@pytest.mark.parametrize("which", BACKENDS)
def test_localize_sfm_at_threshold_zero_is_hlocs_loop(hf, tmp_path, which):
    """Nothing pruned: each query's pose and inliers are the base QueryLocalizer's on hloc's correspondences."""
    be = backend(which)
    res = _sfm(hf, tmp_path / "r0.txt", which, threshold=0.0, times={q: 0 for q in hf.corr})
    rec = PersistentMap.load(hf.mapdir).reconstruction
    plain = be.query_localizer(rec, SEEDED)
    qs = {q.name: q for q in read_queries_with_intrinsics(hf.queries)}
    for q, qlog in res.logs["loc"].items():
        ret, log = be.pose_from_cluster(plain, q, qs[q].camera(), qlog["db"], hf.features, hf.matches)
        assert log["points3D_ids"] == qlog["points3D_ids"]
        np.testing.assert_array_equal(np.asarray(ret["inlier_mask"]), qlog["PnP_ret"]["inlier_mask"])
        np.testing.assert_array_equal(ret["cam_from_world"].matrix(), res.poses[q].matrix())


def test_localize_sfm_errors(hf, tmp_path, attached):
    from presist.mapping.persistent_map import MapError

    with pytest.raises(TimesError, match="5 of the 6 queries have no time"):
        _sfm(hf, tmp_path / "r.txt", "port", times={sorted(hf.corr)[0]: "2024-05-03T07:00:00"})
    other = pycolmap.Reconstruction(str(hf.sfm))
    other.add_point3D(np.zeros(3), pycolmap.Track(), np.zeros(3, np.uint8))
    with pytest.raises(MapError, match="not in it .* attach the map to this model"):
        H.localize_sfm(other, hf.queries, hf.pairs, hf.features, hf.matches, tmp_path / "r.txt",
                       persistent_map=attached, times=hf.query_times, log=lambda s: None)
    with pytest.raises(HlocFormatError, match="matches: .*nope.h5: no such file"):
        H.localize_sfm(hf.sfm, hf.queries, hf.pairs, hf.features, tmp_path / "nope.h5", tmp_path / "r.txt",
                       persistent_map=attached, times=hf.query_times, log=lambda s: None)
    with pytest.raises(ValueError, match="backend: 'auto', 'hloc' or 'port'"):
        H.hloc_backend("colmap")
    assert not (tmp_path / "r.txt").exists()


@pytest.mark.skipif(hloc_L is None, reason="hloc is not importable (not on PyPI)")
@pytest.mark.parametrize("which", ["port", "hloc"])
def test_localize_sfm_gives_hlocs_main_results(hf, tmp_path, attached, which):
    """At a threshold that prunes nothing, localize_sfm writes hloc's own main()'s results file."""
    from pathlib import Path

    hloc_L.main(Path(hf.sfm), Path(hf.queries), Path(hf.pairs), Path(hf.features), Path(hf.matches),
                tmp_path / "hloc.txt", config=SEEDED, prepend_camera_name=True)
    _sfm(hf, tmp_path / "ours.txt", which, threshold=0.0, pmap=attached)
    assert (tmp_path / "ours.txt").read_text() == (tmp_path / "hloc.txt").read_text()
    logs = {}
    for who in ("hloc", "ours"):
        with open(tmp_path / f"{who}.txt_logs.pkl", "rb") as f:
            logs[who] = pickle.load(f)["loc"]
    assert set(logs["hloc"]) == set(logs["ours"]) == set(hf.corr)
    for q, theirs in logs["hloc"].items():
        mine = logs["ours"][q]
        assert [int(i) for i in theirs["points3D_ids"]] == mine["points3D_ids"]
        np.testing.assert_array_equal(np.asarray(theirs["PnP_ret"]["inlier_mask"]), mine["PnP_ret"]["inlier_mask"])


def test_placeholder_without_hloc():
    if H.HLOC_AVAILABLE:
        pytest.skip("hloc is installed")
    with pytest.raises(ImportError, match="needs hloc"):
        H.PersistenceQueryLocalizer(None)
    with pytest.raises(ImportError, match="backend='hloc' needs hloc"):
        H.hloc_backend("hloc")
