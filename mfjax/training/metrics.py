"""Metrics as JSON lines and a tqdm progress bar with loss and steps/s."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np


def _jsonable(v: Any) -> Any:
    if isinstance(v, (np.generic,)):
        v = v.item()
    if hasattr(v, "item") and getattr(v, "shape", None) == ():
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v


class MetricsWriter:
    """Appends one JSON object per line to `path` (flushed on every write).

    `truncate_after(step)` drops lines whose "step" is larger, so a run resumed from the
    checkpoint at `step` does not leave the lost steps' lines behind.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def truncate_after(self, step: int) -> None:
        if not self.path.exists():
            return
        keep = []
        for line in self.path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a kill
            if rec.get("step", -1) <= step:
                keep.append(line)
        self.path.write_text("".join(l + "\n" for l in keep))

    def write(self, record: dict[str, Any]) -> None:
        rec = {k: _jsonable(v) for k, v in record.items()}
        with self.path.open("a") as f:
            f.write(json.dumps(rec) + "\n")

    def read(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        return [json.loads(l) for l in self.path.read_text().splitlines() if l.strip()]


class Progress:
    """tqdm bar over [start, total) steps showing the latest loss and steps/s."""

    def __init__(self, start: int, total: int, desc: str = "train", enable: bool = True):
        from tqdm.auto import tqdm
        self.bar = tqdm(total=total, initial=start, desc=desc, disable=not enable,
                        dynamic_ncols=True)
        self._t = time.perf_counter()
        self._n = 0
        self.steps_per_s = float("nan")

    def update(self, n: int = 1, **postfix: float) -> None:
        self._n += n
        now = time.perf_counter()
        if now - self._t > 0.5:
            self.steps_per_s = self._n / (now - self._t)
            self._t, self._n = now, 0
        self.bar.set_postfix({k: f"{float(v):.4g}" for k, v in postfix.items()}
                             | {"steps/s": f"{self.steps_per_s:.3g}"}, refresh=False)
        self.bar.update(n)

    def close(self) -> None:
        self.bar.close()
