"""orbax checkpoints of a training state, the run's config as JSON beside them, resume.

Layout of a workdir:
  config.json      the run's configuration (written once; a resumed run must match it)
  checkpoints/     orbax steps (`<step>/`), kept `max_to_keep` at a time
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp


class CheckpointManager:
    """Saves a pytree state every `save_every` steps (and when forced); restores the latest.

    Args:
      workdir: the run's directory.
      save_every: steps between checkpoints.
      max_to_keep: how many checkpoints to keep.
    """

    def __init__(self, workdir: str | Path, save_every: int = 1000, max_to_keep: int = 3):
        if save_every < 1:
            raise ValueError(f"save_every must be >= 1, got {save_every}")
        self.workdir = Path(workdir).absolute()
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.save_every = save_every
        self._mgr = ocp.CheckpointManager(
            self.workdir / "checkpoints",
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep,
                                                 save_interval_steps=1, create=True))

    @property
    def config_path(self) -> Path:
        return self.workdir / "config.json"

    def write_config(self, config: dict[str, Any], ignore: tuple[str, ...] = ()) -> None:
        """Writes config.json; if one exists (a resumed run), it must agree with `config`
        on every key not in `ignore`, else ValueError names the differing keys."""
        config = json.loads(json.dumps(config))  # tuples -> lists, as read back
        if self.config_path.exists():
            old = json.loads(self.config_path.read_text())
            diff = sorted(k for k in set(old) | set(config)
                          if k not in ignore and old.get(k) != config.get(k))
            if diff:
                raise ValueError(
                    f"{self.config_path} belongs to a run with a different configuration "
                    f"(differs in {diff}: {[(old.get(k), config.get(k)) for k in diff]}); "
                    f"use a fresh workdir or the same settings")
        tmp = self.config_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(config, indent=2, sort_keys=True))
        tmp.replace(self.config_path)

    def read_config(self) -> dict[str, Any]:
        return json.loads(self.config_path.read_text())

    def start_record(self, init_from) -> dict[str, str]:
        """{"init_from": stem} for config.json when a run starts from saved parameters
        (fine-tuning), or when it resumes such a run (which then needs no init_from)."""
        if init_from is not None:
            return {"init_from": str(init_from)}
        previous = self.read_config() if self.config_path.exists() else {}
        return {"init_from": previous["init_from"]} if "init_from" in previous else {}

    def latest_step(self) -> int | None:
        return self._mgr.latest_step()

    def maybe_save(self, step: int, state: Any, force: bool = False) -> bool:
        """Saves at multiples of save_every (or when forced). Returns whether it saved."""
        if not force and step % self.save_every:
            return False
        if step in self._mgr.all_steps():
            return False
        self._mgr.save(step, args=ocp.args.StandardSave(state), force=True)
        return True

    def restore(self, state_like: Any, step: int | None = None) -> tuple[Any, int] | None:
        """Restores `step` (default the latest) onto the structure, shapes and shardings
        of `state_like`. Returns (state, step), or None when there is no checkpoint."""
        step = self.latest_step() if step is None else step
        if step is None:
            return None
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state_like)
        state = self._mgr.restore(step, args=ocp.args.StandardRestore(abstract))
        return state, step

    def wait(self) -> None:
        self._mgr.wait_until_finished()

    def close(self) -> None:
        self._mgr.wait_until_finished()
        self._mgr.close()
