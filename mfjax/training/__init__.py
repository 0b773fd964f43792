"""Generic training utilities: device mesh and sharding, optimizer, deterministic batch
order, orbax checkpoints with resume, JSON-line metrics and a progress bar."""

from mfjax.training.checkpoint import CheckpointManager
from mfjax.training.mesh import batch_sharding, make_mesh, replicated, shard_batch
from mfjax.training.metrics import MetricsWriter, Progress
from mfjax.training.optim import make_optimizer, make_schedule
from mfjax.training.order import batch_indices

__all__ = ["CheckpointManager", "MetricsWriter", "Progress", "batch_indices",
           "batch_sharding", "make_mesh", "make_optimizer", "make_schedule", "replicated",
           "shard_batch"]
