"""The model card of a PreSIST-Vis checkpoint: what it was supervised on, which stores it saw.

Stored in the checkpoint (``doc["card"]``) by ``presist vis train`` / ``presist vis adapt`` and
printed wherever its numbers appear, so that a model trained on a synthetic store's own truth is
never read as a zero-shot one. Plain data only (the checkpoint loads with ``weights_only``).

* ``supervision``: ``generator truth`` (``oracle`` / ``oracle-context`` labels: the synthetic
  generator's tracks.jsonl), ``pseudo-labels`` (PreSIST-Lang, another Vis model), ``class table``,
  ``constant``, or ``other``: what the training labels were;
* ``adapted`` (``presist vis adapt``): the map, evidence logs and counts of the censored lives it
  was then fine-tuned on (what a deployed map observed; no ground truth); the supervision stays
  the base model's;
* ``labels``: the label sources (priors files' ``source``), each with what it means;
* ``stores``: one entry per dataset seen, ``role`` train / val / adapt, with its name, the
  generator's preset and seed when it is a synthetic store, and ``sha1`` (``dataset_sha1``);
* ``backbone_weights_sha1``: the SHA-1 of the pretrained backbone's weights file (None: random
  init, everything is in the checkpoint).
"""
from __future__ import annotations

from collections.abc import Iterable
from typing import Any

__all__ = ["LABELS", "card_of", "describe", "model_card", "stores_of", "supervision_of"]

# label source -> (supervision kind, what the label is)
LABELS: dict[str, tuple[str, str]] = {
    "oracle": ("generator truth", "the true remaining life at each image's time (the synthetic store's tracks.jsonl)"),
    "oracle-context": ("generator truth", "each context's true lifetime counted from placement, not from the "
                                          "sighting (the synthetic store's tracks.jsonl)"),
    "lang": ("pseudo-labels", "PreSIST-Lang: a vision-language model in three steps"),
    "lang-single": ("pseudo-labels", "a vision-language model, one query per mask"),
    "lang-per-horizon": ("pseudo-labels", "a vision-language model asked per horizon"),
    "vis": ("pseudo-labels", "another PreSIST-Vis model"),
    "table": ("class table", "the per-label class table (no image context)"),
    "constant": ("constant", "one (q25, q75) for every mask"),
}

# How each kind reads in a sentence ("supervised on ...").
_PHRASE = {"generator truth": "the generator's truth", "pseudo-labels": "pseudo-labels",
           "class table": "a class table", "constant": "a constant prior", "other": "labels of unknown kind"}


def supervision_of(sources: Iterable[str]) -> str:
    """The supervision kind of a set of label sources; ground truth wins (it is what must be said)."""
    kinds = [LABELS.get(s, ("other", ""))[0] for s in sources]
    for k in ("generator truth", "pseudo-labels", "class table", "constant"):
        if k in kinds:
            return k
    return "other"


def model_card(sources: Iterable[str], stores: list[dict[str, Any]], backbone_weights_sha1: str | None = None,
               **extra: Any) -> dict[str, Any]:
    sources = sorted(set(sources))
    kind = supervision_of(sources)
    card: dict[str, Any] = {
        "supervision": kind,
        "labels": {s: LABELS.get(s, ("other", "unknown source"))[1] for s in sources},
        "stores": list(stores),
        "backbone_weights_sha1": backbone_weights_sha1,
        "zero_shot": kind not in ("generator truth",),
    }
    card.update(extra)
    card["summary"] = describe(card)
    return card


def describe(card: dict[str, Any]) -> str:
    """One line: 'supervised on the generator's truth (oracle labels: ...), trained on 3 stores ...'."""
    kind = card.get("supervision", "other")
    labels = card.get("labels", {})
    text = f"supervised on {_PHRASE.get(kind, kind)}"
    if labels:
        text += " (" + "; ".join(f"{s} labels: {what}" for s, what in labels.items()) + ")"
    by_role: dict[str, list[str]] = {}
    for st in card.get("stores", []):
        name = st.get("name") or str(st.get("path") or "?").rstrip("/").rsplit("/", 1)[-1]
        if st.get("preset") is not None:
            name = f"{st['preset']} seed {st.get('seed')}"
        by_role.setdefault(str(st.get("role", "train")), []).append(name)
    if by_role.get("train"):
        text += f"; trained on {', '.join(by_role['train'])}"
    if by_role.get("val"):
        text += f"; validated on {', '.join(by_role['val'])}"
    if card.get("fine_tuned_from"):
        text += "; fine-tuned from a model " + str(card["fine_tuned_from"].get("summary") or "?").split(";")[0]
    if kind == "generator truth":
        text += "; not zero-shot"
    if card.get("adapted"):
        a = card["adapted"]
        text += (f"; then adapted to {', '.join(by_role.get('adapt', ['?']))} from its map's own evidence, no ground "
                 f"truth ({a.get('masks_interval', 0)} interval- and {a.get('masks_right', 0)} right-censored masks)")
    return text


def card_of(doc: dict[str, Any]) -> dict[str, Any]:
    """The checkpoint's card; for a checkpoint written before cards, one derived from its provenance."""
    card = doc.get("card")
    if card:
        return {**card, "summary": describe(card)}  # the wording of this version
    prov = doc.get("provenance") or {}
    stores = [{"name": None, "path": p, "role": "train"} for p in prov.get("datasets", [])]
    return model_card(prov.get("priors_sources", []), stores)


def stores_of(doc: dict[str, Any], roles: Iterable[str] = ("train", "val")) -> list[dict[str, Any]]:
    roles = set(roles)
    return [s for s in card_of(doc).get("stores", []) if s.get("role", "train") in roles]
