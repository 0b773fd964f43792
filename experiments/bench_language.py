"""Sentence-encoder throughput: sentences/s at batch 1 and 64 (compile timed apart).

    python -m experiments.bench_language [--batches 1 64] [--length 16] [--repeats 20]
        [--precision highest]

Prints one JSON line per batch size with the device kind.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 64])
    p.add_argument("--length", type=int, default=16, help="padded token length bucket")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--precision", default="highest", choices=["highest", "high", "default"])
    args = p.parse_args(argv)

    from mfjax.language import MiniLMEncoder, all_phrasings, TASK_IDS
    enc = MiniLMEncoder(length_buckets=(args.length,), batch_buckets=tuple(args.batches),
                        precision=args.precision)
    texts = [s for t in TASK_IDS for s in all_phrasings(t, "seen")]
    device = jax.devices()[0]
    for b in args.batches:
        batch = (texts * (b // len(texts) + 1))[:b]
        t0 = time.perf_counter()
        enc.encode(batch)  # compile + first run
        compile_s = time.perf_counter() - t0
        # Network only: pre-tokenised, padded arrays, as encode() builds them.
        ids = np.zeros((b, args.length), np.int32)
        mask = np.zeros((b, args.length), np.int32)
        for i, tok in enumerate(enc.tokenize(batch)):
            ids[i, :len(tok)] = tok
            mask[i, :len(tok)] = 1
        ids_d, mask_d = jax.device_put(ids), jax.device_put(mask)
        enc._forward(enc.params, ids_d, mask_d).block_until_ready()
        t0 = time.perf_counter()
        for _ in range(args.repeats):
            out = enc._forward(enc.params, ids_d, mask_d)
        out.block_until_ready()
        net_s = (time.perf_counter() - t0) / args.repeats
        t0 = time.perf_counter()
        for _ in range(args.repeats):
            enc.encode(batch)
        end_s = (time.perf_counter() - t0) / args.repeats
        print(json.dumps({
            "bench": "minilm_encode", "device": device.device_kind,
            "platform": device.platform, "jax": jax.__version__, "batch": b,
            "length": args.length, "precision": args.precision,
            "compile_s": round(compile_s, 3),
            "network_sentences_per_s": round(b / net_s, 1),
            "end_to_end_sentences_per_s": round(b / end_s, 1),
            "traces": enc.trace_count}), flush=True)


if __name__ == "__main__":
    main()
