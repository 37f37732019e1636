"""`presist vis adapt` on the tiny store's map and a real evidence log: the censored bounds follow
the module's rules (count and llr, each checked against a plain loop over the log), no ground truth is read (the
dataset copy has no tracks.jsonl), the fit moves the model toward the evidence, resumes exactly,
and the card says what it was adapted on. The censored likelihood against the Weibull closed form."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from presist.persistence.vis import TargetStats, VisConfig, VisModel, load_checkpoint, save_checkpoint
from presist.reloc import cli
from tests.persistence.test_vis import MICRO, _one_thread  # noqa: F401  (autouse: one torch thread)

ADAPT = ["--epochs", "3", "--lr", "3e-3", "--val-fraction", "0", "--seed", "0", "--no-progress", "--threads", "1"]


@pytest.fixture(scope="module")
def deployed(tmp_path_factory):
    """(root, dataset copy without tracks.jsonl, MAPDIR, evidence log, base checkpoint)."""
    from tests.tiny_map import tiny_map

    ds, _, mapdir = tiny_map(tmp_path_factory)
    root = tmp_path_factory.mktemp("vis_adapt")
    log = root / "ev.jsonl"
    assert cli.main(["localize", str(mapdir), str(ds), "--out", str(root / "res.jsonl"), "--update", "--evidence",
                     str(log), "--feature-cache", str(root / "feat")]) == 0
    blind = root / "dataset"
    shutil.copytree(ds, blind)
    (blind / "tracks.jsonl").unlink()  # adapt must never need the ground truth
    torch.manual_seed(0)
    base = root / "base.pt"
    save_checkpoint(base, VisModel(VisConfig.from_dict(MICRO)), TargetStats((11.0, 1.0), (1.7, 0.3)))
    return root, blind, mapdir, log, base


def _mask_points(pmap, ds):
    """Per (image, mask id): the point ids the module's rule takes as the object's (plain loops)."""
    from presist.mapping.association import observations_from_reconstruction, sample_masks

    names = [im.name for im in ds.by_role("map")]
    obs = observations_from_reconstruction(pmap.reconstruction, None, names)
    mids = sample_masks(obs.image_idx, obs.xy, [ds.load_mask(n) for n in names])
    out = {}
    for i, name in enumerate(names):
        for mid in np.unique(mids[(obs.image_idx == i) & (mids > 0)]).tolist():
            pts = set()
            for p in np.unique(obs.point_idx[(obs.image_idx == i) & (mids == mid)]).tolist():
                if (mids[obs.point_idx == p] > 0).mean() >= 0.5:
                    pts.add(int(obs.point_ids[p]))
            out[(name, int(mid))] = pts
    return out


def test_bounds_follow_the_rule(deployed) -> None:
    """Every bound of rule count, recomputed with a plain loop over the log's records from the same mask points."""
    from presist.mapping.association import observations_from_reconstruction, sample_masks
    from presist.mapping.dataset import load
    from presist.mapping.persistent_map import PersistentMap
    from presist.reloc.evidence import read_log
    from presist.reloc.vis_adapt import evidence_bounds

    root, blind, mapdir, log, _ = deployed
    ds, pmap = load(blind, tracks=False), PersistentMap.load(mapdir)
    mb = evidence_bounds(pmap, ds, [log], min_missed=2, min_inside=0.5, log=lambda s: None, rule="count")
    assert mb.bounds and mb.n_interval > 0 and mb.n_right > 0 and mb.stats["rule"] == "count"
    names = [im.name for im in ds.by_role("map")]
    obs = observations_from_reconstruction(pmap.reconstruction, None, names)
    mids = sample_masks(obs.image_idx, obs.xy, [ds.load_mask(n) for n in names])
    recs = [r for r in read_log(log).records if r["detected"] or r["missed"]]
    checked = 0
    for (name, mid), (lo, hi) in sorted(mb.bounds.items())[:40]:
        i = names.index(name)
        pts = set()
        for p in np.unique(obs.point_idx[(obs.image_idx == i) & (mids == mid)]).tolist():
            mine = obs.point_idx == p
            if (mids[mine] > 0).mean() >= 0.5:
                pts.add(int(obs.point_ids[p]))
        t0 = ds.image(name).time
        seen = [r["time"] - t0 for r in recs if r["time"] > t0 and pts & set(r["detected"])]
        want_lo = max(seen, default=0.0)
        missed = [r["time"] - t0 for r in recs if r["time"] > t0 and not pts & set(r["detected"])
                  and len(pts & set(r["missed"])) >= 2 and r["time"] - t0 > want_lo]
        assert lo == pytest.approx(want_lo) and hi == pytest.approx(min(missed, default=np.inf)), (name, mid)
        checked += 1
    assert checked == min(40, len(mb.bounds))


