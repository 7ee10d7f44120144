"""PyTorch side of `crosta bench matmul`: times the same f32 GEMMs and prints a JSON array.

Rows: {"m","k","n","impl":"torch","threads","variant":"plain|wt","gflops"}; `wt` is x @ w.T
with w stored [out, in] (nn.Linear layout), `plain` is x @ w with w stored [in, out].
"""
import argparse
import json
import time

import torch

SHAPES = [(8, 512, 2048), (16, 512, 512), (256, 512, 2048), (512, 512, 512)]


def time_per_call(f, budget):
    """Median seconds per call from ~10 ms batches run for about `budget` after warm-up."""
    t0 = time.perf_counter()
    calls = 0
    while time.perf_counter() - t0 < budget / 10 or calls < 3:
        f()
        calls += 1
    per = (time.perf_counter() - t0) / calls
    batch = max(1, int(0.01 / per + 0.999))
    samples = []
    t1 = time.perf_counter()
    while time.perf_counter() - t1 < budget or len(samples) < 5:
        s = time.perf_counter()
        for _ in range(batch):
            f()
        samples.append((time.perf_counter() - s) / batch)
    samples.sort()
    return samples[len(samples) // 2]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--shapes", default="", help="m,k,n;m,k,n (default: the policy shapes)")
    a = ap.parse_args()
    shapes = SHAPES
    if a.shapes:
        shapes = [tuple(int(v) for v in s.split(",")) for s in a.shapes.split(";")]
    budget = 0.15 if a.quick else 0.6
    rows = []
    torch.manual_seed(0)
    with torch.inference_mode():
        for t in [int(v) for v in a.threads.split(",")]:
            torch.set_num_threads(t)
            for m, k, n in shapes:
                x = torch.randn(m, k)
                w_kn = torch.randn(k, n)
                w_nk = torch.randn(n, k)
                out = torch.empty(m, n)
                for variant, f in (
                    ("plain", lambda: torch.matmul(x, w_kn, out=out)),
                    ("wt", lambda: torch.matmul(x, w_nk.T, out=out)),
                ):
                    secs = time_per_call(f, budget)
                    rows.append({"m": m, "k": k, "n": n, "impl": "torch", "threads": t,
                                 "variant": variant, "gflops": 2.0 * m * k * n / secs / 1e9})
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
