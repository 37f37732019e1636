"""The approximate matcher (method hnsw, faiss HNSW): reproducible, close to the exact ratio-test
matches on real SIFT of the tiny map, masks that never return a pruned row, no rebuild per kept set."""
from __future__ import annotations

import numpy as np
import pytest

from presist.persistence.filter import FilterBank
from presist.reloc.matching import DescriptorMatcher, HnswIndex, MapMatcher, MatchConfig, MatchConfigError
from presist.reloc.pruning import PruneConfig, prune
from tests.tiny_map import tiny_map

pytest.importorskip("faiss")

DAY = 86400.0


def _unit(a: np.ndarray) -> np.ndarray:
    return (a / np.linalg.norm(a, axis=1, keepdims=True)).astype(np.float32)


def _planted(seed: int, n_ref: int = 3000, n_true: int = 300, n_noise: int = 300):
    rng = np.random.default_rng(seed)
    ref = _unit(np.abs(rng.normal(size=(n_ref, 128))))
    pick = rng.choice(n_ref, n_true, replace=False)
    q = np.vstack([_unit(ref[pick] + 0.03 * rng.normal(size=(n_true, 128))),
                   _unit(np.abs(rng.normal(size=(n_noise, 128))))])
    return ref, q, pick


def _pairs(m) -> set[tuple[int, int]]:
    return set(zip(m.query_idx.tolist(), m.map_idx.tolist()))


def test_two_builds_give_identical_neighbours_and_matches():
    ref, q, _ = _planted(0)
    keep = np.random.default_rng(1).random(len(ref)) < 0.7
    a = DescriptorMatcher(ref, {"method": "hnsw"})
    b = DescriptorMatcher(ref, {"method": "hnsw"})
    assert a.method == b.method == "hnsw"
    for mask in (None, keep):
        ia, da = a.knn2(q, mask)
        ib, db = b.knn2(q, mask)
        np.testing.assert_array_equal(ia, ib)
        np.testing.assert_array_equal(da, db)
        ma, mb = a.match(q, mask), b.match(q, mask)
        assert ma.query_idx.tolist() == mb.query_idx.tolist() and ma.map_idx.tolist() == mb.map_idx.tolist()


def test_masked_search_returns_only_kept_rows_and_finds_the_planted_ones():
    ref, q, pick = _planted(2)
    rng = np.random.default_rng(3)
    keep = rng.random(len(ref)) < 0.5
    index = HnswIndex(ref, ef_search=32)  # random rows (no structure) need a wider walk than SIFT
    idx, d2 = index.search(q, keep)
    found = np.isfinite(d2)
    assert found.all()  # half the rows are left: every query gets two neighbours
    assert keep[idx].all()
    # A planted query whose point was kept finds it (the nearest kept row by far) almost always:
    # random 128-D rows are HNSW's hard case (no structure to walk along; half of them masked), the
    # accuracy on real SIFT is checked below.
    kept_planted = keep[pick]
    assert np.mean(idx[: len(pick)][kept_planted, 0] == pick[kept_planted]) > 0.97
    # Squared distances are the true ones of the rows returned, up to the fp16 storage of the rows
    # (half a unit in the 11th bit of each component); float32 storage: exact.
    true = ((q[:, None, :] - ref[idx]) ** 2).sum(-1)
    np.testing.assert_allclose(d2, true, rtol=2e-3, atol=2e-4)
    flat = HnswIndex(ref, ef_search=32, storage="flat")
    fi, fd = flat.search(q, keep)
    np.testing.assert_allclose(fd, ((q[:, None, :] - ref[fi]) ** 2).sum(-1), rtol=1e-4, atol=1e-5)
    # Everything masked: no neighbour, no match; the next unmasked search sees every row again.
    none_idx, none_d2 = index.search(q, np.zeros(len(ref), bool))
    assert np.isinf(none_d2).all() and (none_idx == 0).all()
    assert len(DescriptorMatcher(ref, {"method": "hnsw"}).match(q, np.zeros(len(ref), bool))) == 0
    idx_all, _ = index.search(q[: len(pick)])
    assert np.mean(idx_all[:, 0] == pick) > 0.97
    with pytest.raises(ValueError, match="keep mask"):
        index.search(q, keep[:-1])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from presist.mapping import PersistentMap
    from presist.mapping.dataset import load
    from presist.mapping.features import descriptors_to_float
    from presist.reloc.localize import Localizer, select_queries

    ds_dir, _, mapdir = tiny_map(tmp_path_factory)
    ds, pmap = load(ds_dir), PersistentMap.load(mapdir)
    loc = Localizer(pmap, {"match": {"method": "brute"}})
    queries = select_queries(ds)
    feats = [descriptors_to_float(loc.features(ds, im.name)[1]) for im in queries]
    return pmap, loc.desc, queries, feats


