"""The map's saved HNSW graph (mapping.descriptor_index): written by PersistentMap.save, opened
memory-mapped by PersistentMap.descriptor_index, the same graph as one built in memory, rebuilt once
(and written back) when missing, stale or unreadable."""
from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from presist.mapping import descriptor_index as di
from presist.mapping.persistent_map import PersistentMap
from presist.persistence.filter import FilterBank

faiss = pytest.importorskip("faiss")


def _map(root, n=1500, seed=0) -> PersistentMap:
    import pycolmap

    rng = np.random.default_rng(seed)
    # SIFT-like: uint8 rows with structure (a few prototypes plus noise), so the graph has a shape.
    protos = rng.integers(0, 120, (40, 128))
    desc = np.clip(protos[rng.integers(0, 40, n)] + rng.integers(0, 60, (n, 128)), 0, 255).astype(np.uint8)
    q25 = np.full(n, 86400.0)
    bank = FilterBank.from_quantiles(q25, 3 * q25, t0=np.zeros(n))
    return PersistentMap(root=root, reconstruction=pycolmap.Reconstruction(), point_ids=np.arange(10, 10 + n),
                         xyz=rng.normal(size=(n, 3)), q25=q25, q75=3 * q25, k=bank.k, lam=bank.lam, t0=bank.t0,
                         votes=np.zeros(n, np.int32), bank=bank, descriptors=desc)


