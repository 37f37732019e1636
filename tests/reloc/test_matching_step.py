"""The matching step: masked exact search, the torch backend, the prune-before-matching cache,
bag-of-words retrieval with its full-map fallback (constructed descriptors)."""
from __future__ import annotations

import numpy as np
import pytest

from presist.persistence.filter import FilterBank
from presist.reloc.matching import DescriptorMatcher, ExactIndex, MapMatcher, MatchConfig, MatchConfigError
from presist.reloc.pruning import PruneConfig, prune
from presist.reloc.retrieval import BowIndex, RetrievalConfig, RetrievalConfigError

DAY = 86400.0


def _unit(a: np.ndarray) -> np.ndarray:
    return (a / np.linalg.norm(a, axis=1, keepdims=True)).astype(np.float32)


def _planted(rng: np.random.Generator, n_ref: int, n_true: int, n_noise: int, sigma: float = 0.02):
    ref = _unit(np.abs(rng.normal(size=(n_ref, 128))))
    pick = rng.choice(n_ref, n_true, replace=False)
    q = np.vstack([_unit(ref[pick] + sigma * rng.normal(size=(n_true, 128))),
                   _unit(np.abs(rng.normal(size=(n_noise, 128))))])
    return ref, q, pick


def test_masked_search_equals_a_search_over_the_kept_rows():
    rng = np.random.default_rng(0)
    ref, q, _ = _planted(rng, 900, 150, 150)
    keep = rng.random(900) < 0.6
    rows = np.flatnonzero(keep)
    index = ExactIndex(ref, block_entries=20_000)  # several blocks
    idx_m, d2_m = index.search(q, keep)
    idx_f, d2_f = ExactIndex(ref[rows]).search(q)
    np.testing.assert_array_equal(idx_m, rows[idx_f])
    np.testing.assert_allclose(d2_m, d2_f, rtol=1e-5, atol=1e-5)
    # The mask does not stick: the next unmasked search sees every row again.
    idx_all, _ = index.search(q)
    full = ((q[:, None, :] - ref[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(idx_all, np.argsort(full, axis=1)[:, :2])
    # All rows masked: no neighbour, and no ratio-test match.
    m = DescriptorMatcher(ref).match(q, np.zeros(900, bool))
    assert len(m) == 0


def test_torch_matcher_gives_the_numpy_matches():
    pytest.importorskip("torch")
    rng = np.random.default_rng(1)
    ref, q, pick = _planted(rng, 2000, 300, 300, sigma=0.03)
    a = DescriptorMatcher(ref, {"method": "brute", "backend": "numpy", "block_entries": 100_000})
    b = DescriptorMatcher(ref, {"method": "brute", "backend": "torch", "device": "cpu", "block_entries": 100_000})
    ia, da = a.knn2(q)
    ib, db = b.knn2(q)
    np.testing.assert_array_equal(ia, ib)
    np.testing.assert_allclose(da, db, rtol=1e-4, atol=1e-5)
    ma, mb = a.match(q), b.match(q)
    assert ma.query_idx.tolist() == mb.query_idx.tolist() and ma.map_idx.tolist() == mb.map_idx.tolist()
    assert 250 <= len(ma) < 600  # the planted ones and few of the noise rows pass the ratio test
    assert set(ma.map_idx[ma.query_idx < 300].tolist()) <= set(pick.tolist())
    # Masks work the same on both.
    keep = rng.random(2000) < 0.5
    assert a.match(q, keep).map_idx.tolist() == b.match(q, keep).map_idx.tolist()


def _bank(rng: np.random.Generator, n: int) -> FilterBank:
    # Survival medians spread over 1..20 days: points drop out one after another as t grows.
    q25 = rng.uniform(0.5, 20, n) * DAY
    return FilterBank.from_quantiles(q25, q25 * 3, t0=np.zeros(n))


def test_prune_before_matching_cache_is_exact_as_the_kept_set_changes():
    rng = np.random.default_rng(2)
    ref, q, _ = _planted(rng, 1500, 200, 100)
    bank = _bank(rng, 1500)
    pc = PruneConfig(threshold=0.25, before_matching=True)
    mm = MapMatcher(ref, {"method": "brute", "recache_fraction": 0.2})
    caches = []
    for t in [4 * DAY, 4.01 * DAY, 4.3 * DAY, 20 * DAY, 3 * DAY, 40 * DAY]:
        step = mm.match(q, t, bank, pc)
        caches.append(step.info["cache"])
        rows = np.flatnonzero(prune(bank, t, None, pc).keep)
        fresh = DescriptorMatcher(ref[rows], {"method": "brute"}).match(q)
        assert step.query_idx.tolist() == fresh.query_idx.tolist()
        assert step.map_idx.tolist() == rows[fresh.map_idx].tolist()
        assert step.n_matches == step.n_kept == len(fresh)
        assert step.info["n_searched"] == len(rows)
    # Small shrinkage reuses the gathered rows (masked); a big drop or a point coming back re-gathers.
    assert caches[0] == "gathered" and caches[1] == "hit"
    assert caches[3] == "gathered" and caches[4] == "gathered"


def test_masked_flann_skips_the_masked_rows():
    rng = np.random.default_rng(6)
    ref, q, pick = _planted(rng, 3000, 200, 0)
    keep = np.ones(3000, bool)
    keep[pick[:50]] = False  # the targets of the first 50 queries have gone
    m = DescriptorMatcher(ref, {"method": "flann"}).match(q, keep)
    assert keep[m.map_idx].all()
    hit = m.map_idx == pick[m.query_idx]
    assert hit[m.query_idx >= 50].all() and len(m) >= 0.9 * 150
    # In the matching step: one FLANN index, masked, reused while the kept set shrinks.
    bank = _bank(rng, 3000)
    mm = MapMatcher(ref, {"method": "auto", "flann_above": 1000})
    pc = PruneConfig(threshold=0.25)
    steps = [mm.match(q, t, bank, pc) for t in (4 * DAY, 4.05 * DAY)]
    assert [s.info["cache"] for s in steps] == ["gathered", "hit"]
    assert mm._pcache[1].method == "flann"
    for t, st in zip((4 * DAY, 4.05 * DAY), steps):
        assert prune(bank, t, st.map_idx, pc).keep.all()


def test_prune_after_matching_keeps_the_full_map_ratio_test():
    rng = np.random.default_rng(3)
    ref, q, _ = _planted(rng, 800, 200, 50)
    bank = _bank(rng, 800)
    t = 6 * DAY
    pc = PruneConfig(threshold=0.25, before_matching=False)
    step = MapMatcher(ref, {"method": "brute"}).match(q, t, bank, pc)
    m = DescriptorMatcher(ref, {"method": "brute"}).match(q)
    keep = prune(bank, t, m.map_idx, pc).keep
    assert step.n_matches == len(m)
    assert step.map_idx.tolist() == m.map_idx[keep].tolist() and step.n_kept == int(keep.sum())
    assert step.n_kept < step.n_matches


@pytest.mark.parametrize("method", ["brute", "hnsw"])
def test_retired_points_stay_in_the_ratio_test_and_are_never_matched(method):
    """References (a compacted map's retired points) make the whole-map ratio test what it was
    before the compaction: a map row with a near-twin among them fails it, a query whose nearest
    neighbour is one of them gets no match; pruning before matching leaves them out like every
    pruned row; without references the matcher is unchanged."""
    rng = np.random.default_rng(7)
    ref, q, pick = _planted(rng, 900, 200, 50)
    active, retired = np.arange(600), np.arange(600, 900)  # the map after compacting rows 600..
    conf = {"method": method}
    bank = FilterBank(np.ones(600), np.full(600, 1e9), 0.0)  # every active point alive
    pc = PruneConfig(threshold=0.25, before_matching=False)
    whole = DescriptorMatcher(ref, conf).match(q)  # the map before compaction
    with_refs = MapMatcher(ref[active], conf, references=ref[retired])
    step = with_refs.match(q, 1.0, bank, pc)
    expect = whole.map_idx < 600  # the same ratio test; matches to retired rows dropped
    assert step.query_idx.tolist() == whole.query_idx[expect].tolist()
    assert step.map_idx.tolist() == whole.map_idx[expect].tolist() and step.map_idx.max() < 600
    m = with_refs.match_whole(q)
    assert m.map_idx.tolist() == whole.map_idx[expect].tolist()
    # Without them the queries of the retired rows find a wrong active row more often, and a
    # row whose twin was retired passes: the test is less selective.
    twin = _unit(ref[:50] + 0.01 * rng.normal(size=(50, 128)))  # rows 0..49 get near-twins
    ref2 = np.vstack([ref[active], twin])
    q2 = _unit(ref[:50] + 0.02 * rng.normal(size=(50, 128)))
    strict = MapMatcher(ref2[:600], conf, references=ref2[600:]).match(q2, 1.0, bank, pc)
    loose = MapMatcher(ref2[:600], conf).match(q2, 1.0, bank, pc)
    assert strict.n_kept < 10 < loose.n_kept
    before = MapMatcher(ref2[:600], conf, references=ref2[600:]).match(q2, 1.0, bank,
                                                                      PruneConfig(threshold=0.25, before_matching=True))
    assert before.map_idx.tolist() == loose.map_idx.tolist() and before.map_idx.max() < 600
    with pytest.raises(ValueError, match="reference descriptors have 64"):
        MapMatcher(ref[active], conf, references=ref[retired][:, :64])


def _image_world(rng: np.random.Generator, n_images: int = 30, per_image: int = 120, overlap: int = 40):
    """A strip of map images, each seeing ``per_image`` points, neighbours sharing ``overlap``."""
    stride = per_image - overlap
    n = stride * (n_images - 1) + per_image
    ref = _unit(np.abs(rng.normal(size=(n, 128))))
    image_rows = [np.arange(i * stride, i * stride + per_image) for i in range(n_images)]
    return ref, image_rows


@pytest.mark.parametrize("levels", [1, 2])
def test_bow_retrieval_finds_the_image_the_query_sees(levels):
    rng = np.random.default_rng(4)
    ref, image_rows = _image_world(rng)
    index = BowIndex(ref, image_rows, {"num_words": 64, "k": 3, "levels": levels})
    assert index.vocab.size == 64 and index.words.max() < 64
    seen = image_rows[17][10:110]
    q = _unit(ref[seen] + 0.02 * rng.normal(size=(len(seen), 128)))
    images, scores = index.query(q)
    assert images[0] == 17 and {16, 18} & set(images.tolist()) and scores[0] > scores[-1]
    cand = index.candidates(images)
    assert np.array_equal(cand, np.unique(np.concatenate([image_rows[i] for i in images])))
    assert index.query(q, k=100)[0].size == len(image_rows)


def test_retrieval_matching_and_its_full_map_fallback():
    rng = np.random.default_rng(5)
    ref, image_rows = _image_world(rng)
    seen = image_rows[5][:100]
    q = np.vstack([_unit(ref[seen] + 0.02 * rng.normal(size=(100, 128))), _unit(np.abs(rng.normal(size=(50, 128))))])
    conf = {"method": "brute", "retrieval": {"method": "bow", "k": 3, "num_words": 64, "min_matches": 30}}
    calls = []

    def visibility():
        calls.append(1)
        return image_rows

    mm = MapMatcher(ref, conf, visibility=visibility)
    step = mm.match(q)
    assert not step.info["fallback"] and 5 in step.info["retrieved"]
    assert step.info["n_searched"] == step.info["n_candidates"] < len(ref) // 3
    assert set(step.map_idx[step.query_idx < 100].tolist()) <= set(seen.tolist())
    assert step.n_kept >= 95
    mm.match(q)
    assert len(calls) == 1  # the index is built once
    # Features of no map image: too few matches from the retrieved images -> exact full map.
    noise = _unit(np.abs(rng.normal(size=(60, 128))))
    fb = mm.match(noise)
    full = DescriptorMatcher(ref, {"method": "brute"}).match(noise)
    assert fb.info["fallback"] and fb.info["n_searched"] == len(ref)
    assert fb.map_idx.tolist() == full.map_idx.tolist()
    # Retrieval with pruning before matching: survival only over the candidates.
    bank = _bank(rng, len(ref))
    pc = PruneConfig(threshold=0.25)
    st = mm.match(q, 4 * DAY, bank, pc)
    cand = np.unique(np.concatenate([image_rows[i] for i in st.info["retrieved"]]))
    kept = cand[prune(bank, 4 * DAY, cand, pc).keep]
    if not st.info["fallback"]:
        assert st.info["n_searched"] == len(kept) and set(st.map_idx.tolist()) <= set(kept.tolist())
    # No visibility (an attached map without images): the whole map, silently.
    info = MapMatcher(ref, conf).match(q).info
    assert "retrieved" not in info and info["n_searched"] == len(ref)


def test_bad_options():
    with pytest.raises(MatchConfigError, match="backend"):
        MatchConfig(backend="jax")
    with pytest.raises(MatchConfigError, match="device"):
        MatchConfig(device="tpu")
    with pytest.raises(RetrievalConfigError, match="method"):
        MatchConfig(retrieval={"method": "netvlad"})
    with pytest.raises(RetrievalConfigError, match="k"):
        RetrievalConfig(k=0)
    with pytest.raises(RetrievalConfigError, match="levels"):
        RetrievalConfig(levels=3)
    with pytest.raises(RetrievalConfigError, match="unknown|known"):
        RetrievalConfig.from_dict({"kk": 3})


def test_default_prunes_before_exact_search_and_after_the_hnsw_graph() -> None:
    """before_matching None (default): before for exact search, after for HNSW; explicit values win;
    pruning off never prunes before."""
    assert PruneConfig().prunes_before("brute") and PruneConfig().prunes_before("flann")
    assert not PruneConfig().prunes_before("hnsw")
    assert PruneConfig(before_matching=True).prunes_before("hnsw")
    assert not PruneConfig(before_matching=False).prunes_before("brute")
    assert not PruneConfig(enabled=False, before_matching=True).prunes_before("brute")
