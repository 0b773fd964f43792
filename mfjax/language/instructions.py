"""The instruction set: canonical task ids, the paraphrase grammar, the seen/unseen split.

Data lives in `data/instructions/` (`tasks.json`, `seen.json`, `unseen.json`).

- Seen phrasings (training texts): MetaFold's grammar `"{prefix} {noun} {method}."` with
  prefixes, per-category garment nouns and method phrases, side methods mirrored
  left <-> right; the canonical description of each task is seen too.
- Unseen phrasings (evaluation only): hand-written templates with other verbs, word
  orders, synonyms ("bring the hem up to the collar", "tuck the right arm in"), other
  garment nouns and prefixes. `check_split()` verifies the two never share a phrasing.
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

CATEGORIES = ("no-sleeve", "short-sleeve", "long-sleeve", "pants")
SPLITS = ("seen", "unseen")
_MIRROR = {"left": "right", "right": "left"}


def instructions_dir() -> Path:
    """`$MFJAX_INSTRUCTIONS_DIR`, else the repository's `data/instructions/`."""
    env = os.environ.get("MFJAX_INSTRUCTIONS_DIR")
    path = Path(env) if env else Path(__file__).resolve().parents[2] / "data" / "instructions"
    if not (path / "tasks.json").is_file():
        raise FileNotFoundError(f"instruction set not found: {path}/tasks.json "
                                f"(set MFJAX_INSTRUCTIONS_DIR to the data/instructions folder)")
    return path


@functools.lru_cache(maxsize=None)
def _load() -> dict[str, Any]:
    root = instructions_dir()
    return {name: json.loads((root / f"{name}.json").read_text())
            for name in ("tasks", "seen", "unseen")}


def task_ids(category: str | None = None) -> tuple[str, ...]:
    """All canonical task ids (of one category when given), in tasks.json order."""
    if category is not None:
        _check_category(category)
    return tuple(t for t, v in _load()["tasks"]["tasks"].items()
                 if category is None or v["category"] == category)


TASK_IDS = ("no-sleeve/bottom-up", "short-sleeve/left", "short-sleeve/right",
            "short-sleeve/bottom-up", "long-sleeve/left", "long-sleeve/right",
            "long-sleeve/bottom-up", "pants/left", "pants/right", "pants/bottom-up")


def _check_category(category: str) -> None:
    if category not in CATEGORIES:
        raise ValueError(f"unknown garment category {category!r}; expected one of "
                         f"{', '.join(CATEGORIES)}")


def _check_task(task_id: str) -> dict[str, str]:
    tasks = _load()["tasks"]["tasks"]
    if task_id not in tasks:
        raise ValueError(f"unknown task id {task_id!r}; expected one of {', '.join(tasks)}")
    return tasks[task_id]


def task_category(task_id: str) -> str:
    return _check_task(task_id)["category"]


def task_method(task_id: str) -> str:
    """'left', 'right' or 'bottom-up'."""
    return _check_task(task_id)["method"]


def canonical_description(task_id: str) -> str:
    """MetaFold's training wording, e.g. 'Fold the pants from the left.'."""
    return _check_task(task_id)["description"]


def stages_for(category: str, order: Sequence[str] | None = None) -> list[str]:
    """The task ids a garment of `category` is folded through, in order.

    order: methods ('left', 'right', 'bottom-up') or task ids of that category; default
    the category's default sequence (no-sleeve: bottom-up; short/long-sleeve: left, right,
    bottom-up; pants: left, bottom-up).
    """
    _check_category(category)
    if order is None:
        order = _load()["tasks"]["default_stages"][category]
    out = []
    for m in order:
        tid = m if "/" in m else f"{category}/{m}"
        if tid not in task_ids(category):
            raise ValueError(f"stage {m!r} does not exist for category {category!r}; "
                             f"its stages are {', '.join(task_ids(category))}")
        out.append(tid)
    return out


def _limb_group(category: str) -> str:
    return "pants" if category == "pants" else "top"


def _fill(template: str, side: str | None, **kw) -> str:
    if side is not None:
        kw.update(side=side, other=_MIRROR[side])
    return template.format(**kw)


