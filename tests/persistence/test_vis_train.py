"""PreSIST-Vis trained on the tiny synthetic store: loss falls, resume is exact, priors file and CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from presist.mapping.dataset import load
from presist.mapping.priors_vis import load_training_images, predict_dataset
from presist.mapping.synth import generate
from presist.persistence.priors_file import read_priors
from presist.persistence.vis import VisConfig, VisError, VisModel, load_checkpoint, train
from presist.persistence.vis.train import _batch_loss, state_path
from presist.reloc import cli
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
    from presist.persistence.vis.train import TrainConfig

    st = (torch.tensor(stats.mean), torch.tensor(stats.std))
    with torch.no_grad():
        return float(np.mean([float(_batch_loss(model, [(im, np.arange(im.n_masks), False)], st, TrainConfig(), torch.device("cpu"))[0])
                              for im in images]))


def test_training_lowers_the_loss_and_resumes_exactly(tiny, tmp_path) -> None:
    from presist.persistence.vis import load_model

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
    from presist.mapping.priors_vis import train_on_datasets

    root, ds, pr, images = tiny
    ckpt = tmp_path / "m.pt"
    train_on_datasets([str(ds)], [str(pr)], ckpt, MICRO, {**TRAIN, "epochs": 1}, device="cpu", progress=False,
                      log=lambda s: None)
    out = tmp_path / "vis.jsonl"
    # Trained on this very store with its ground truth: refused unless asked for, then a warning.
    capsys.readouterr()
    assert cli.main(["priors", "vis", str(ds), "--checkpoint", str(ckpt), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "trained on: synth-store-tiny-seed0 (train)" in err and "--allow-train-store" in err and not out.exists()
    assert cli.main(["priors", "vis", str(ds), "--checkpoint", str(ckpt), "--out", str(out), "--allow-train-store"]) == 0
    printed = capsys.readouterr().out
    assert "warning" in printed and "supervised on the generator's truth" in printed
    recs = read_priors(out)
    assert {r.key for r in recs} == set(load(ds).mask_keys("map"))
    assert all(r.source == "vis" and 0 < r.confidence < 1 and r.q75 > r.q25 > 0 for r in recs)
    first = out.read_text()
    # Resume: drop the last image's lines, rerun: only that image is predicted, same bytes.
    lines = first.splitlines()
    last = json.loads(lines[-1])["image"]
    out.write_text("\n".join(l for l in lines if json.loads(l)["image"] != last) + "\n")
    capsys.readouterr()
    info = predict_dataset(ds, out, ckpt, progress=False, log=lambda s: None, allow_train_store=True)
    assert info["predicted_images"] == 1 and out.read_text() == first
    # The `presist vis train` CLI, and a clear error for a broken checkpoint.
    bad = tmp_path / "bad.pt"
    bad.write_bytes(ckpt.read_bytes()[:1000])
    assert cli.main(["priors", "vis", str(ds), "--checkpoint", str(bad), "--out", str(tmp_path / "x.jsonl"),
                     "--allow-train-store"]) == 2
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


def _im(name: str, q25: list[float]) -> "VisImage":
    from presist.persistence.vis import VisImage

    n = len(q25)
    q = np.array(q25)
    z = np.stack([np.log(q), np.log(np.full(n, 2.0))], axis=1).astype(np.float32)
    return VisImage(name, np.zeros((3, 8, 8), np.uint8), np.ones((n, 1, 1), np.float32), np.arange(1, n + 1), z=z)


def test_balance_weights_give_every_target_bin_the_same_weight() -> None:
    from presist.persistence.vis.train import TrainConfig, balance_weights

    day, minute = 86400.0, 60.0
    tr = [_im("a", [day] * 9 + [minute]), _im("b", [day] * 9 + [minute])]
    va = [_im("v", [day, minute, 3.0e7])]  # 1 year: a bin with no training mask
    w = balance_weights(tr, va, TrainConfig(balance=1.0))
    wa = w[id(tr[0])]
    # 18 day masks, 2 minute masks: each bin gets half of the total weight, mean weight 1.
    assert wa[:9].sum() == pytest.approx(wa[9]) and np.mean(np.concatenate([w[id(i)] for i in tr])) == pytest.approx(1.0)
    assert wa[9] / wa[0] == pytest.approx(9.0)
    assert w[id(va[0])][2] == pytest.approx(wa[9])  # unseen bin: the rarest training bin's weight
    half = balance_weights(tr, va, TrainConfig(balance=0.5))[id(tr[0])]
    assert half[9] / half[0] == pytest.approx(3.0)
    assert np.all(balance_weights(tr, va, TrainConfig())[id(tr[0])] == 1.0)
    with pytest.raises(VisError, match="balance must be in"):
        TrainConfig(balance=2.0)


def test_balanced_training_learns_a_rare_target_the_plain_fit_averages_away(tmp_path) -> None:
    """39 of 40 masks live a day, 1 in 40 a minute, told apart only by their shape (mask
    geometry; the pixels are noise). In the same 40 steps the plain fit is still far off for the
    rare masks (the common ones carry its gradient); balanced by target bin, it has learnt them."""
    from presist.persistence.vis import VisImage, VisPredictor

    rng = np.random.default_rng(0)
    cfg = {**MICRO, "mask_geometry": True}
    images = []
    for i in range(12):
        n = 40
        w = np.zeros((n, 6, 8), np.float32)
        for j in range(n - 1):
            w[j, rng.integers(0, 6), rng.integers(0, 8)] = 1.0  # small common masks: one cell
        w[n - 1, 1:5, 1:7] = 1.0  # the rare one: large
        q25 = np.array([86400.0] * (n - 1) + [60.0])
        z = np.stack([np.log(q25), np.zeros(n)], axis=1).astype(np.float32)
        images.append(VisImage(f"im{i}", rng.integers(0, 255, (3, 48, 64), dtype=np.uint8), w, np.arange(1, n + 1),
                               z=z))
    tcfg = {"lr": 3e-3, "batch_size": 80, "masks_per_image": 40, "instances_per_epoch": 800, "epochs": 4,
            "patience": 10, "val_fraction": 0.0, "warmup_steps": 1, "hflip": False, "seed": 0}
    rare = {}
    for bal in (0.0, 1.0):
        out = tmp_path / f"b{bal}.pt"
        train(images, out, cfg, {**tcfg, "balance": bal}, device="cpu", progress=False, log=lambda s: None)
        pred = VisPredictor(out, device="cpu")
        rare[bal] = float(np.median([pred.predict_prepared(im).q25[-1] for im in images]))
    assert rare[1.0] < 3 * 60.0, rare  # measured 68 s
    assert rare[0.0] > 10 * 60.0, rare  # measured about an hour


def test_context_crop_trains_through_the_cli_and_predicts(tiny, tmp_path, capsys) -> None:
    """`--context-crop` reaches the config; training moves the crop branch's weights (its gradient
    flows); `presist priors vis` predicts every map mask with the crop model."""
    from presist.persistence.vis import load_model

    _, ds, pr, _ = tiny
    out = tmp_path / "crop.pt"
    rc = cli.main(["vis", "train", str(ds), "--priors", str(pr), "--out", str(out), "--offline",
                   "--image-size", "48,64", "--epochs", "1", "--instances-per-epoch", "64", "--batch-size", "32",
                   "--context-crop", "32", "--context-margin", "3", "--no-progress", "--threads", "1"])
    assert rc == 0, capsys.readouterr().err
    model, _, doc = load_model(out)
    assert doc["config"]["context_crop"] == 32 and doc["config"]["context_margin"] == 3.0
    torch.manual_seed(doc["train_config"]["seed"])
    init = VisModel(VisConfig.from_dict(doc["config"]))  # train() seeds torch the same way before building
    assert not torch.equal(init.crop_proj[1].weight, model.crop_proj[1].weight)
    priors = tmp_path / "crop.jsonl"
    assert cli.main(["priors", "vis", str(ds), "--checkpoint", str(out), "--out", str(priors),
                     "--allow-train-store"]) == 0
    recs = read_priors(priors)
    assert {r.key for r in recs} == set(load(ds).mask_keys("map"))
    assert all(r.q75 > r.q25 > 0 and np.isfinite(r.q25) for r in recs)


def test_surround_and_colour_augmentation_train_through_the_cli(tiny, tmp_path, capsys) -> None:
    """`--surround`, `--color-jitter`, `--channel-shuffle` reach the configs; the ring branch's
    weights move; the augmentation changes the trained weights (same seed, same draws otherwise);
    with a frozen backbone the augmentation is refused (it would be silently lost)."""
    from presist.persistence.vis import load_model

    _, ds, pr, images = tiny
    base = ["vis", "train", str(ds), "--priors", str(pr), "--offline", "--image-size", "48,64", "--epochs", "1",
            "--instances-per-epoch", "64", "--batch-size", "32", "--surround", "1", "--no-progress", "--threads", "1"]
    plain, aug = tmp_path / "plain.pt", tmp_path / "aug.pt"
    # --offline trains with the augmentation: the plain run turns it off.
    assert cli.main([*base, "--out", str(plain), "--color-jitter", "0", "--channel-shuffle", "0"]) == 0, \
        capsys.readouterr().err
    assert cli.main([*base, "--out", str(aug), "--color-jitter", "0.3", "--channel-shuffle", "0.5"]) == 0
    m_plain, _, doc_plain = load_model(plain)
    m_aug, _, doc = load_model(aug)
    assert doc["config"]["surround"] == 1 and doc_plain["train_config"]["color_jitter"] == 0
    assert doc["train_config"]["color_jitter"] == 0.3 and doc["train_config"]["channel_shuffle"] == 0.5
    assert doc_plain["fingerprint"] != doc["fingerprint"]
    torch.manual_seed(doc["train_config"]["seed"])
    init = VisModel(VisConfig.from_dict(doc["config"]))
    assert not torch.equal(init.surround_proj[1].weight, m_aug.surround_proj[1].weight)
    assert not torch.equal(m_plain.surround_proj[1].weight, m_aug.surround_proj[1].weight)
    frozen = {**MICRO, "adapters": "none"}
    with pytest.raises(VisError, match="frozen backbone"):
        train(images[:2], tmp_path / "f.pt", frozen, {**TRAIN, "epochs": 1, "color_jitter": 0.2}, device="cpu",
              progress=False, log=lambda s: None)


def test_options_added_later_leave_older_fingerprints_alone(tiny) -> None:
    """A finished training from before `surround` / `color_jitter` / `channel_shuffle` / `select` existed is
    still recognised (reused, not retrained): at their off values they are not hashed."""
    import hashlib

    from presist.persistence.vis.train import TrainConfig, _fingerprint

    images = tiny[3][:3]
    mcfg, tcfg = VisConfig.from_dict(MICRO), TrainConfig.from_dict({**TRAIN, "lr_schedule": "cosine"})
    later = ("surround", "color_jitter", "channel_shuffle", "select")
    h = hashlib.sha1()  # the fingerprint as it was computed before these options
    h.update(repr(sorted((k, v) for k, v in mcfg.to_dict().items() if k not in later)).encode())
    h.update(repr(sorted((k, v) for k, v in tcfg.to_dict().items() if k not in (*later, "patience"))).encode())
    for im in images:
        h.update(im.name.encode())
        h.update(np.ascontiguousarray(im.z).tobytes())
        h.update(np.ascontiguousarray(im.weights[:, ::4, ::4]).tobytes())
    assert _fingerprint(images, mcfg, tcfg) == h.hexdigest()
    on = TrainConfig.from_dict({**TRAIN, "lr_schedule": "cosine", "color_jitter": 0.1})
    assert _fingerprint(images, mcfg, on) != h.hexdigest()


def test_card_records_backbone_weights_and_the_resume_key_follows_them(tiny, tmp_path) -> None:
    """A pretrained backbone is not in the checkpoint: its weights file's SHA-1 is (the card), the
    priors' resume key includes it, and another file under the same name is refused."""
    import timm

    from presist.mapping.priors_vis import checkpoint_id, train_on_datasets
    from presist.persistence.vis.checkpoint import file_sha1

    _, ds, pr, _ = tiny
    kw = {"depth": 1, "embed_dim": 32, "num_heads": 2, "patch_size": 8, "img_size": (48, 64)}
    torch.manual_seed(0)
    weights = tmp_path / "backbone.pth"
    torch.save(timm.create_model("vit_tiny_patch16_224", pretrained=False, num_classes=0, **kw).state_dict(), weights)
    cfg = {**MICRO, "pretrained": True, "weights": str(weights), "adapters": "lora", "lora_rank": 2,
           "backbone_kwargs": {k: v for k, v in kw.items() if k != "img_size"}}
    ckpt = tmp_path / "lora.pt"
    train_on_datasets([str(ds)], [str(pr)], ckpt, cfg, {**TRAIN, "epochs": 1}, device="cpu", progress=False,
                      log=lambda s: None)
    sha = file_sha1(weights)
    assert load_checkpoint(ckpt)["card"]["backbone_weights_sha1"] == sha
    out = tmp_path / "p.jsonl"
    predict_dataset(ds, out, ckpt, progress=False, log=lambda s: None, allow_train_store=True)
    key = checkpoint_id(ckpt, sha)
    assert key != checkpoint_id(ckpt) and {r.extra["checkpoint"] for r in read_priors(out)} == {key}
    assert {r.extra["supervision"] for r in read_priors(out)} == {"generator truth"}
    torch.manual_seed(1)  # same shapes, other weights, same file name
    torch.save(timm.create_model("vit_tiny_patch16_224", pretrained=False, num_classes=0, **kw).state_dict(), weights)
    with pytest.raises(VisError, match="trained with backbone weights of SHA-1"):
        predict_dataset(ds, out, ckpt, progress=False, log=lambda s: None, allow_train_store=True)


