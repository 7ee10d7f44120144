"""PyTorch side of `crosta bench attention`: einsum STA and SDPA cross-attention timings.

Prints one JSON object per line (same record format as the Rust rows, "impl": "torch").
Shapes: H heads, dk = ds = dv = d / H, M decoder tokens, N state tokens, window k + 1.
  sta-einsum step : current step's output from the window's Q/K/s/V (paper form, einsum).
  sta-einsum train: the whole sequence (T steps, windowed), forward + backward, one
                    vectorized einsum pass per lag j = 0..min(k, T-1).
  xattn-sdpa step : scaled_dot_product_attention of the M queries over the window's (k+1)*N keys.
  xattn-sdpa train: SDPA over the sequence with a windowed causal block mask, forward + backward.
"""

import argparse
import json
import os
import statistics
import sys
import time

try:
    import torch
    import torch.nn.functional as F
except Exception as exc:  # noqa: BLE001
    print(f"torch not importable: {exc}", file=sys.stderr)
    sys.exit(3)


def timeit(fn, budget_s, max_reps=200, min_reps=3):
    fn()  # warm-up
    times = []
    start = time.perf_counter()
    while len(times) < min_reps or (time.perf_counter() - start < budget_s and len(times) < max_reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6


def sta_window_step(Q, K, s, E, V_t, scale):
    # Q [B,H,W,M,dk], K [B,H,W,N,dk], s [B,H,W,N,ds] (oldest first), E [H,W,N,ds] by lag.
    W = Q.shape[2]
    A = torch.einsum("bhwmd,bhwnd->bhwmn", Q, K)
    S = s + E.flip(1)[None, :, -W:]  # window position w has lag W-1-w
    S_t = s[:, :, -1] + E[None, :, 0]
    SS = S @ S_t.transpose(-1, -2).unsqueeze(2)  # [B,H,W,N,N]
    score = torch.einsum("bhwmn,bhwnp->bhmp", A, SS) * scale
    return torch.softmax(score, dim=-1) @ V_t


def sta_sequence(Q, K, s, E, V, k, scale):
    # Q [B,H,T,M,dk]...; score_t = sum_j A_{t-j} (S^{(j)}_{t-j} S_t^T), S^{(j)} = s + E_j.
    T = Q.shape[2]
    A = torch.einsum("bhtmd,bhtnd->bhtmn", Q, K)
    S_t = s + E[None, :, 0:1]
    score = None
    for j in range(0, min(k, T - 1) + 1):
        Sj = s[:, :, : T - j] + E[None, :, j : j + 1]
        SS = Sj @ S_t[:, :, j:].transpose(-1, -2)  # [B,H,T-j,N,N]
        c = A[:, :, : T - j] @ SS
        if j > 0:
            c = F.pad(c, (0, 0, 0, 0, j, 0))  # step t gets the lag-j term from step t-j
        score = c if score is None else score + c
    return torch.softmax(score * scale, dim=-1) @ V


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--step-cases", default="1:15", help="B:k pairs, comma-separated")
    ap.add_argument("--train-cases", default="1:15", help="B:k pairs, comma-separated")
    ap.add_argument("--t-cap", type=int, default=64)
    ap.add_argument("--budget", type=float, default=0.3)
    ap.add_argument("--min-reps", type=int, default=3)
    ap.add_argument("--d", type=int, default=512)
    ap.add_argument("--heads", type=int, default=8)
    ap.add_argument("--m", type=int, default=8)
    ap.add_argument("--n", type=int, default=16)
    a = ap.parse_args()
    # 2 threads as specified; CROSTA_TORCH_THREADS overrides (2-thread OpenMP collapses on a loaded box).
    torch.set_num_threads(int(os.environ.get("CROSTA_TORCH_THREADS", "2")))
    torch.manual_seed(0)
    H, M, N = a.heads, a.m, a.n
    dh = a.d // H

    def cases(text):
        return [tuple(int(v) for v in c.split(":")) for c in text.split(",") if c]

    def emit(kernel, mode, B, k, us, t=None):
        row = {"kernel": kernel, "mode": mode, "batch": B, "k": k, "m": M, "n": N, "d": a.d,
               "heads": H, "median_us": us, "impl": "torch"}
        if t is not None:
            row["t"] = t
        print(json.dumps(row), flush=True)

    with torch.no_grad():
        for B, k in cases(a.step_cases):
            W = k + 1
            Q = torch.randn(B, H, W, M, dh)
            K = torch.randn(B, H, W, N, dh)
            s = torch.randn(B, H, W, N, dh)
            E = torch.randn(H, W, N, dh)
            V = torch.randn(B, H, N, dh)
            sc = 1.0 / (dh * dh * max(k, 1)) ** 0.5
            emit("sta-einsum", "step", B, k,
                 timeit(lambda: sta_window_step(Q, K, s, E, V, sc), a.budget, min_reps=a.min_reps))
            q = torch.randn(B, H, M, dh)
            kx = K.reshape(B, H, W * N, dh)
            vx = torch.randn(B, H, W * N, dh)
            emit("xattn-sdpa", "step", B, k,
                 timeit(lambda: F.scaled_dot_product_attention(q, kx, vx), a.budget, min_reps=a.min_reps))

    for B, k in cases(a.train_cases):
        T = min(k + 1, a.t_cap)
        Q = torch.randn(B, H, T, M, dh, requires_grad=True)
        K = torch.randn(B, H, T, N, dh, requires_grad=True)
        s = torch.randn(B, H, T, N, dh, requires_grad=True)
        E = torch.randn(H, k + 1, N, dh, requires_grad=True)
        V = torch.randn(B, H, T, N, dh, requires_grad=True)
        w = torch.randn(B, H, T, M, dh)
        sc = 1.0 / (dh * dh * max(k, 1)) ** 0.5

        def sta_train():
            out = sta_sequence(Q, K, s, E, V, k, sc)
            (out * w).sum().backward()

        emit("sta-einsum", "train", B, k, timeit(sta_train, a.budget, max_reps=50, min_reps=a.min_reps), T)
        # Windowed causal block mask: query step t sees key steps max(0,t-k)..t.
        tq = torch.arange(T).repeat_interleave(M)
        tk = torch.arange(T).repeat_interleave(N)
        mask = (tk[None, :] <= tq[:, None]) & (tk[None, :] >= tq[:, None] - k)
        qf = torch.randn(B, H, T * M, dh, requires_grad=True)
        kf = torch.randn(B, H, T * N, dh, requires_grad=True)
        vf = torch.randn(B, H, T * N, dh, requires_grad=True)
        wf = torch.randn(B, H, T * M, dh)

        def x_train():
            out = F.scaled_dot_product_attention(qf, kf, vf, attn_mask=mask)
            (out * wf).sum().backward()

        emit("xattn-sdpa", "train", B, k, timeit(x_train, a.budget, max_reps=50, min_reps=a.min_reps), T)


if __name__ == "__main__":
    main()