def _seen_phrasings(task_id: str) -> list[str]:
    cat, method = task_category(task_id), task_method(task_id)
    g = _load()["seen"]
    limb = "leg" if cat == "pants" else "sleeve"
    if method == "bottom-up":
        methods = list(g["methods"]["bottom-up"])
        side = None
    else:
        methods = g["methods"]["side"]
        side = method
    out = [canonical_description(task_id)]
    for prefix in g["prefixes"]:
        for noun in g["nouns"][cat]:
            for m in methods:
                text = g["template"].format(prefix=prefix, noun=noun,
                                            method=_fill(m, side, limb=limb))
                out.append(text)
    return list(dict.fromkeys(out))


def _capitalize(s: str) -> str:
    return s[:1].upper() + s[1:]


def _unseen_phrasings(task_id: str) -> list[str]:
    cat, method = task_category(task_id), task_method(task_id)
    g = _load()["unseen"]
    group = _limb_group(cat)
    key = f"{group}/{'bottom-up' if method == 'bottom-up' else 'side'}"
    side = None if method == "bottom-up" else method
    prefixes = g["prefixes"]
    out, n = [], 0
    for template in g["templates"][key]:
        nouns = g["nouns"][cat] if "{noun}" in template else [None]
        limbs = g["limbs"][group] if "{limb}" in template else [None]
        for noun in nouns:
            for limb in limbs:
                body = _fill(template, side, noun=noun, limb=limb)
                if n % 2 and not body.startswith("the "):
                    text = f"{prefixes[(n // 2) % len(prefixes)]} {body}."
                else:
                    text = _capitalize(body) + "."
                out.append(text)
                n += 1
    return list(dict.fromkeys(out))


@functools.lru_cache(maxsize=None)
def _phrasings(task_id: str, split: str) -> tuple[str, ...]:
    if split == "seen":
        return tuple(_seen_phrasings(task_id))
    return tuple(_unseen_phrasings(task_id))


def all_phrasings(task_id: str, split: str = "seen") -> list[str]:
    """Every phrasing of `task_id` in `split` ('seen' includes the canonical description)."""
    _check_task(task_id)
    if split not in SPLITS:
        raise ValueError(f"split must be 'seen' or 'unseen', got {split!r}")
    return list(_phrasings(task_id, split))


def _index(key, n: int) -> int:
    """A uniform index in [0, n) from a jax PRNG key, an int seed or a numpy Generator."""
    if isinstance(key, np.random.Generator):
        return int(key.integers(n))
    if isinstance(key, (int, np.integer)):
        return int(np.random.default_rng(int(key)).integers(n))
    import jax
    return int(jax.random.randint(key, (), 0, n))


def sample_instruction(task_id: str, key, split: str = "seen") -> str:
    """One phrasing of `task_id` drawn uniformly from `all_phrasings(task_id, split)`.

    key: a jax PRNG key, an int seed or a `numpy.random.Generator`.
    """
    phr = all_phrasings(task_id, split)
    return phr[_index(key, len(phr))]


def join_steps(steps: Sequence[str]) -> str:
    """One multi-stage instruction from stage phrasings, in order: "a, then b, then c."

    Each step's own closing period is dropped so the sentence ends once, with the last.
    """
    if not steps:
        raise ValueError("join_steps needs at least one step")
    parts = [s.strip().rstrip(".").strip() for s in steps]
    if not all(parts):
        raise ValueError(f"join_steps got an empty step in {list(steps)!r}")
    return ", then ".join(parts) + "."


def check_split() -> None:
    """Raises ValueError if a seen and an unseen phrasing coincide (case-insensitive), or
    if the unseen nouns or prefixes overlap the seen ones."""
    seen = {p.lower().rstrip(".") for t in TASK_IDS for p in all_phrasings(t, "seen")}
    for t in TASK_IDS:
        for p in all_phrasings(t, "unseen"):
            if p.lower().rstrip(".") in seen:
                raise ValueError(f"unseen phrasing {p!r} of {t} is also seen")
    d = _load()
    seen_nouns = {n.lower() for ns in d["seen"]["nouns"].values() for n in ns}
    for ns in d["unseen"]["nouns"].values():
        for n in ns:
            if n.lower() in seen_nouns:
                raise ValueError(f"unseen noun {n!r} is also a seen noun")
    seen_prefixes = {p.lower() for p in d["seen"]["prefixes"]}
    for p in d["unseen"]["prefixes"]:
        if p.lower() in seen_prefixes:
            raise ValueError(f"unseen prefix {p!r} is also a seen prefix")
