"""PreSIST-Vis trained on the tiny synthetic store: loss falls, resume is exact, priors file and CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mapping.dataset import load
from mapping.priors_vis import load_training_images, predict_dataset
from mapping.synth import generate
from persistence.priors_file import read_priors
from persistence.vis import VisConfig, VisError, VisModel, load_checkpoint, train
from persistence.vis.train import _batch_loss, state_path
from reloc import cli
from tests.persistence.test_vis import MICRO, _one_thread  # noqa: F401  (autouse: one torch thread here too)

TRAIN = {"lr": 3e-3, "batch_size": 64, "masks_per_image": 32, "instances_per_epoch": 640, "epochs": 4,
         "patience": 10, "val_fraction": 0.0, "warmup_steps": 1, "seed": 0}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("vis")
    ds = root / "store"
    generate(ds, preset="tiny", seed=0)
    pr = root / "oracle.jsonl"
    assert cli.main(["priors", "oracle", str(ds), "--role", "all", "--out", str(pr)]) == 0
    model = VisModel(VisConfig.from_dict(MICRO))
    images = load_training_images([ds], [pr], model.cfg.image_size, model.patch, progress=False)
    return root, ds, pr, images


def _full_loss(model: VisModel, images, stats) -> float:
    from persistence.vis.train import TrainConfig

    st = (torch.tensor(stats.mean), torch.tensor(stats.std))
    with torch.no_grad():
        return float(np.mean([float(_batch_loss(model, [(im, np.arange(im.n_masks), False)], st, TrainConfig(), torch.device("cpu"))[0])
                              for im in images]))


def test_training_lowers_the_loss_and_resumes_exactly(tiny, tmp_path) -> None:
    from persistence.vis import load_model

    images = tiny[3][:4]  # few images, validated on themselves: the loss must fall within 40 steps
    out = tmp_path / "a.pt"
    res = train(images, out, MICRO, TRAIN, device="cpu", progress=False, log=lambda s: None)
    model, stats, doc = load_model(out)
    torch.manual_seed(0)
    init = VisModel(VisConfig.from_dict(MICRO))  # train() seeds torch the same way before building
    before, after = _full_loss(init, images, stats), _full_loss(model, images, stats)
    assert after < 0.85 * before, (before, after, res.history)
    assert doc["finished"] and doc["train"]["epochs_run"] == 4 and doc["train_config"]["lr"] == TRAIN["lr"]
    assert not doc["versions"]["torch"].startswith("<")

    # Interrupt after epoch 2, rerun: same final weights as the uninterrupted run.
    out_b = tmp_path / "b.pt"

    def stop_at_2(line: str) -> None:
        if line.startswith("vis epoch 2:"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(images, out_b, MICRO, TRAIN, device="cpu", progress=False, log=stop_at_2)
    assert not out_b.exists() and state_path(out_b).exists()
    logs: list[str] = []
    res_b = train(images, out_b, MICRO, TRAIN, device="cpu", progress=False, log=logs.append)
    assert res_b.resumed_from == 2 and any("resuming after epoch 2" in s for s in logs)
    a, b = load_checkpoint(out)["model"], load_checkpoint(out_b)["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # A finished checkpoint on the same data is reused; other data is refused, not mixed in.
    logs.clear()
    train(images, out_b, MICRO, TRAIN, device="cpu", progress=False, log=logs.append)
    assert any("reused" in s for s in logs)
    state_path(out_b).rename(state_path(tmp_path / "c.pt"))
    with pytest.raises(VisError, match="other data or another config"):
        train(images[:-1], tmp_path / "c.pt", MICRO, TRAIN, device="cpu", progress=False, log=lambda s: None)


def test_priors_vis_writes_the_shared_format_and_resumes(tiny, tmp_path, capsys) -> None:
    root, ds, pr, images = tiny
    ckpt = tmp_path / "m.pt"
    train(images, ckpt, MICRO, {**TRAIN, "epochs": 1}, device="cpu", progress=False, log=lambda s: None)
    out = tmp_path / "vis.jsonl"
    assert cli.main(["priors", "vis", str(ds), "--checkpoint", str(ckpt), "--out", str(out)]) == 0
    recs = read_priors(out)
    assert {r.key for r in recs} == set(load(ds).mask_keys("map"))
    assert all(r.source == "vis" and 0 < r.confidence < 1 and r.q75 > r.q25 > 0 for r in recs)
    first = out.read_text()
    # Resume: drop the last image's lines, rerun: only that image is predicted, same bytes.
    lines = first.splitlines()
    last = json.loads(lines[-1])["image"]
    out.write_text("\n".join(l for l in lines if json.loads(l)["image"] != last) + "\n")
    capsys.readouterr()
    info = predict_dataset(ds, out, ckpt, progress=False, log=lambda s: None)
    assert info["predicted_images"] == 1 and out.read_text() == first
    # The `presist vis train` CLI, and a clear error for a broken checkpoint.
    bad = tmp_path / "bad.pt"
    bad.write_bytes(ckpt.read_bytes()[:1000])
    assert cli.main(["priors", "vis", str(ds), "--checkpoint", str(bad), "--out", str(tmp_path / "x.jsonl")]) == 2
    assert "truncated" in capsys.readouterr().err


def test_vis_train_cli(tiny, tmp_path, capsys) -> None:
    _, ds, pr, _ = tiny
    out = tmp_path / "cli.pt"
    kw = MICRO["backbone_kwargs"]
    rc = cli.main(["vis", "train", str(ds), "--priors", str(pr), "--out", str(out), "--offline",
                   "--image-size", "48,64", "--epochs", "1", "--instances-per-epoch", "64", "--batch-size", "32",
                   "--no-progress", "--threads", "1"])
    assert rc == 0, capsys.readouterr().err
    doc = load_checkpoint(out)
    assert doc["config"]["image_size"] == [48, 64] and doc["config"]["pretrained"] is False
    assert doc["provenance"]["priors_sources"] == ["oracle"]
    assert kw  # MICRO stays the model of the other tests
    # Without weights or --no-pretrained: one clear error, nothing trained.
    rc = cli.main(["vis", "train", str(ds), "--priors", str(pr), "--out", str(tmp_path / "n.pt")])
    assert rc == 2 and "dinov2_vitl14_pretrain.pth" in capsys.readouterr().err
    # One priors file per dataset.
    rc = cli.main(["vis", "train", str(ds), str(ds), "--priors", str(pr), "--out", str(tmp_path / "n.pt"),
                   "--offline"])
    assert rc == 2 and "one priors file per dataset" in capsys.readouterr().err
