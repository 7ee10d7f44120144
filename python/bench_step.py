"""`crosta bench policy --impls crosta-py`: the crosta step called from Python through the
`crosta` module (tools/setup-python-module.sh), timed like bench_policy.rs times the Rust
rows: a cached f32 state per batch, warmed by k+1 steps (one episode start, then k steps),
then the median of repeated steps on the same observation (>= --min-reps, up to --budget
seconds, at most 500 reps). The timed call includes reading the numpy inputs and returning
the numpy actions, i.e. what a Python control loop pays.

    python python/bench_step.py --ckpt FILE --label small --batches 1,64 [--budget 0.6]

Prints one JSON line of rows (arch, config, batch, impl, median_ms) on stdout.
"""

import argparse
import json
import sys
import time

import numpy as np

import crosta


def median_ms(fn, budget, min_reps, max_reps=500):
    ts = []
    start = time.perf_counter()
    while len(ts) < min_reps or (time.perf_counter() - start < budget and len(ts) < max_reps):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    ts.sort()
    return ts[len(ts) // 2]


def observation(spec, b, rng, start):
    o = {
        "proprio": rng.standard_normal((b, spec["proprio_dim"]), dtype=np.float32),
        "episode_start": np.full(b, start),
    }
    if spec["extero_dim"] > 0:
        o["extero"] = rng.standard_normal((b, spec["extero_dim"]), dtype=np.float32)
    if spec["cameras"]:
        o["rgb"] = [rng.integers(0, 256, (b, c["height"], c["width"], 3), dtype=np.uint8)
                    for c in spec["cameras"]]
    return o


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--label", required=True)
    ap.add_argument("--batches", required=True)
    ap.add_argument("--budget", type=float, default=0.6)
    ap.add_argument("--min-reps", type=int, default=5)
    args = ap.parse_args()
    policy = crosta.Policy.load(args.ckpt)
    spec, cfg = policy.spec, policy.config
    rng = np.random.default_rng(0)
    rows = []
    for b in [int(x) for x in args.batches.split(",")]:
        first, nxt = observation(spec, b, rng, True), observation(spec, b, rng, False)
        state = policy.new_state(b)
        policy.step(state, first)
        for _ in range(cfg["history"]):
            policy.step(state, nxt)
        ms = median_ms(lambda: policy.step(state, nxt), args.budget, args.min_reps)
        rows.append({"arch": cfg["arch"], "config": args.label, "batch": b,
                     "impl": "crosta-py", "median_ms": ms})
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    print(json.dumps(rows), flush=True)


if __name__ == "__main__":
    main()