def _queries(pmap: PersistentMap, seed=1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = pmap.unit_descriptors()
    q = u[rng.choice(len(u), 200, replace=False)] + 0.05 * rng.random((200, u.shape[1]), dtype=np.float32)
    return (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)


def _search(index, q, keep=None):
    from presist.reloc.matching import HnswIndex

    return HnswIndex(None, index=index, ef_search=12).search(q, keep)


def test_save_writes_the_graph_and_load_maps_it_the_same_graph_as_an_in_memory_build(tmp_path):
    pmap = _map(tmp_path / "m")
    pmap.save()
    assert (tmp_path / "m" / di.INDEX_FILE).is_file() and (tmp_path / "m" / di.META_FILE).is_file()
    meta = json.loads((tmp_path / "m" / "map.json").read_text())["descriptor_index"]
    assert meta["build_s"] > 0 and not meta["reused"]
    side = json.loads((tmp_path / "m" / di.META_FILE).read_text())
    assert side["fingerprint"] == di.fingerprint(pmap.point_ids, pmap.descriptors) and side["points"] == len(pmap)

    loaded = PersistentMap.load(tmp_path / "m")
    assert loaded.load_s is not None and loaded.load_s > 0
    msgs: list[str] = []
    idx = loaded.descriptor_index(log=msgs.append)
    assert idx.source == "file" and idx.mmap and not msgs and len(idx) == len(pmap)
    assert loaded.descriptor_index() is idx  # held: opened once per map
    fresh = di.build_hnsw(loaded.unit_descriptors())  # what reloc.matching.HnswIndex builds in a query
    q = _queries(loaded)
    keep = np.random.default_rng(2).random(len(pmap)) < 0.6
    for mask in (None, keep):
        ia, da = _search(idx.index, q, mask)
        ib, db = _search(fresh, q, mask)
        np.testing.assert_array_equal(ia, ib)
        np.testing.assert_array_equal(da, db)
    # The graph is the in-memory one, byte for byte.
    assert bytes(faiss.serialize_index(fresh)) == (tmp_path / "m" / di.INDEX_FILE).read_bytes()


def test_a_save_of_the_same_points_reuses_the_graph_and_a_change_rebuilds_it(tmp_path):
    pmap = _map(tmp_path / "a")
    pmap.save()
    loaded = PersistentMap.load(tmp_path / "a")
    loaded.meta["note"] = "filters changed, points not"
    loaded.save(tmp_path / "b")
    meta = json.loads((tmp_path / "b" / "map.json").read_text())["descriptor_index"]
    assert meta["reused"]  # copied from a's file, not built again
    assert (tmp_path / "b" / di.INDEX_FILE).read_bytes() == (tmp_path / "a" / di.INDEX_FILE).read_bytes()
    # A descriptor changed in place (same array object): the fingerprint catches it.
    loaded.descriptors[0, :8] = 255
    loaded.save(tmp_path / "c")
    meta = json.loads((tmp_path / "c" / "map.json").read_text())["descriptor_index"]
    assert not meta["reused"]
    c = PersistentMap.load(tmp_path / "c")
    assert c.descriptor_index(log=pytest.fail).source == "file"
    # index=False: no graph written; the first use builds it and writes it back, with a message.
    pmap.save(tmp_path / "d", index=False)
    assert not (tmp_path / "d" / di.INDEX_FILE).exists()
    msgs: list[str] = []
    d = PersistentMap.load(tmp_path / "d").descriptor_index(log=msgs.append)
    assert d.source == "rebuilt" and len(msgs) == 1 and "no descriptor_index.faiss" in msgs[0] and "saved" in msgs[0]
    assert PersistentMap.load(tmp_path / "d").descriptor_index(log=pytest.fail).source == "file"


def test_a_stale_or_broken_index_is_rebuilt_once_with_a_message(tmp_path):
    root = tmp_path / "m"
    _map(root).save()
    # Another writer changed the descriptors (the point set is the same size): stale.
    desc = np.load(root / "descriptors.npy")
    desc[5] = desc[6]
    np.save(root / "descriptors.npy", desc)
    msgs: list[str] = []
    idx = PersistentMap.load(root).descriptor_index(log=msgs.append)
    assert idx.source == "rebuilt" and "stale" in idx.note and "stale" in msgs[0] and "saved to" in msgs[0]
    again = PersistentMap.load(root).descriptor_index(log=pytest.fail)  # rebuilt once: now current
    assert again.source == "file"
    # A truncated graph file: unreadable, rebuilt.
    data = (root / di.INDEX_FILE).read_bytes()
    (root / di.INDEX_FILE).write_bytes(data[: len(data) // 3])
    msgs.clear()
    assert PersistentMap.load(root).descriptor_index(log=msgs.append).source == "rebuilt"
    assert "unreadable" in msgs[0]
    assert (root / di.INDEX_FILE).read_bytes() == data  # the same graph again
    # Other graph settings asked for: built for this run, the map's own graph left as it is.
    for other in ({"m": 8}, {"storage": "flat"}):
        msgs.clear()
        own = PersistentMap.load(root).descriptor_index(other, log=msgs.append)
        assert own.source == "rebuilt" and own.conf == di.IndexConfig(**other) and "left as it is" in msgs[0]
        assert (root / di.INDEX_FILE).read_bytes() == data
    assert "IndexHNSWSQ" in type(PersistentMap.load(root).descriptor_index().index).__name__  # fp16: the default
    # A map saved with other settings than the default: the default graph replaces it (once).
    PersistentMap.load(root).save(index={"storage": "flat"})
    msgs.clear()
    assert PersistentMap.load(root).descriptor_index(log=msgs.append).source == "rebuilt"
    assert "storage=flat" in msgs[0] and "saved to" in msgs[0]
    assert PersistentMap.load(root).descriptor_index(log=pytest.fail).source == "file"


def test_a_map_that_cannot_take_the_file_keeps_the_rebuilt_graph_in_memory(tmp_path):
    """Writing back fails (here a folder sits where the file goes; a read-only MAPDIR fails alike):
    the rebuilt graph serves this run, and the message says it was not saved."""
    root = tmp_path / "m"
    _map(root).save()
    os.unlink(root / di.INDEX_FILE)
    (root / di.INDEX_FILE).mkdir()
    (root / di.INDEX_FILE / "x").write_text("in the way")
    msgs: list[str] = []
    idx = PersistentMap.load(root).descriptor_index(log=msgs.append)
    assert idx.source == "rebuilt" and "not saved" in msgs[0] and "not saved" in idx.note
    assert len(idx) == 1500
    assert not list(root.glob(".descriptor_index*"))  # no temp file left behind


def test_maps_without_descriptors_have_no_index(tmp_path):
    pmap = _map(tmp_path / "m")
    pmap.descriptors = None
    pmap.meta["descriptors"] = {"kind": "none"}
    pmap.save()
    assert not (tmp_path / "m" / di.INDEX_FILE).exists()
    from presist.mapping.persistent_map import MapError

    with pytest.raises(MapError, match="no descriptors"):
        PersistentMap.load(tmp_path / "m").descriptor_index()
    with pytest.raises(di.DescriptorIndexError, match="m: must be >= 2"):
        di.IndexConfig(m=1)
    with pytest.raises(di.DescriptorIndexError, match="storage"):
        di.IndexConfig(storage="pq")


def test_copied_map_folder_opens_its_own_graph(tmp_path):
    """A MAPDIR copied elsewhere (rsync to a robot) opens its graph from the copy."""
    _map(tmp_path / "m").save()
    shutil.copytree(tmp_path / "m", tmp_path / "copy")
    shutil.rmtree(tmp_path / "m")
    assert PersistentMap.load(tmp_path / "copy").descriptor_index(log=pytest.fail).source == "file"


def test_an_in_memory_map_never_writes_into_the_folder_it_will_replace(tmp_path):
    """A map made in memory whose root holds another (older) map: its graph is built for it, the
    old map's files are left alone, and saving then writes the new graph."""
    _map(tmp_path / "m", seed=0).save()
    before = (tmp_path / "m" / di.INDEX_FILE).read_bytes()
    new = _map(tmp_path / "m", seed=5)  # other descriptors, same root, not saved yet
    idx = new.descriptor_index(log=pytest.fail)
    assert idx.source == "built"
    assert (tmp_path / "m" / di.INDEX_FILE).read_bytes() == before
    new.save()
    assert PersistentMap.load(tmp_path / "m").descriptor_index(log=pytest.fail).fingerprint == idx.fingerprint
