"""Instruction matching: seen/unseen accuracy, multi-step order, left/right, refusals, CLI."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mfjax.language import (SPLITS, TASK_IDS, InstructionError, all_phrasings,
                            complete_plan, match_instruction, split_steps, task_category,
                            task_ids)
from mfjax.language import matching

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("embeddings")


@pytest.fixture(scope="module")
def encoder(cache_dir):
    """The default (cached) encoder, its cache in a temporary folder; every phrasing's
    step texts are encoded up front in one batched call."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MFJAX_EMBEDDING_CACHE", str(cache_dir))
        matching._default_cached_encoder.cache_clear()
        enc = matching._default_cached_encoder()
        queries = [s.query for t in TASK_IDS for split in SPLITS
                   for p in all_phrasings(t, split)
                   for s in matching._analyse(split_steps(p), p)]
        enc.encode(list(dict.fromkeys(queries)))
        yield enc
    matching._default_cached_encoder.cache_clear()


def _accuracy(split, encoder, category_given=True):
    ok, n, wrong = 0, 0, []
    for t in TASK_IDS:
        for p in all_phrasings(t, split):
            n += 1
            try:
                r = match_instruction(p, task_category(t) if category_given else None,
                                      encoder=encoder)
                got = r.task_ids
            except InstructionError as e:
                got = str(e)
            if got == [t]:
                ok += 1
            else:
                wrong.append((p, t, got))
    return ok, n, wrong


def test_seen_phrasings_all_match(encoder):
    ok, n, wrong = _accuracy("seen", encoder)
    print(f"seen: {ok}/{n} = {ok / n:.4f}")
    assert ok == n, wrong[:5]


def test_unseen_phrasings(encoder):
    ok, n, wrong = _accuracy("unseen", encoder)
    print(f"unseen: {ok}/{n} = {ok / n:.4f}; wrong: {wrong[:5]}")
    assert ok / n >= 0.95, wrong[:10]


def test_free_form_regression_set(encoder):
    cases = json.loads((REPO / "tests" / "fixtures" / "instructions_blind.json").read_text())
    wrong = []
    for text, category, expected in cases["cases"]:
        try:
            got = match_instruction(text, category, encoder=encoder).task_ids
        except InstructionError as e:
            got = str(e)
        if got != expected:
            wrong.append((text, expected, got))
    n = len(cases["cases"])
    print(f"free-form regression set: {n - len(wrong)}/{n}")
    assert len(wrong) <= n // 10, wrong


def test_blind_free_form_set(encoder):
    """Written after the rules were frozen, never used to tune them (23/25 when written;
    both misses were refusals). A miss may be a refusal, never a wrong plan."""
    cases = json.loads((REPO / "tests" / "fixtures" / "instructions_blind2.json").read_text())
    ok, wrong_plans = 0, []
    for text, category, expected in cases["cases"]:
        try:
            got = match_instruction(text, category, encoder=encoder).task_ids
        except InstructionError:
            continue
        if got == expected:
            ok += 1
        else:
            wrong_plans.append((text, expected, got))
    n = len(cases["cases"])
    print(f"blind free-form set: {ok}/{n}")
    assert not wrong_plans
    assert ok / n >= 0.8


def test_lexical_side_check_fixes_embedding_confusions(encoder):
    """Embedding similarity alone (argmax within the category) confuses left and right on
    many unseen phrasings; the lexical side check gets every one of them right."""
    bank = matching._bank_for(encoder)
    confused = []
    for t in TASK_IDS:
        if t.endswith("bottom-up"):
            continue
        cat = task_category(t)
        phr = all_phrasings(t, "unseen")
        scores = bank.scores(encoder.encode(phr))
        cols = [TASK_IDS.index(c) for c in task_ids(cat)]
        for p, row in zip(phr, scores):
            if task_ids(cat)[int(np.argmax(row[cols]))] != t:
                confused.append((p, t))
    print(f"embedding-only side confusions on unseen: {len(confused)}")
    assert len(confused) >= 10
    for p, t in confused:
        assert match_instruction(p, task_category(t), encoder=encoder).task_ids == [t], p


@pytest.mark.parametrize("text,category,expected", [
    ("fold the left sleeve, then the right one, then bring the hem up", "short-sleeve",
     ["short-sleeve/left", "short-sleeve/right", "short-sleeve/bottom-up"]),
    ("First fold the right sleeve, after that the left sleeve, and finally fold it "
     "bottom-up.", "long-sleeve",
     ["long-sleeve/right", "long-sleeve/left", "long-sleeve/bottom-up"]),
    ("fold the right sleeve after the left sleeve", "long-sleeve",
     ["long-sleeve/left", "long-sleeve/right"]),
    ("Before folding the hem, fold both sleeves", "short-sleeve",
     ["short-sleeve/left", "short-sleeve/right", "short-sleeve/bottom-up"]),
    ("fold the left and right sleeves and then the hem", "long-sleeve",
     ["long-sleeve/left", "long-sleeve/right", "long-sleeve/bottom-up"]),
    ("tuck the right arm in, then the other one; then fold the shirt in half from the "
     "bottom", "short-sleeve",
     ["short-sleeve/right", "short-sleeve/left", "short-sleeve/bottom-up"]),
    ("Fold the pants from the left, then fold them bottom-up.", "pants",
     ["pants/left", "pants/bottom-up"]),
    ("fold the sleeves in and then bring the hem up to the collar", "long-sleeve",
     ["long-sleeve/left", "long-sleeve/right", "long-sleeve/bottom-up"]),
    ("Go ahead and start with the left sleeve and fold it in.", "short-sleeve",
     ["short-sleeve/left"]),
    ("Take the right sleeve and fold it over to the left.", "short-sleeve",
     ["short-sleeve/right"]),
    ("Fold the long sleeves in, right one first.", "long-sleeve",
     ["long-sleeve/right", "long-sleeve/left"]),
    ("Fold the shirt: left sleeve, right sleeve, then bottom.", "short-sleeve",
     ["short-sleeve/left", "short-sleeve/right", "short-sleeve/bottom-up"]),
])
def test_multi_step_order(encoder, text, category, expected):
    r = match_instruction(text, category, encoder=encoder)
    assert r.task_ids == expected, r
    assert len(r.scores) == len(expected) and r.category == category
    assert r.category_source == "given"


