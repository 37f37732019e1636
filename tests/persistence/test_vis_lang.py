"""The paper's Lang -> Vis path end to end: `presist priors lang` against an OpenAI-compatible server
(the scripted stub, real HTTP on loopback) pseudo-labels the tiny store's map masks, then
`presist vis train --priors lang.jsonl` trains on them; the model card says pseudo-labels."""
from __future__ import annotations

import re

import numpy as np
import pytest

from presist.mapping.dataset import load
from presist.persistence.priors_file import read_priors
from presist.persistence.vis import load_checkpoint
from presist.reloc import cli
from tests.persistence.test_vis import MICRO, _one_thread  # noqa: F401  (autouse: one torch thread)

from .openai_stub import OpenAIStub, Recorded

# What the scripted VLM answers per detector label (the label hint it is given): carts and shoppers
# leave within the hour, everything else stays days.
SHORT = ("shopping cart", "person")


def _responder(rec: Recorded) -> str:
    n = len(rec.images)
    if n == 1:
        return "SCENE: a grocery store; shoppers browse, staff restock the shelves every night."
    if n == 3:
        hint = re.search(r'"([^"]+)"', rec.text)
        return f"OBJECT={hint.group(1) if hint else 'thing'}: it stands in an aisle."
    label = re.search(r"OBJECT=([^:]+):", rec.first_user_text).group(1)
    if label in SHORT:
        return f'{label} moves soon.\n{{"q25": "5 min", "q75": "40 min", "confidence": 0.7}}'
    return f'{label} stays.\n{{"q25": "1 day", "q75": "6 days", "confidence": 0.6}}'


@pytest.fixture(autouse=True)
def _no_proxy(monkeypatch):
    for name in ("PRESIST_API_KEY", "OPENAI_API_KEY", "PRESIST_CACHE", "HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY",
                 "http_proxy", "https_proxy", "all_proxy"):
        monkeypatch.delenv(name, raising=False)


def test_lang_pseudo_labels_train_vis_through_the_cli(tmp_path, tmp_path_factory, capsys) -> None:
    from tests.tiny_map import tiny_map

    ds = tiny_map(tmp_path_factory)[0]  # the session's tiny store (read-only here)
    lang = tmp_path / "lang.jsonl"
    with OpenAIStub(_responder) as s:
        rc = cli.main(["priors", "lang", str(ds), "--out", str(lang), "--endpoint", s.base_url, "--model", "test-model",
                       "--cache", str(tmp_path / "cache"), "--retry-delay", "0.01", "--timeout", "10"])
        assert rc == 0, capsys.readouterr().err
        assert len(s.chat_requests) > 0
    recs = read_priors(lang)
    dataset = load(ds)
    assert {r.key for r in recs} == set(dataset.mask_keys("map"))
    labels = {r.key: dataset.instances(r.image)[r.mask_id].label for r in recs}
    short = [r for r in recs if labels[r.key] in SHORT]
    assert short and all(r.source == "lang" and r.q25 == pytest.approx(300) for r in short)

    out = tmp_path / "vis.pt"
    rc = cli.main(["vis", "train", str(ds), "--priors", str(lang), "--out", str(out), "--offline", "--image-size",
                   "48,64", "--epochs", "3", "--instances-per-epoch", "256", "--batch-size", "64", "--val-fraction", "0",
                   "--no-progress", "--threads", "1"])
    assert rc == 0, capsys.readouterr().err
    doc = load_checkpoint(out)
    assert doc["provenance"]["priors_sources"] == ["lang"]
    card = doc["card"]
    assert card["supervision"] == "pseudo-labels" and card["zero_shot"] is True and "lang" in card["labels"]
    assert card["stores"][0]["name"] == "synth-store-tiny-seed0" and card["stores"][0]["role"] == "train"
    hist = doc["train"]["history"]
    assert hist[-1]["val_loss"] < hist[0]["val_loss"]  # it learnt from the VLM's labels
    # A pseudo-label model predicting the store it was trained on: a warning, not a refusal.
    priors = tmp_path / "vis.jsonl"
    capsys.readouterr()
    assert cli.main(["priors", "vis", str(ds), "--checkpoint", str(out), "--out", str(priors)]) == 0
    printed = capsys.readouterr().out
    assert "warning" in printed and "supervised on pseudo-labels" in printed
    vis = read_priors(priors)
    assert {r.key for r in vis} == {r.key for r in recs} and all(np.isfinite(r.q25) for r in vis)
