"""Fold stages: which task ids a category has, and the stage sequences a user may ask for.

A *stage* is one fold of the paper (e.g. "short-sleeve/left": the left sleeve onto the
torso). A *sequence* is the ordered stages of a whole fold. MetaFold's default sequences
(DESIGN.md): no-sleeve [bottom-up]; short/long-sleeve [left, right, bottom-up]; pants
[left, bottom-up]. The variants below are the mirrored and reordered folds the issue asks
for, so the language model has something to be guided toward.
"""

from __future__ import annotations

from mfjax.garments.garment import CATEGORIES

SIDES = ("left", "right", "bottom-up")

STAGES: dict[str, tuple[str, ...]] = {
    "no-sleeve": ("bottom-up",),
    "short-sleeve": ("left", "right", "bottom-up"),
    "long-sleeve": ("left", "right", "bottom-up"),
    "pants": ("left", "right", "bottom-up"),
}

DEFAULT_SEQUENCE: dict[str, tuple[str, ...]] = {
    "no-sleeve": ("bottom-up",),
    "short-sleeve": ("left", "right", "bottom-up"),
    "long-sleeve": ("left", "right", "bottom-up"),
    "pants": ("left", "bottom-up"),
}

# Every sequence the dataset generator folds per garment (default first).
SEQUENCES: dict[str, tuple[tuple[str, ...], ...]] = {
    "no-sleeve": (("bottom-up",),),
    "short-sleeve": (
        ("left", "right", "bottom-up"),
        ("right", "left", "bottom-up"),
        ("bottom-up", "left", "right"),
    ),
    "long-sleeve": (
        ("left", "right", "bottom-up"),
        ("right", "left", "bottom-up"),
        ("bottom-up", "left", "right"),
    ),
    "pants": (("left", "bottom-up"), ("right", "bottom-up")),
}

def num_grippers(category: str, side: str) -> int:
    """Grippers a stage uses: every heuristic stage uses two (see `mfjax.folding.plans`:
    the side folds of tops take the cuff and the hem corner, the pants' leg folds the cuff
    and the waist corner, the bottom-up folds the two bottom corners)."""
    check_stage(category, side)
    return 2


def task_id(category: str, side: str) -> str:
    check_stage(category, side)
    return f"{category}/{side}"


def split_task_id(tid: str) -> tuple[str, str]:
    """'short-sleeve/left' -> ('short-sleeve', 'left'), validated."""
    if not isinstance(tid, str) or tid.count("/") != 1:
        raise ValueError(f"task id {tid!r} is not of the form 'category/side'")
    category, side = tid.split("/")
    check_stage(category, side)
    return category, side


def check_stage(category: str, side: str) -> None:
    if category not in CATEGORIES:
        raise ValueError(f"unknown garment category {category!r}; expected one of {CATEGORIES}")
    if side not in STAGES[category]:
        raise ValueError(
            f"{category!r} has no fold stage {side!r}; its stages are {STAGES[category]}")


def check_sequence(category: str, sides) -> tuple[str, ...]:
    sides = tuple(sides)
    if not sides:
        raise ValueError("a fold sequence needs at least one stage")
    for s in sides:
        check_stage(category, s)
    if len(set(sides)) != len(sides):
        raise ValueError(f"fold sequence {sides} repeats a stage")
    return sides
