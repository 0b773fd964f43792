"""Language: the sentence encoder, the instruction set, instruction matching."""

from mfjax.language.cache import CachedEncoder, default_cache_dir
from mfjax.language.encoder import (MiniLMEncoder, TextEncoder, default_encoder, encode,
                                    find_model_dir)
from mfjax.language.instructions import (CATEGORIES, SPLITS, TASK_IDS, all_phrasings,
                                         canonical_description, check_split,
                                         join_steps, sample_instruction, stages_for, task_category,
                                         task_ids, task_method)
from mfjax.language.matching import (MIN_SCORE, InstructionError, MatchResult,
                                     complete_plan, match_instruction, split_steps)

__all__ = [
    "CachedEncoder", "default_cache_dir", "MiniLMEncoder", "TextEncoder",
    "default_encoder", "encode", "find_model_dir", "CATEGORIES", "SPLITS", "TASK_IDS",
    "all_phrasings", "canonical_description", "check_split", "join_steps", "sample_instruction",
    "stages_for", "task_category", "task_ids", "task_method", "MIN_SCORE",
    "InstructionError", "MatchResult", "complete_plan", "match_instruction", "split_steps",
]