def test_recall_of_the_exact_ratio_test_matches_on_real_sift(tiny):
    """HNSW at the default settings finds >= 98 % of the exact matcher's ratio-test matches on the
    tiny map's real SIFT (map points vs its query images), and adds at most 2 % others (a missed
    second neighbour lets an ambiguous feature through); under a survival mask as well."""
    pmap, desc, queries, feats = tiny
    assert len(desc) > 500 and sum(len(f) for f in feats) > 1000
    exact = DescriptorMatcher(desc, {"method": "brute"})
    approx = DescriptorMatcher(desc, MatchConfig())  # the default is hnsw
    assert approx.method == "hnsw"
    t_late = max(im.time for im in queries)
    keep = prune(pmap.bank, t_late, None, PruneConfig()).keep
    for mask in (None, keep):
        n_exact = hit = extra = 0
        for q in feats:
            e, a = _pairs(exact.match(q, mask)), _pairs(approx.match(q, mask))
            n_exact += len(e)
            hit += len(e & a)
            extra += len(a - e)
        assert n_exact > 200
        assert hit >= 0.98 * n_exact, (hit, n_exact)
        assert extra <= 0.02 * n_exact, (extra, n_exact)


def test_prune_before_matching_masks_the_one_graph(tiny):
    """Pruning before matching with hnsw searches the whole-map graph under the kept mask: the
    graph is built once, whatever the kept set, and results equal a masked search of it."""
    pmap, desc, queries, feats = tiny
    mm = MapMatcher(desc, {"method": "hnsw"})
    mm.prepare(True)
    graph = mm.full._hnsw
    pc = PruneConfig(threshold=0.25, before_matching=True)
    for im, q in zip(queries, feats):
        st = mm.match(q, im.time, pmap.bank, pc)
        keep = prune(pmap.bank, im.time, None, pc).keep
        ref = mm.full.match(q, None if keep.all() else keep)
        assert st.query_idx.tolist() == ref.query_idx.tolist() and st.map_idx.tolist() == ref.map_idx.tolist()
        assert keep[st.map_idx].all()
        assert mm.full._hnsw is graph and mm._pcache is None  # nothing gathered, nothing rebuilt
    # A constructed bank with short-lived points makes sure a mask is exercised.
    bank = FilterBank.from_quantiles(np.where(np.arange(len(desc)) % 3 == 0, 0.3, 30.0) * DAY,
                                     np.where(np.arange(len(desc)) % 3 == 0, 0.9, 90.0) * DAY,
                                     t0=np.zeros(len(desc)))
    st = mm.match(feats[0], 3 * DAY, bank, pc)
    assert st.info["cache"] == "mask"
    assert len(st.map_idx) and (st.map_idx % 3 != 0).all()
    assert mm.full._hnsw is graph


def test_hnsw_options_are_checked():
    with pytest.raises(MatchConfigError, match="hnsw_ef_search"):
        MatchConfig(hnsw_ef_search=1)
    with pytest.raises(MatchConfigError, match="hnsw_m"):
        MatchConfig(hnsw_m=0)
    with pytest.raises(MatchConfigError, match="hnsw_storage"):
        MatchConfig(hnsw_storage="int4")
    with pytest.raises(MatchConfigError, match="hnsw_threads"):
        MatchConfig(hnsw_threads=-1)
    assert MatchConfig().method == "hnsw"


def test_search_threads_change_nothing_but_the_time_and_are_restored():
    """hnsw_threads sets faiss's OpenMP threads for the search only: the same neighbours and matches
    as the default, masked or not, and the process's setting is back after the search; the
    results' configuration (config_id, resume) does not depend on it."""
    import faiss

    from presist.reloc.localize import LocalizeConfig

    ref, q, _ = _planted(4)
    keep = np.random.default_rng(5).random(len(ref)) < 0.7
    default = DescriptorMatcher(ref, {"method": "hnsw"})
    one = DescriptorMatcher(ref, {"method": "hnsw", "hnsw_threads": 1}, hnsw_index=default._hnsw.index)
    assert one._hnsw.threads == 1 and default._hnsw.threads == 0
    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(2)
    try:
        for mask in (None, keep):
            i0, d0 = default.knn2(q, mask)
            i1, d1 = one.knn2(q, mask)
            assert faiss.omp_get_max_threads() == 2  # restored after the one-thread search
            np.testing.assert_array_equal(i0, i1)
            np.testing.assert_array_equal(d0, d1)
            m0, m1 = default.match(q, mask), one.match(q, mask)
            assert _pairs(m0) == _pairs(m1) and len(m0) > 0
    finally:
        faiss.omp_set_num_threads(before)
    assert LocalizeConfig(match={"hnsw_threads": 1}).to_dict() == LocalizeConfig().to_dict()