@pytest.mark.parametrize("min_llr", [1.0, 5.0])
def test_llr_bounds_follow_the_rule(deployed, min_llr) -> None:
    """Rule llr (the default), recomputed per mask with a plain loop: a query sees the object when the
    summed ln L1/L0 of its points' outcomes (from each record's P_M, P_F) is >= min_llr, misses it
    when <= -min_llr with at least 2 of its points missed; every mask that some query saw or missed
    has its bound and no other."""
    import math

    from presist.mapping.dataset import load
    from presist.mapping.persistent_map import PersistentMap
    from presist.reloc.evidence import read_log
    from presist.reloc.vis_adapt import evidence_bounds

    root, blind, mapdir, log, _ = deployed
    ds, pmap = load(blind, tracks=False), PersistentMap.load(mapdir)
    mb = evidence_bounds(pmap, ds, [log], min_llr=min_llr, log=lambda s: None)
    assert mb.stats["rule"] == "llr" and mb.stats["min_llr"] == min_llr
    recs = [r for r in read_log(log).records if r["detected"] or r["missed"]]
    want = {}
    for (name, mid), pts in _mask_points(pmap, ds).items():
        t0 = ds.image(name).time
        seen, missed = [], []
        for r in recs:
            if r["time"] <= t0:
                continue
            s, n_mis = 0.0, 0
            for j, p in enumerate(r["detected"]):
                if p in pts:
                    pf = r["p_false_detected"][j] if "p_false_detected" in r else r["p_false"]
                    s += math.log((1 - r["p_miss_detected"][j]) / pf)
            for j, p in enumerate(r["missed"]):
                if p in pts:
                    pf = r["p_false_missed"][j] if "p_false_missed" in r else r["p_false"]
                    s += math.log(r["p_miss_missed"][j] / (1 - pf))
                    n_mis += 1
            if s >= min_llr:
                seen.append(r["time"] - t0)
            elif s <= -min_llr and n_mis >= 2:
                missed.append(r["time"] - t0)
        if seen or missed:
            lo = max(seen, default=0.0)
            want[(name, mid)] = (lo, min((t for t in missed if t > lo), default=np.inf))
    assert want and set(mb.bounds) == set(want)
    for key, (lo, hi) in want.items():
        assert mb.bounds[key] == pytest.approx((lo, hi)), key
    # A larger threshold asks for more evidence: never more masks with a bound.
    assert len(evidence_bounds(pmap, ds, [log], min_llr=2 * min_llr, log=lambda s: None).bounds) <= len(want)


def test_record_llr_and_bad_rules(deployed) -> None:
    from presist.mapping.dataset import load
    from presist.mapping.persistent_map import PersistentMap
    from presist.reloc.vis_adapt import evidence_bounds, record_llr

    rec = {"detected": [1, 2], "missed": [3], "p_miss_detected": [0.2, 0.5], "p_miss_missed": [0.2],
           "p_false": 0.1, "p_false_detected": [0.1, 0.25], "p_false_missed": [0.1]}
    d, m = record_llr(rec)
    assert d == pytest.approx(np.log([0.8 / 0.1, 0.5 / 0.25])) and m == pytest.approx(np.log([0.2 / 0.9]))
    del rec["p_false_detected"], rec["p_false_missed"]  # a version-1 record: one P_F for all its observations
    d, m = record_llr(rec)
    assert d == pytest.approx(np.log([8.0, 5.0])) and m == pytest.approx(np.log([0.2 / 0.9]))
    root, blind, mapdir, log, _ = deployed
    ds, pmap = load(blind, tracks=False), PersistentMap.load(mapdir)
    for kw in ({"rule": "any"}, {"min_llr": 0.0}):
        with pytest.raises(ValueError, match="rule must be one of"):
            evidence_bounds(pmap, ds, [log], log=lambda s: None, **kw)


