"""The instruction set: task ids, MetaFold's wording, the grammar, the seen/unseen split."""

import re

import jax
import numpy as np
import pytest

from mfjax.language import (TASK_IDS, all_phrasings, canonical_description, check_split,
                            sample_instruction, stages_for, task_ids)
from mfjax.language.instructions import CATEGORIES


def test_task_ids_and_canonical_wording():
    assert task_ids() == TASK_IDS
    assert len(TASK_IDS) == 10 and set(task_ids("pants")) == {
        "pants/left", "pants/right", "pants/bottom-up"}
    assert canonical_description("no-sleeve/bottom-up") == "Fold the no-sleeve cloth bottom-up."
    for c in ("short", "long"):
        assert canonical_description(f"{c}-sleeve/left") == f"Fold the {c}-sleeve cloth from the left."
        assert canonical_description(f"{c}-sleeve/right") == f"Fold the {c}-sleeve cloth from the right."
        assert canonical_description(f"{c}-sleeve/bottom-up") == f"Fold the {c}-sleeve cloth bottom-up."
    assert canonical_description("pants/left") == "Fold the pants from the left."
    assert canonical_description("pants/right") == "Fold the pants from the right."
    assert canonical_description("pants/bottom-up") == "Fold the pants bottom-up."
    with pytest.raises(ValueError, match="unknown task id 'pants/sleeve'"):
        canonical_description("pants/sleeve")


def test_default_stages():
    assert stages_for("no-sleeve") == ["no-sleeve/bottom-up"]
    for c in ("short-sleeve", "long-sleeve"):
        assert stages_for(c) == [f"{c}/left", f"{c}/right", f"{c}/bottom-up"]
    assert stages_for("pants") == ["pants/left", "pants/bottom-up"]
    assert stages_for("pants", ["right", "pants/bottom-up"]) == ["pants/right", "pants/bottom-up"]
    with pytest.raises(ValueError, match="does not exist for category 'no-sleeve'"):
        stages_for("no-sleeve", ["left"])
    with pytest.raises(ValueError, match="unknown garment category 'socks'"):
        stages_for("socks")


def test_seen_grammar_is_metafolds():
    left = all_phrasings("short-sleeve/left", "seen")
    assert left[0] == "Fold the short-sleeve cloth from the left."
    for text in ("Please fold the T-shirt from left to right.",
                 "fold the shirt from the left side to the middle.",
                 "Fold the cloth from the left sleeve."):
        assert text in left
    assert "Please fold the trousers upward from the bottom." in all_phrasings(
        "pants/bottom-up", "seen")
    assert "fold the jeans from the right leg." in all_phrasings("pants/right", "seen")
    # prefixes x nouns x methods; the grammar also produces the canonical description.
    assert len(all_phrasings("pants/left", "seen")) == 4 * 4 * 5
    assert len(all_phrasings("short-sleeve/left", "seen")) == 4 * 7 * 5
    assert len(all_phrasings("no-sleeve/bottom-up", "seen")) == 4 * 7 * 4


@pytest.mark.parametrize("cat", ["short-sleeve", "long-sleeve", "pants"])
@pytest.mark.parametrize("split", ["seen", "unseen"])
def test_left_right_mirror(cat, split):
    swap = lambda s: re.sub(r"\b(left|right)\b",
                            lambda m: {"left": "right", "right": "left"}[m.group(1)], s)
    left, right = all_phrasings(f"{cat}/left", split), all_phrasings(f"{cat}/right", split)
    assert [swap(s) for s in left] == right
    assert all(re.search(r"\bleft\b", s) for s in left)


def test_split_is_disjoint_and_covers_every_task():
    check_split()
    for t in TASK_IDS:
        assert len(all_phrasings(t, "unseen")) >= 9
    assert "Bring the hem up to the collar." in all_phrasings("short-sleeve/bottom-up", "unseen")
    assert "Could you tuck the right arm in." in all_phrasings("long-sleeve/right", "unseen")
    with pytest.raises(ValueError, match="split must be"):
        all_phrasings("pants/left", "train")


def test_sample_instruction_keys():
    phr = all_phrasings("long-sleeve/left", "seen")
    a = sample_instruction("long-sleeve/left", jax.random.key(3))
    assert a == sample_instruction("long-sleeve/left", jax.random.key(3)) and a in phr
    draws = {sample_instruction("long-sleeve/left", jax.random.key(k)) for k in range(40)}
    assert len(draws) > 20
    assert sample_instruction("pants/bottom-up", 7, split="unseen") in all_phrasings(
        "pants/bottom-up", "unseen")
    rng = np.random.default_rng(0)
    assert sample_instruction("no-sleeve/bottom-up", rng) in all_phrasings("no-sleeve/bottom-up")
    assert set(CATEGORIES) == {"no-sleeve", "short-sleeve", "long-sleeve", "pants"}


def test_join_steps_ends_the_sentence_once_and_splits_back():
    from mfjax.language import join_steps, split_steps
    steps = [sample_instruction(t, 5) for t in stages_for("short-sleeve")]
    text = join_steps(steps)
    assert ".," not in text and text.endswith(".") and not text.endswith("..")
    assert text.count(", then ") == len(steps) - 1
    assert [s.rstrip(".").lower() for s in split_steps(text)] == [
        s.rstrip(".").lower() for s in steps]
    assert join_steps(["fold the skirt up."]) == "fold the skirt up."
    with pytest.raises(ValueError, match="at least one"):
        join_steps([])
    with pytest.raises(ValueError, match="empty step"):
        join_steps(["fold it", " . "])
