"""``presist priors vis|lang --ray``: on a real local Ray cluster (one per session), the same priors
file as the serial run, resumed after a kill, and a worker killed mid-job (SIGKILL, Ray retries)
loses no image and writes no line twice."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.ray_session import Killer, ray_cluster


@pytest.fixture(scope="session")
def ray_local():
    return ray_cluster()


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """The tiny synthetic store and its serial vis priors of all images (one torch thread)."""
    import torch

    from presist.mapping.priors_vis import predict_dataset
    from presist.mapping.synth import generate

    root = tmp_path_factory.mktemp("vis_ray")
    generate(root / "store", preset="tiny", seed=0)
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        predict_dataset(root / "store", root / "serial.jsonl", role="all", progress=False, log=lambda s: None)
    finally:
        torch.set_num_threads(n)
    return root


def _images(path: Path) -> list[str]:
    return [json.loads(line)["image"] for line in path.read_text().splitlines() if line.strip()]


def test_nothing_imports_ray_without_the_flag(tmp_path):
    root = Path(__file__).resolve().parents[2]
    code = (
        "import sys, argparse\n"
        "from presist.reloc import cli\n"
        "import presist.mapping.priors_vis as v, presist.mapping.priors_lang as l, presist.mapping.priors_ray\n"
        "import presist.mapping.ray_cluster, presist.reloc.localize_cli as lc, presist.mapping.build as b\n"
        "p = argparse.ArgumentParser(); v.add_arguments(p, 'vis')\n"
        "p = argparse.ArgumentParser(); l.add_arguments(p, 'lang')\n"
        "p = argparse.ArgumentParser(); lc.add_arguments(p)\n"
        "print('ray' in sys.modules, 'ray.data' in sys.modules)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", "False"]


def test_vis_on_ray_is_bit_identical_to_serial_and_resumes(ray_local, store):
    from presist.mapping.priors_vis import vis_priors_ray

    out = store / "ray.jsonl"
    info = vis_priors_ray(store / "store", out, "local", role="all", threads=1, workers=2, batch_images=2,
                          progress=False, log=lambda s: None)
    assert info["predicted_images"] == len(set(_images(store / "serial.jsonl")))
    assert out.read_bytes() == (store / "serial.jsonl").read_bytes()
    # A run killed after some images: the file holds them; a rerun predicts only the others.
    lines = out.read_text().splitlines(keepends=True)
    first = _images(out)[0]
    partial = store / "partial.jsonl"
    partial.write_text("".join(line for line in lines if json.loads(line)["image"] != first))
    info = vis_priors_ray(store / "store", partial, "local", role="all", threads=1, workers=1, progress=False,
                          log=lambda s: None)
    assert info["predicted_images"] == 1
    assert partial.read_bytes() == (store / "serial.jsonl").read_bytes()


def test_vis_worker_killed_mid_job_loses_and_duplicates_nothing(ray_local, store):
    from presist.mapping.priors_vis import vis_priors_ray

    out = store / "killed.jsonl"
    n_images = len(set(_images(store / "serial.jsonl")))

    def some_done():  # the file holds some images, not all: the job is under way
        if not out.exists():
            return None
        k = len(set(_images(out)))
        return k if 0 < k < n_images else None

    killer = Killer("VisActor", some_done)
    killer.start()
    info = vis_priors_ray(store / "store", out, "local", role="all", threads=1, workers=2, batch_images=1,
                          flush_every_s=0.0, progress=False, log=lambda s: None)
    killer.stop.set()
    killer.join()
    assert killer.killed is not None, "no VisActor worker was found to kill while the job ran"
    assert 0 < killer.when < n_images
    imgs = _images(out)
    assert len(imgs) == len(_images(store / "serial.jsonl"))  # no line twice, none lost
    assert out.read_bytes() == (store / "serial.jsonl").read_bytes()
    assert info["predicted_images"] == n_images


def test_lang_on_ray_two_servers_same_priors_cache_and_resume(ray_local, tmp_path):
    from presist.persistence.priors_file import read_priors
    from tests.persistence import test_lang_pipeline as tl
    from tests.persistence.openai_stub import OpenAIStub

    MASKS, run_cli, three_step_responder = tl.MASKS, tl.run_cli, tl.three_step_responder
    # The lang tests' own three-image dataset (their fixture's body: a fixture cannot be called).
    ds = getattr(tl.dataset, "__wrapped__", tl.dataset)(tmp_path)
    serial, out, cache = tmp_path / "serial.jsonl", tmp_path / "ray.jsonl", tmp_path / "cache"
    with OpenAIStub(three_step_responder()) as s:
        assert run_cli("lang", ds, serial, s, tmp_path / "serial_cache") == 0
    with OpenAIStub(three_step_responder()) as a, OpenAIStub(three_step_responder()) as b:
        assert run_cli("lang", ds, out, f"{a.base_url},{b.base_url}", cache, "--ray", "local",
                       "--ray-batch", "1") == 0
        assert a.chat_requests and b.chat_requests  # both servers asked
        n_sent = len(a.chat_requests) + len(b.chat_requests)
        want = {r.key: (r.q25, r.q75, r.confidence) for r in read_priors(serial)}
        got = {r.key: (r.q25, r.q75, r.confidence) for r in read_priors(out)}
        assert got == want
        assert [r.key for r in read_priors(out)] == [r.key for r in read_priors(serial)]
        # Rerun over a fresh output: every answer comes from the cache, no request is sent.
        a.reset()
        b.reset()
        assert run_cli("lang", ds, tmp_path / "again.jsonl", f"{a.base_url},{b.base_url}", cache, "--ray", "local") == 0
        assert not a.chat_requests and not b.chat_requests
        # Resume: an image missing from the file is the only one asked again (no cache).
        keep = [line for line in out.read_text().splitlines(keepends=True) if json.loads(line)["image"] != "a.jpg"]
        out.write_text("".join(keep))
        assert run_cli("lang", ds, out, f"{a.base_url},{b.base_url}", tmp_path / "cold", "--ray", "local") == 0
        asked = a.chat_requests + b.chat_requests
        assert 0 < len(asked) < n_sent
        assert {r.key for r in read_priors(out)} == set(want)
    assert len(MASKS["a.jpg"]) == 2


def test_lang_on_ray_unreachable_server_is_a_clear_error(ray_local, tmp_path, capsys):
    from tests.persistence import test_lang_pipeline as tl
    from tests.persistence.openai_stub import free_port

    ds = getattr(tl.dataset, "__wrapped__", tl.dataset)(tmp_path)
    dead = f"http://127.0.0.1:{free_port()}/v1"
    assert tl.run_cli("lang", ds, tmp_path / "p.jsonl", dead, tmp_path / "c", "--retries", "1", "--ray", "local") == 2
    assert "error" in capsys.readouterr().err
    assert tl.run_cli("lang", ds, tmp_path / "p.jsonl", f"{dead},{dead}", tmp_path / "c", "--retries", "0") == 2
    assert "need --ray" in capsys.readouterr().err
