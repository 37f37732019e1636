"""PreSIST-Lang: survival priors (q25, q75) per instance mask from a vision-language model.

Modules: ``client`` (OpenAI-compatible chat client), ``views`` (the three images sent per mask),
``durations`` (reading "10 min" & co.), ``cache`` (content-addressed answers on disk) and
``pipeline`` (the three-step predictor and the single-query / per-horizon baselines).

Prompts are plain text files ``prompts/<step>_<PROMPT_VERSION>.txt``. Changing a prompt's meaning
means a new version (new files, bump PROMPT_VERSION), so cached answers and written priors stay
traceable to the exact wording that produced them.
"""
from __future__ import annotations

import re
from functools import lru_cache
from importlib import resources

__all__ = ["PROMPT_STEPS", "PROMPT_VERSION", "load_prompt", "render_prompt"]

PROMPT_VERSION = "v1"
PROMPT_STEPS = ("scene", "instance", "reasoning", "single", "per_horizon", "repair")

_PLACEHOLDER = re.compile(r"\{\{(\w+)\}\}")


@lru_cache(maxsize=None)
def load_prompt(step: str, version: str = PROMPT_VERSION) -> str:
    """The template text of ``prompts/<step>_<version>.txt``."""
    if step not in PROMPT_STEPS:
        raise ValueError(f"prompt step {step!r}: expected one of {', '.join(PROMPT_STEPS)}")
    res = resources.files(__name__).joinpath("prompts", f"{step}_{version}.txt")
    try:
        return res.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"no prompt file prompts/{step}_{version}.txt in {__name__}") from None


def render_prompt(step: str, version: str = PROMPT_VERSION, **values: object) -> str:
    """The template with every ``{{name}}`` replaced; a missing or unused value is an error."""
    template = load_prompt(step, version)
    wanted = set(_PLACEHOLDER.findall(template))
    missing, unused = wanted - set(values), set(values) - wanted
    if missing or unused:
        raise ValueError(
            f"prompt {step}_{version}: placeholders {sorted(wanted)}; missing {sorted(missing)}, unused {sorted(unused)}"
        )
    text = _PLACEHOLDER.sub(lambda m: str(values[m.group(1)]), template)
    # An empty optional line (no label hint) must not leave a gap the model reads as a section break.
    return re.sub(r"\n{3,}", "\n\n", text).strip() + "\n"