def test_category_from_the_words(encoder):
    r = match_instruction("Fold the left leg over the right leg. Next, bring the cuffs up "
                          "to the waistband.", encoder=encoder)
    assert (r.task_ids, r.category, r.category_source) == (
        ["pants/left", "pants/bottom-up"], "pants", "text")
    r = match_instruction("please fold the T-shirt from right to left", encoder=encoder)
    assert (r.task_ids, r.category_source) == (["short-sleeve/right"], "text")
    r = match_instruction("Fold the hoodie's left arm inwards.", encoder=encoder)
    assert r.task_ids == ["long-sleeve/left"]
    # Only "sleeve": short or long, decided by similarity, never no-sleeve or pants.
    r = match_instruction("fold the left sleeve", encoder=encoder)
    assert r.category in ("short-sleeve", "long-sleeve") and r.category_source == "similarity"
    assert r.task_ids == [f"{r.category}/left"]


@pytest.mark.parametrize("text", [
    "what is the weather", "What is the weather like today?", "make me a sandwich",
    "turn right at the next light", "open the door", "sing a song",
    "the left lane is closed", "hello", "move the car to the left", "tell me a joke",
    "right now", "wash the shirt", "I like my new shirt", "where are my pants",
    "put on your sweater", "roll up the windows", "take a left turn", "fold the newspaper",
    "raise your left hand", "lift the box up", "asdf qwerty", "...",
    "fold the left sleeve, then buy some milk",
])
def test_nonsense_is_refused(encoder, text):
    with pytest.raises(InstructionError, match="closest tasks|empty") as info:
        match_instruction(text, encoder=encoder)
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("text,category,message", [
    ("fold the left sleeve", "pants", "pants garment has no sleeve"),
    ("Tuck the right arm in.", "pants", "pants garment has no arm"),
    ("fold the left leg", "short-sleeve", "short-sleeve garment has no leg"),
    ("bring the cuffs up to the waistband", "long-sleeve", "has no waistband"),
    ("fold the right sleeve", "no-sleeve", "no-sleeve garment has no sleeve"),
    ("fold the vest from the left", "no-sleeve", "fold from the left, which a no-sleeve"),
    ("fold the long-sleeve shirt from the left", "short-sleeve", "long-sleeve"),
    ("fold the left sleeve of the pants", None, "different garments"),
    ("fold the left leg, then the right sleeve", None, "different garments"),
])
def test_contradictions_are_refused(encoder, text, category, message):
    with pytest.raises(InstructionError, match=message) as info:
        match_instruction(text, category, encoder=encoder)
    assert info.value.closest and info.value.closest[0][0] in TASK_IDS


def test_complete_plan_and_arguments(encoder):
    r = match_instruction("fold the right sleeve first", "long-sleeve", encoder=encoder)
    assert r.task_ids == ["long-sleeve/right"]
    assert complete_plan(r.task_ids, r.category) == [
        "long-sleeve/right", "long-sleeve/left", "long-sleeve/bottom-up"]
    assert complete_plan(["pants/bottom-up"], "pants") == ["pants/bottom-up", "pants/left"]
    with pytest.raises(ValueError, match="not a pants task"):
        complete_plan(["short-sleeve/left"], "pants")
    with pytest.raises(ValueError, match="unknown garment category"):
        match_instruction("fold it", "socks", encoder=encoder)
    with pytest.raises(InstructionError, match="empty"):
        match_instruction("   ", encoder=encoder)


def test_cli(encoder, cache_dir, capsys):
    from experiments.parse_instruction import main
    os.environ["MFJAX_EMBEDDING_CACHE"] = str(cache_dir)
    try:
        rc = main(["fold the left sleeve, then the right one, then bring the hem up",
                   "--category", "short-sleeve"])
    finally:
        del os.environ["MFJAX_EMBEDDING_CACHE"]
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["task_ids"] == [
        "short-sleeve/left", "short-sleeve/right", "short-sleeve/bottom-up"]
    assert len(out["scores"]) == 3 and out["category"] == "short-sleeve"
    # A refusal in a fresh process: non-zero, one line on stderr, no traceback.
    env = dict(os.environ, MFJAX_EMBEDDING_CACHE=str(cache_dir), JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-m", "experiments.parse_instruction",
                           "fold the left sleeve", "--category", "pants"],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "pants" in lines[0] and "closest tasks" in lines[0]
