"""VLM survival priors (q25, q75) per mask via an OpenAI-compatible server.

Works with vLLM, Ollama and hosted APIs:
``presist priors lang | lang-single | lang-per-horizon DATASET --endpoint URL --model NAME --out priors.jsonl``.

Dataset → one MaskItem per instance mask (map images by default, or ``--images``) → the
persistence.lang pipeline → ``priors.jsonl`` (+ ``<out>.failures.jsonl`` for masks that failed,
and one summary line). mapping/priors.py adds the positional DATASET, ``--out`` and sets
``args.source``; this module adds the rest.

Exit codes: 0 every mask predicted; 1 some masks failed (priors written for the others, the
failures file says why); 2 nothing could run (bad dataset or options, server unreachable, unknown
model, key refused).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from presist.mapping.dataset import Dataset, DatasetError, load
from presist.persistence.atomic import atomic_write_text
from presist.persistence.lang import PROMPT_VERSION
from presist.persistence.lang.cache import ResponseCache, default_cache_dir
from presist.persistence.lang.client import ClientConfig, LangError, api_key_from_env
from presist.persistence.lang.durations import DurationError, format_duration, parse_duration
from presist.persistence.lang.pipeline import DEFAULT_HORIZONS_S, SOURCES, LangConfig, MaskItem, RunResult, predict
from presist.persistence.lang.views import ViewOptions
from presist.persistence.priors_file import PriorRecord

__all__ = ["add_arguments", "iter_mask_items", "run", "select_images"]

SOURCE_HELP = {
    "lang": "PreSIST-Lang, three steps: scene description (once per image) + instance description → text-only reasoning",
    "lang-single": "baseline: one query with the three images → q25, q75 directly",
    "lang-per-horizon": "baseline: P(still there) at each horizon → least-squares Weibull fit → q25, q75",
}


def _horizons(text: str) -> tuple[float, ...]:
    try:
        hs = tuple(parse_duration(p) for p in text.split(",") if p.strip())
    except DurationError as e:
        raise argparse.ArgumentTypeError(f"--horizons: {e}") from None
    if len(hs) < 2 or any(h <= 0 for h in hs) or any(b <= a for a, b in zip(hs, hs[1:])):
        raise argparse.ArgumentTypeError(
            f"--horizons: need at least 2 increasing positive durations, comma separated, got {text!r}"
        )
    return hs


def _positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return v


def add_arguments(parser: argparse.ArgumentParser, source: str = "lang") -> None:
    if source not in SOURCES:
        raise ValueError(f"priors_lang: source {source!r} is not one of {', '.join(SOURCES)}")
    parser.description = (parser.description or "") + (" " if parser.description else "") + SOURCE_HELP[source]
    g = parser.add_argument_group("language model server (any OpenAI-compatible chat-completions API)")
    g.add_argument("--endpoint", required=True, metavar="URL",
                   help="API base, e.g. http://127.0.0.1:8000/v1 (vLLM) or http://127.0.0.1:11434/v1 (Ollama); "
                        "key from $PRESIST_API_KEY or $OPENAI_API_KEY")
    g.add_argument("--model", required=True, metavar="NAME", help="model name as the server lists it")
    g.add_argument("--concurrency", type=_positive_int, default=8, help="chat requests in flight (default 8)")
    g.add_argument("--timeout", type=float, default=120.0, metavar="S", help="per request (default 120 s)")
    g.add_argument("--retries", type=int, default=3, help="retries after HTTP 5xx/429/timeouts (default 3)")
    g.add_argument("--retry-delay", type=float, default=1.0, metavar="S",
                   help="back-off base: waits S, 2S, 4S, ... (default 1 s)")
    g.add_argument("--repair-tries", type=int, default=2,
                   help="repair turns for a malformed answer before the mask fails (default 2)")
    g.add_argument("--temperature", type=float, default=0.0)
    s = parser.add_argument_group("what to predict")
    s.add_argument("--images", nargs="+", metavar="NAME",
                   help="only these images (names as in images.jsonl; commas also separate); default: all map images")
    s.add_argument("--no-label-hints", action="store_true",
                   help="do not tell the model the dataset's instance labels")
    s.add_argument("--max-side", type=_positive_int, default=768, metavar="PX",
                   help="long side of the full-image views sent (default 768)")
    s.add_argument("--crop-side", type=_positive_int, default=512, metavar="PX",
                   help="long side of the crop view sent (default 512)")
    if source == "lang-per-horizon":
        s.add_argument("--horizons", type=_horizons, default=DEFAULT_HORIZONS_S,
                       help="comma-separated durations asked about (default: "
                            + ", ".join(format_duration(h) for h in DEFAULT_HORIZONS_S) + ")")
    c = parser.add_argument_group("cache and outputs")
    c.add_argument("--cache", metavar="DIR",
                   help="answer cache (default $PRESIST_CACHE, else $XDG_CACHE_HOME/presist, else ~/.cache/presist)")
    c.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")
    c.add_argument("--refresh", action="store_true", help="ask again even when an answer is cached")
    c.add_argument("--failures", metavar="PATH", help="failed masks (default <out>.failures.jsonl)")
    from presist.mapping.priors_ray import add_ray_arguments  # no ray import: only the options

    add_ray_arguments(parser, "lang")


def select_images(ds: Dataset, names: list[str] | None) -> list[str]:
    """The images to predict: ``names`` (validated, in dataset order) or every map image."""
    if not names:
        return [im.name for im in ds.by_role("map")]
    wanted = [n.strip() for arg in names for n in arg.split(",") if n.strip()]
    known = {im.name for im in ds.images}
    unknown = [n for n in wanted if n not in known]
    if unknown:
        raise ValueError(
            f"--images: {', '.join(repr(n) for n in unknown[:10])} not in {ds.root / 'images.jsonl'}"
        )
    chosen = set(wanted)
    return [im.name for im in ds.images if im.name in chosen]


def iter_mask_items(ds: Dataset, names: list[str]) -> Iterator[MaskItem]:
    """One item per listed instance, image and mask loaded once per image (lazily)."""
    for name in names:
        inst = ds.instances(name)
        if not inst:
            continue
        ids = ds.load_mask(name)
        if ids is None:
            continue
        image = ds.load_image(name)
        for mid in sorted(inst):
            yield MaskItem(name, image, ids == mid, int(mid), inst[mid].label or None)


# ----------------------------------------------------------------------------- Ray

RAY_FLUSH_EVERY_S = 10.0


class LangActor:
    """One slot on one VLM server: runs the serial pipeline on batches of images."""

    def __init__(self, dataset: str, client: dict[str, Any], config: dict[str, Any], source: str,
                 cache_dir: str | None):
        from presist.persistence.lang.cache import ResponseCache

        self.ds = load(dataset)
        self.client, self.config, self.source = client, config, source
        self.cache = None if cache_dir is None else ResponseCache(cache_dir)

    def predict(self, names: list[str]) -> dict[str, Any]:
        from presist.persistence.lang.client import ClientConfig
        from presist.persistence.lang.pipeline import LangConfig, predict

        total = sum(len(self.ds.instances(n)) for n in names)
        res = predict(iter_mask_items(self.ds, names), ClientConfig(**self.client), self.cache,
                      LangConfig.from_any(self.config), source=self.source, total=total, progress=False)
        return {"names": names,
                "records": [PriorRecord(p.image_name, p.mask_id, p.q25, p.q75, self.source, p.confidence, p.extra)
                            for p in res.predictions],
                "failures": [f.to_json() for f in res.failures], "stats": res.stats.to_json()}


def lang_priors_ray(ds_root: str | Path, names: list[str], out: Path, address: str, endpoints: list[str],
                    client: dict[str, Any], config: dict[str, Any], source: str, cache_dir: str | None,
                    actors_per_server: int = 1, batch_images: int = 4, flush_every_s: float = RAY_FLUSH_EVERY_S,
                    log: Callable[[str], None] = print) -> dict[str, Any]:
    """The lang priors of ``names`` on a Ray cluster: (records written to ``out``, failures, summed stats).

    Resume: images whose every mask is in ``out`` from this source, model and prompt version are not
    asked again (the answer cache makes the others cheap too)."""
    import ray

    from presist.mapping.priors_ray import Collector
    from presist.mapping.ray_cluster import connect, run_on_actors
    from presist.persistence.priors_file import PriorsFileError, read_priors

    t0 = time.perf_counter()
    ds = load(ds_root)
    keys = [(n, int(m)) for n in names for m in sorted(ds.instances(n))]
    order = {k: j for j, k in enumerate(keys)}
    old: list[PriorRecord] = []
    if out.exists():
        try:
            old = read_priors(out, known=set(keys))
        except PriorsFileError:
            old = []
        ok = [r for r in old if r.source == source and r.extra.get("model") == config["model"]
              and r.extra.get("prompt_version") == PROMPT_VERSION]
        if len(ok) < len(old):
            log(f"{source}: {len(old) - len(ok)} line(s) of {out} are from another source, model or prompt version; "
                "asking again")
        by: dict[str, list[PriorRecord]] = {}
        for r in ok:
            by.setdefault(r.image, []).append(r)
        old = [r for n in names if n in by and len(by[n]) == len(ds.instances(n)) for r in by[n]]
    col = Collector(out, old, order, flush_every_s)
    todo = [n for n in names if n not in col.by_image]
    if col.by_image:
        log(f"{source}: {len(col.by_image)} images already in {out}, {len(todo)} to go")
    connect(address)
    per_server = max(1, int(config.get("concurrency", 8)) // max(1, actors_per_server))
    Actor = ray.remote(num_cpus=0.25, max_restarts=-1, max_task_retries=-1)(LangActor)
    actors = []
    for url in endpoints:
        for _ in range(max(1, actors_per_server)):
            actors.append(Actor.remote(str(ds.root), {**client, "base_url": url, "max_connections": per_server},
                                       {**config, "concurrency": per_server}, source, cache_dir))
    batches = [todo[i:i + max(1, batch_images)] for i in range(0, len(todo), max(1, batch_images))]
    failures: list[dict[str, Any]] = []
    stats: dict[str, float] = {}

    def take(got: dict[str, Any]) -> None:
        per: dict[str, list[PriorRecord]] = {n: [] for n in got["names"]}
        for r in got["records"]:
            per[r.image].append(r)
        failed = {f["image"] for f in got["failures"]}
        for n, recs in per.items():
            if n not in failed and recs:
                col.add(n, recs)
            elif recs:  # an image with some failed masks: keep its priors, redo it on a rerun
                col.by_image.setdefault(n, recs)
        failures.extend(got["failures"])
        for k, v in got["stats"].items():
            if isinstance(v, (int, float)):
                stats[k] = stats.get(k, 0) + v

    try:
        run_on_actors(actors, batches, "predict", take)  # at most two batches queued per actor
    finally:
        col.flush()
        for a in actors:
            ray.kill(a)
    stats["wall_s"] = time.perf_counter() - t0
    return {"records": col.records(), "failures": failures, "stats": stats, "duplicates": col.duplicates,
            "asked_images": len(todo), "servers": len(endpoints), "actors": len(actors)}


def _write_failures(path: Path, result: RunResult) -> None:
    if result.failures:
        atomic_write_text(path, "".join(json.dumps(f.to_json()) + "\n" for f in result.failures))
    elif path.exists():
        path.unlink()  # a stale list from an earlier run would contradict this one


def run(args: argparse.Namespace) -> int:
    source = getattr(args, "source", None) or "lang"
    prog = f"presist priors {source}"

    def fail(msg: str) -> int:
        print(f"{prog}: error: {msg}", file=sys.stderr)
        return 2

    if source not in SOURCES:
        return fail(f"unknown source {source!r}; expected one of {', '.join(SOURCES)}")
    from presist.persistence.priors_file import PriorRecord, write_priors

    try:
        ds = load(args.dataset)
        names = select_images(ds, args.images)
        cfg = LangConfig(
            model=args.model,
            concurrency=args.concurrency,
            temperature=args.temperature,
            repair_tries=args.repair_tries,
            label_hints=not args.no_label_hints,
            horizons_s=getattr(args, "horizons", DEFAULT_HORIZONS_S),
            refresh=args.refresh,
            views=ViewOptions(full_max_side=args.max_side, crop_max_side=args.crop_side),
        )
        client_cfg = ClientConfig(
            base_url=args.endpoint,
            model=args.model,
            api_key=api_key_from_env(),
            timeout_s=args.timeout,
            retries=args.retries,
            retry_base_delay_s=args.retry_delay,
            max_connections=args.concurrency,
        )
    except (DatasetError, ValueError) as e:
        return fail(str(e))
    total = sum(len(ds.instances(n)) for n in names)
    if total == 0:
        return fail(
            f"no instance masks in the {'chosen' if args.images else 'map'} images of {ds.root} "
            "(masks/<image>.png + masks/<image>.json)"
        )
    out = Path(args.out)
    failures_path = Path(args.failures) if args.failures else Path(str(out) + ".failures.jsonl")
    cache = None if args.no_cache else ResponseCache(default_cache_dir(args.cache))
    if getattr(args, "ray", None):
        return _run_ray(args, prog, ds, names, out, failures_path, cfg, client_cfg, cache, source)
    if "," in args.endpoint:
        return fail(f"--endpoint {args.endpoint!r}: several servers (comma separated) need --ray")
    try:
        result = predict(iter_mask_items(ds, names), client_cfg, cache, cfg, source=source, total=total)
    except LangError as e:
        return fail(str(e))

    records = [
        PriorRecord(
            image=p.image_name,
            mask_id=p.mask_id,
            q25=p.q25,
            q75=p.q75,
            source=source,
            confidence=p.confidence,
            extra=p.extra,
        )
        for p in result.predictions
    ]
    out.parent.mkdir(parents=True, exist_ok=True)
    write_priors(out, records)
    _write_failures(failures_path, result)
    line = f"{prog}: {result.stats.summary()} → {out}"
    if result.failures:
        line += f"; failures → {failures_path}"
    line += f" (model {args.model}, prompts {PROMPT_VERSION}"
    line += ", no cache)" if cache is None else f", cache {cache.root})"
    print(line)
    return 1 if result.failures else 0


def _run_ray(args: argparse.Namespace, prog: str, ds: Dataset, names: list[str], out: Path, failures_path: Path,
             cfg: LangConfig, client_cfg: ClientConfig, cache: ResponseCache | None, source: str) -> int:
    import dataclasses

    from presist.mapping.ray_cluster import RayUnavailableError

    endpoints = [u.strip() for u in args.endpoint.split(",") if u.strip()]
    client = {f.name: getattr(client_cfg, f.name) for f in dataclasses.fields(client_cfg)}
    config = cfg.to_dict() if hasattr(cfg, "to_dict") else dataclasses.asdict(cfg)
    try:
        got = lang_priors_ray(ds.root, names, out, args.ray, endpoints, client, config, source,
                              None if cache is None else str(cache.root), args.ray_actors_per_server, args.ray_batch)
    except (LangError, RayUnavailableError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # an actor's LangError that Ray could not re-raise as itself
        cause = getattr(e, "cause", None)
        if isinstance(cause, LangError):
            print(f"{prog}: error: {cause}", file=sys.stderr)
            return 2
        raise
    fails = got["failures"]
    if fails:
        atomic_write_text(failures_path, "".join(json.dumps(f) + "\n" for f in fails))
    elif failures_path.exists():
        failures_path.unlink()
    st = got["stats"]
    line = (f"{prog}: {len(got['records'])} masks in {out} ({got['asked_images']} images asked on {got['servers']} "
            f"server(s), {got['actors']} Ray actors); {len(fails)} failed; {int(st.get('chat_sent', 0))} chat requests "
            f"sent, {int(st.get('chat_cached', 0))} answers from cache; {st['wall_s']:.1f} s")
    if fails:
        line += f"; failures → {failures_path}"
    print(line)
    return 1 if fails else 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (``python -m mapping.priors_lang lang DATASET --out ...``) for debugging."""
    argv = list(sys.argv[1:] if argv is None else argv)
    source = argv.pop(0) if argv and argv[0] in SOURCES else "lang"
    p = argparse.ArgumentParser(prog=f"presist priors {source}")
    p.add_argument("dataset", metavar="DATASET")
    p.add_argument("--out", required=True, metavar="PRIORS_JSONL")
    add_arguments(p, source)
    args = p.parse_args(argv)
    args.source = source
    args.verbose = False
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
