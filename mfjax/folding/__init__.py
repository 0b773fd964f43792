"""Heuristic fold programs (the oracle): stages, plans, and the batched fold driver."""

from mfjax.folding.plans import FoldPlan, FoldTiming, arc_path, plan_stage, stage_controls
from mfjax.folding.program import (GRASP_CAPACITY, StageInputs, StageResult, fold_sequence_host,
                                   fold_stage, fold_stage_batch, grasp_set, keypoint_arrays,
                                   plan_stage_inputs)
from mfjax.folding.stages import (DEFAULT_SEQUENCE, SEQUENCES, STAGES, check_sequence,
                                  check_stage, num_grippers, split_task_id, task_id)

__all__ = [
    "FoldPlan", "FoldTiming", "arc_path", "plan_stage", "stage_controls", "GRASP_CAPACITY",
    "StageInputs", "StageResult", "plan_stage_inputs", "fold_sequence_host", "fold_stage",
    "fold_stage_batch", "grasp_set", "keypoint_arrays", "DEFAULT_SEQUENCE", "SEQUENCES", "STAGES", "check_sequence",
    "check_stage", "num_grippers", "split_task_id", "task_id",
]
