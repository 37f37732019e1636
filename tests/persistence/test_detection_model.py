"""The detection model's home (presist.persistence.detection_model): one class for the query side's
evidence (reloc.evidence) and extend's walk evidence (mapping.extend), re-exported where it was."""
from __future__ import annotations

import pickle

import numpy as np
import pytest

from presist.persistence.detection_model import DetectionModel, EvidenceError

TABLE = [[0.5, 0.6, 0.7], [0.6, 0.7, 0.8], [0.7, 0.8, 0.9]]


def test_reloc_names_are_the_same_objects_and_old_pickles_load() -> None:
    from presist.reloc import evidence
    from presist.reloc.evidence import model as old_home

    assert evidence.DetectionModel is old_home.DetectionModel is DetectionModel
    assert old_home.EvidenceError is EvidenceError and issubclass(EvidenceError, ValueError)
    m = DetectionModel(p_miss=TABLE, p_false=0.02)
    assert pickle.loads(pickle.dumps(m)) == m
    # A pickle written when the class lived in reloc.evidence.model names that module: it still loads.
    old = pickle.dumps(m, protocol=0).replace(  # protocol 0: names are newline-ended text
        b"presist.persistence.detection_model", b"presist.reloc.evidence.model")
    assert b"presist.reloc.evidence.model" in old and pickle.loads(old) == m


def test_an_unknown_angle_or_scale_is_the_last_bin() -> None:
    """nan (unknown) looks up the last bin, as inf (no map view) and values beyond the last edge do:
    the bin where a present point is missed most, so an unknown look weighs least."""
    m = DetectionModel(p_miss=TABLE, p_false=0.02)
    ai, si = m.bins(np.array([np.nan, 5.0, np.inf, 5.0]), np.array([1.0, np.nan, 1.0, 0.0]))
    assert ai.tolist() == [2, 0, 2, 0] and si.tolist() == [0, 2, 0, 2]
    assert m.p_miss_at(np.array([np.nan]), np.array([1.0])).tolist() == [0.7]
    assert m.p_miss_at(np.array([5.0]), np.array([1.0])).tolist() == [0.5]


def test_of_map_reads_map_json_over_the_built_in_calibration(tmp_path) -> None:
    class Meta:
        def __init__(self, meta):
            self.meta, self.root = meta, tmp_path

    assert DetectionModel.of_map(Meta({})) == DetectionModel()
    own = DetectionModel.of_map(Meta({"detection_model": {"p_miss": 0.4, "p_false": 0.1}}))
    assert own.p_miss == 0.4 and own.detector == "inlier" and own.session_rho is None  # an old stored model
    with pytest.raises(EvidenceError, match="map.json: detection_model"):
        DetectionModel.of_map(Meta({"detection_model": {"p_miss": 2.0}}))
