"""`presist extend` on a model presist did not build: plain pycolmap SfM of 8 fox photos (no presist
code in the SfM), attached with --dataset --database, extended by the next 3 photos (no odometry).
The full-size check (40 + 5 photos) is scripts/check_extend_fox.py."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from presist.mapping import PersistentMap
from presist.mapping import dataset as D
from presist.mapping.attach import attach
from tests.mapping.real_data import fox_dataset


@pytest.fixture(scope="module")
def fox_attached(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    import pycolmap

    from presist.mapping.sfm import quiet_colmap

    quiet_colmap(False)
    root = tmp_path_factory.mktemp("fox_extend")
    ds_root = fox_dataset(root / "dataset", n=11)
    lines = [json.loads(x) for x in (ds_root / "images.jsonl").read_text().splitlines() if x.strip()]
    for r in lines[8:]:  # a later session: the next day
        r["session"], r["time"] = "s1", r["time"] + 86400.0
    (ds_root / "images.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    names = [r["name"] for r in lines[:8]]
    db, sparse = root / "database.db", root / "sparse"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "OPENCV"
    pycolmap.extract_features(db, ds_root / "images", image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader)
    pycolmap.match_exhaustive(db)
    sparse.mkdir()
    models = pycolmap.incremental_mapping(db, ds_root / "images", sparse)
    assert models, "pycolmap registered no model"
    best = max(models, key=lambda k: models[k].num_reg_images())
    mapdir = root / "map8"
    attach(sparse / str(best), mapdir, dataset=ds_root, database=db, work=root / "attach.work", log=lambda s: None)
    return ds_root, mapdir


def test_extend_an_attached_pycolmap_model(fox_attached: tuple[Path, Path], tmp_path: Path) -> None:
    ds_root, mapdir = fox_attached
    pmap = PersistentMap.load(mapdir)
    assert pmap.meta["made_by"] == "presist attach"
    new = pmap.extend(D.load(ds_root), "s1", tmp_path / "map11", log=lambda s: None)
    x = new.meta["extensions"][-1]
    assert x["odometry"] is None and x["registered_by_features"] == 3 and x["inliers_median"] > 100
    assert x["new_points"] > 50 and x["old_points_detected"] > 100
    np.testing.assert_array_equal(new.point_ids[:len(pmap)], pmap.point_ids)
    assert new.meta["sessions"] == ["s0", "s1"]
    # Registered where the photos were taken: the attached map's Sim3 to transforms.json (truth).
    # Beyond the 8 frames the model spans, so within a few % of its extent (the 40-frame check of
    # scripts/check_extend_fox.py: as close as the model's own photos).
    al, own = x["alignment"], pmap.meta["alignment"]
    assert al["images"] == 3 and al["center_error_median"] < 0.05 * own["gt_extent"]
    assert al["rotation_error_median_deg"] < 3.0 * max(own["rotation_error_max_deg"], 0.5), (al, own)
    # The model opens in pycolmap with the new images and points.
    import pycolmap

    rec = pycolmap.Reconstruction(str(tmp_path / "map11" / "sparse"))
    assert rec.num_reg_images() == pmap.reconstruction.num_reg_images() + 3
    assert rec.num_points3D() == len(new)