def test_seen_stores_match_by_hash_synthetic_seed_or_folder(tiny) -> None:
    from presist.mapping.priors_vis import seen_stores, store_entry

    _, ds, _, _ = tiny
    me = store_entry(load(ds), "train")
    assert me["preset"] == "tiny" and me["seed"] == 0 and len(me["sha1"]) == 16
    def doc(*stores):
        return {"card": {"supervision": "generator truth", "labels": {}, "stores": list(stores)}}
    other = {"name": "x", "role": "train", "preset": "tiny", "seed": 1, "sha1": "0" * 16, "path": "/elsewhere"}
    assert seen_stores(doc(other), load(ds)) == []
    assert seen_stores(doc({**other, "sha1": me["sha1"]}), load(ds))  # the same files
    assert seen_stores(doc({**other, "seed": 0}), load(ds))  # the same synthetic store, regenerated
    assert seen_stores(doc({**other, "path": me["path"]}), load(ds))  # the same folder
    assert seen_stores(doc({**other, "sha1": me["sha1"], "role": "adapt"}), load(ds)) == []  # adapted to it: its use


def test_shipped_checkpoint_card_names_its_truth_labels_and_refuses_its_training_stores(tmp_path) -> None:
    from types import SimpleNamespace

    from presist.mapping.priors_vis import seen_stores
    from presist.persistence.vis.card import card_of
    from presist.persistence.vis.checkpoint import load_checkpoint
    from presist.persistence.vis.default import DEFAULT_CHECKPOINT, PRETRAIN_LABEL, SHIPPED_STAGES, TRAIN_SEEDS

    doc = load_checkpoint(DEFAULT_CHECKPOINT)
    card = card_of(doc)
    assert doc.get("card") and card["supervision"] == "generator truth" and card["zero_shot"] is False
    assert SHIPPED_STAGES == 1 and list(card["labels"]) == [PRETRAIN_LABEL]
    assert sorted((s["preset"], s["seed"], s["role"]) for s in card["stores"]) == [("default", s, "train") for s in TRAIN_SEEDS]
    assert "not zero-shot" in card["summary"]

    def store(seed):
        return SimpleNamespace(meta={"generator": "presist synth", "preset": "default", "seed": seed}, name="s",
                               root=tmp_path)
    assert seen_stores(doc, store(TRAIN_SEEDS[0]))  # a training store, regenerated anywhere: refused
    assert seen_stores(doc, store(0)) == []  # the demo's


def test_train_offline_stage_one_takes_no_init(tmp_path) -> None:
    from presist.mapping.priors_vis import train_offline

    with pytest.raises(ValueError, match="stages=2"):
        train_offline(tmp_path, tmp_path / "x.pt", init=tmp_path / "stage1.pt", stages=1, log=lambda s: None)
    with pytest.raises(ValueError, match="1 or 2"):
        train_offline(tmp_path, tmp_path / "x.pt", stages=3, log=lambda s: None)