def test_adapt_fits_the_evidence_resumes_and_writes_its_card(deployed, tmp_path, capsys) -> None:
    root, blind, mapdir, log, base = deployed
    out = tmp_path / "adapted.pt"
    args = ["vis", "adapt", str(base), str(mapdir), str(blind), "--evidence", str(log), "--out", str(out), *ADAPT]
    assert cli.main(args) == 0, capsys.readouterr().err
    doc = load_checkpoint(out)
    hist = doc["adapt"]["history"]
    assert hist[doc["adapt"]["best_epoch"]]["val_nll"] < hist[0]["val_nll"]  # closer to what the map saw
    card = doc["card"]
    assert card["adapted"]["masks_interval"] > 0 and card["adapted"]["evidence"][0]["path"] == str(log.resolve())
    assert card["adapted"]["bounds"]["rule"] == "llr" and card["adapted"]["bounds"]["min_llr"] == 5.0  # the default
    assert [s["role"] for s in card["stores"]] == ["adapt"] and "adapted to" in card["summary"]
    assert doc["target_stats"] == load_checkpoint(base)["target_stats"]  # decodes like the base
    base_w, new_w = load_checkpoint(base)["model"], doc["model"]
    assert any(not torch.equal(base_w[k], new_w[k]) for k in base_w)

    # Interrupted after epoch 1, rerun: the same weights as the uninterrupted run.
    from presist.reloc.vis_adapt import run_adapt

    out_b = tmp_path / "b.pt"

    def stop(line: str) -> None:
        if line.startswith("vis adapt epoch 1:"):
            raise KeyboardInterrupt

    cfg = {"epochs": 3, "lr": 3e-3, "val_fraction": 0.0, "seed": 0}
    with pytest.raises(KeyboardInterrupt):
        run_adapt(base, mapdir, blind, [log], out_b, cfg, progress=False, log=stop)
    assert not out_b.exists()
    run_adapt(base, mapdir, blind, [log], out_b, cfg, progress=False, log=lambda s: None)
    a, b = load_checkpoint(out)["model"], load_checkpoint(out_b)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)

    # The adapted model predicts its own store (what it is for): no refusal.
    capsys.readouterr()
    assert cli.main(["priors", "vis", str(blind), "--checkpoint", str(out), "--out", str(tmp_path / "p.jsonl")]) == 0
    assert "adapted to" in capsys.readouterr().out
    # The rule is an option, and the card says which one made the bounds.
    out_c = tmp_path / "count.pt"
    assert cli.main([*args[:8], str(out_c), "--rule", "count", *ADAPT]) == 0
    assert load_checkpoint(out_c)["card"]["adapted"]["bounds"]["rule"] == "count"
    # A log of another map is refused by name.
    other = tmp_path / "other.jsonl"
    other.write_text(log.read_text().replace('"ids_sha1":"', '"ids_sha1":"x', 1))
    assert cli.main([*args[:6], str(other), "--out", str(tmp_path / "c.pt"), *ADAPT]) == 2
    assert "another map" in capsys.readouterr().err


def test_censored_nll_is_the_weibull_likelihood() -> None:
    from presist.persistence.vis import decode
    from presist.persistence.vis.adapt import blocked_split, censored_nll
    from presist.persistence.weibull import weibull_from_quantiles

    torch.manual_seed(0)
    stats = TargetStats((10.0, 0.5), (2.0, 0.3))
    st = (torch.tensor(stats.mean, dtype=torch.float64), torch.tensor(stats.std, dtype=torch.float64))
    out = torch.randn(6, 3, dtype=torch.float64, requires_grad=True)
    lo = np.array([0.0, 100.0, 5000.0, 1e4, 3.0, 0.0])
    hi = np.array([1e3, np.inf, 6000.0, 2e5, 4.0, np.inf])
    nll = censored_nll(out, st, torch.tensor(lo), torch.tensor(hi))
    q25, q75 = decode(out.detach()[:, :2], stats)
    k, lam = weibull_from_quantiles(q25, q75)
    s = lambda t: np.exp(-((t / lam) ** k))  # noqa: E731
    want = -np.log(np.where(np.isinf(hi), s(lo), s(lo) - s(np.where(np.isinf(hi), 1.0, hi))))
    np.testing.assert_allclose(nll.detach().numpy(), want, rtol=1e-9, atol=1e-12)
    assert nll[5].item() == 0.0  # nothing known: T > 0
    nll.sum().backward()
    assert torch.isfinite(out.grad).all()
    val = blocked_split(100, 0.2, 5, seed=0)
    runs = np.flatnonzero(np.diff(np.r_[0, val.astype(int), 0]) == 1)
    assert val.sum() == 20 and len(runs) <= 5


def test_rule_short_form() -> None:
    """The scripts' short form of a rule (check_vis_bounds.py --rules, eval_vis_adapt.py --adapt-rules)."""
    from presist.reloc.vis_adapt import MIN_LLR, parse_rule, rule_text

    assert parse_rule("llr") == {"rule": "llr", "min_llr": MIN_LLR} and parse_rule("count") == {"rule": "count"}
    assert parse_rule("llr:10") == {"rule": "llr", "min_llr": 10.0}
    assert [rule_text(parse_rule(t)) for t in ("llr", "llr:2.5", "count")] == [f"llr:{MIN_LLR:g}", "llr:2.5", "count"]
    for bad in ("any", "count:3", "llr:x"):
        with pytest.raises(ValueError, match="a bounds rule is one of"):
            parse_rule(bad)
