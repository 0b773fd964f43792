"""A tiny contact CVAE learns grasps and directions on SYNTHETIC fold segments (CPU).

Held-out garments (another seed), the closed loop's re-plan starts (frames 0 and 10),
P' = 10 frames ahead, the full ensemble + selection. The bar here is what 200 CPU steps
on 384-point clouds reliably reach (point spacing ~2.8 cm, so a 3 cm hit means the grasp
point itself or its neighbour): far above the "w/o MF" ablation (~2 % hits) and an
untrained model (random directions, median cosine ~0). Measured here: hit 0.48, median
cosine 0.86. The issue's 90 % criterion is checked on longer runs by
`python -m experiments.train_contact --synthetic ...` (eval.json).
"""

import jax
import numpy as np
import pytest

from mfjax.control import contact as ct
from mfjax.dataset import synthetic_records
from mfjax.models import contact_cvae as cc
from mfjax.training import contact as tr

N = 384


@pytest.mark.slow
def test_tiny_model_learns_synthetic_contacts(tmp_path):
    train = tr.records_from_list(synthetic_records(32, seed=0, num_points=N))
    test = tr.records_from_list(synthetic_records(16, seed=1, num_points=N))
    cfg = cc.tiny_config(N)
    tc = tr.ContactTrainConfig(steps=200, batch_size=8, lr=3e-3, warmup_steps=20,
                               log_every=50, save_every=10_000)
    state = tr.train(None, tmp_path, cfg, tc, records=train, progress=False)
    sel = ct.SelectionConfig(nms_min_neighbors=2)
    res = tr.evaluate(state.params, cfg, records=test, num_samples=32, selection=sel,
                      batch_size=8)
    abl = tr.evaluate(None, cfg, records=test, num_samples=32, selection=sel, batch_size=8,
                      ablation=True)
    m, a = res["overall"], abl["overall"]
    print("model", m, "\nw/o MF", a)
    assert m["grippers"] == 2 * int(test["active"].sum()) and m["segments"] == 32
    assert m["hit_rate"] >= 0.3, m
    assert m["hit_rate"] >= a["hit_rate"] + 0.25, (m, a)
    assert m["median_cos"] >= 0.75, m
    # Each start alone, and their segments add up.
    assert set(res["by_start"]) == {"0", "10"}
    assert sum(v["segments"] for v in res["by_start"].values()) == m["segments"]
    # max_records: evenly spaced over the split, not its first records.
    sub = tr.evaluate(state.params, cfg, records=test, num_samples=32, selection=sel,
                      batch_size=8, max_records=4)
    want = np.linspace(0, 15, 4).round().astype(int)
    assert sub["num_records"] == 4 and sub["overall"]["segments"] == 8
    assert set(sub["by_task"]) == {str(t) for t in test["task_id"][want]}
