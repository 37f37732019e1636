"""`presist synth --tracks-only`: the store's events without images, on the look schedule."""
from __future__ import annotations

import json

import numpy as np

from mapping.synth.tracks_only import look_times, read_tracks_only
from reloc.cli import main


def test_tracks_only_writes_consistent_bounds(tmp_path, capsys):
    out = tmp_path / "tr"
    assert main(["synth", str(out), "--tracks-only", "--days", "2", "--preset", "tiny", "--seed", "0"]) == 0
    assert "no images" in capsys.readouterr().out
    assert not (out / "images").exists()
    rows, meta = read_tracks_only(out)
    looks = np.array(meta["look_times_s"])
    assert np.array_equal(looks, look_times(2.0)) and looks.max() <= 2 * 86400
    assert len(rows) == meta["n_tracks"] > 50
    ctx = {r["context"] for r in rows}
    assert {"shelf_stock", "fixture", "cart"} <= ctx
    for r in rows:
        present = looks[(looks >= r["placed"]) & ((r["removed"] is None) | (looks < (r["removed"] or 0)))]
        assert r["first_seen"] == present.min() and r["last_seen_present"] == present.max()
        if r["first_seen_absent"] is not None:
            assert r["removed"] <= r["first_seen_absent"] and r["first_seen_absent"] in set(looks.tolist())
    # the same seed, the same history
    out2 = tmp_path / "tr2"
    assert main(["synth", str(out2), "--tracks-only", "--days", "2", "--preset", "tiny", "--seed", "0"]) == 0
    assert (out2 / "tracks.jsonl").read_bytes() == (out / "tracks.jsonl").read_bytes()
    assert json.loads((out / "tracks.json").read_text())["format"] == "presist-tracks"
    # a non-empty OUT is refused without --force
    assert main(["synth", str(out), "--tracks-only", "--days", "1", "--preset", "tiny"]) == 2
