#!/usr/bin/env python3
"""Trains the PyTorch twin of a crosta policy on a crosta dataset directory, on one process or
many (torchrun + DistributedDataParallel: gloo on CPU, nccl on GPU), and writes a crosta policy
checkpoint that ``crosta eval`` and ``load_policy`` read (docs/data-format.md §4).

    torchrun --nproc_per_node N tools/torch_train.py --data DIR --arch sta --config small \\
        --steps 10000 --out policy.safetensors
    python tools/torch_train.py ...            # one process, no process group

It is ``crosta train`` (models/src/train/) in PyTorch, draw for draw: the same start-offset
windows visited in the same seeded per-epoch order, the same temporal masks (sta by default),
the loss over clean, non-padding steps in normalized action units (statistics of the dataset,
stored in the checkpoint), AdamW with PyTorch's betas/eps, linear warmup and optional cosine
decay, gradient clipping by global norm. Given crosta's initial weights (``--init``) its loss
curve equals ``crosta train``'s up to float rounding (tools/tests/torch_train.rs).

Data parallelism: every rank draws the whole global batch of step s (samples s*B .. s*B+B),
counts its supervised rows R, and trains on its contiguous share of the windows with the loss
``sum of squared errors / (A * R) * world_size``; DDP's gradient average is then exactly the
gradient of the global batch's mean loss, whatever the number of processes.

Outputs (rank 0): ``--out`` (policy checkpoint, rewritten atomically every --ckpt-every steps
and at the end), ``--out``.state.pt (optimizer state and step, for --resume) and the metrics
log (default ``--out`` with suffix .metrics.jsonl; crosta's metrics.jsonl fields).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import struct
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402
import torch.nn as nn  # noqa: E402

import torch_twin  # noqa: E402
from crosta_data import Dataset, DatasetError, WindowSampler  # noqa: E402

# models/src/config.rs: ModelConfig::paper / ModelConfig::small, fields in serialization order.
CONFIG_FIELDS = ["d_model", "n_layers", "n_heads", "history", "ffn_mult", "n_extero_tokens",
                 "cnn_channels", "rnn_hidden", "tcn_kernel", "temporal_layers"]
PAPER = dict(d_model=512, n_layers=4, n_heads=8, history=15, ffn_mult=4, n_extero_tokens=15,
             cnn_channels=64, rnn_hidden=512, tcn_kernel=2, temporal_layers=4)
SMALL = dict(PAPER, d_model=128, n_layers=2, n_heads=4, n_extero_tokens=3, cnn_channels=32, rnn_hidden=128)
PRESETS = {"paper": PAPER, "small": SMALL}
# Settings a resumed run must share with the run it continues (everything but the length).
RESUME_KEYS = ["arch", "config", "batch", "lr", "weight_decay", "clip", "warmup", "cosine", "min_lr",
               "seed", "temporal_mask", "mask_prob", "window_len", "normalize"]
EMBEDDINGS = ("state_emb", "mask_token", "joint_emb", "lag_emb")


class UsageError(ValueError):
    """A bad flag or file; the message is one line naming it."""


def f32(x):
    """``x`` rounded to the nearest f32 (crosta keeps lr, weight decay, clip as f32)."""
    return struct.unpack("f", struct.pack("f", x))[0]


def model_config(arch, name):
    """A preset name or a TOML file of overrides (key ``preset``, default ``paper``) -> config
    dict in crosta's JSON field order (``ModelConfig::from_preset_or_file``)."""
    if name in PRESETS:
        cfg = dict(PRESETS[name])
    else:
        import tomllib

        try:
            with open(name, "rb") as f:
                over = tomllib.load(f)
        except OSError as e:
            raise UsageError(f"--config {name}: not a preset name (paper, small) and not a readable file ({e.strerror})") from None
        except tomllib.TOMLDecodeError as e:
            raise UsageError(f"--config {name}: {e}") from None
        preset = over.pop("preset", "paper")
        if preset not in PRESETS:
            raise UsageError(f"--config {name}: unknown preset '{preset}', expected 'paper' or 'small'")
        cfg = dict(PRESETS[preset])
        for k, v in over.items():
            if k not in cfg:
                raise UsageError(f"--config {name}: unknown field '{k}', expected one of preset, {', '.join(CONFIG_FIELDS)}")
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise UsageError(f"--config {name}: field '{k}' must be a non-negative integer, found {v!r}")
            cfg[k] = v
        if arch == "nohist" and over.get("history", 0) != 0:
            raise UsageError(f"--config {name}: nohist requires history 0, found {over['history']}")
    if arch == "nohist":
        cfg["history"] = 0
    for k in CONFIG_FIELDS:
        if k != "history" and cfg[k] < 1:
            raise UsageError(f"--config {name}: field '{k}' must be >= 1, found {cfg[k]}")
    if cfg["d_model"] % cfg["n_heads"]:
        raise UsageError(f"--config {name}: d_model {cfg['d_model']} is not divisible by n_heads {cfg['n_heads']}")
    return {"arch": arch, **{k: cfg[k] for k in CONFIG_FIELDS}}


def init_like_crosta(model, seed):
    """crosta's initial distributions (models/src/nn.rs) drawn by torch: Linear / Conv / LSTM
    PyTorch defaults (U(±1/sqrt(fan_in)), as crosta), norms 1 (bias 0), embeddings N(0, 1)."""
    torch.manual_seed(seed)
    for mod in model.modules():
        if isinstance(mod, (nn.Linear, nn.Conv1d, nn.Conv2d, nn.LSTM, nn.LayerNorm, nn.RMSNorm)):
            mod.reset_parameters()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.rsplit(".", 1)[-1] in EMBEDDINGS:
                p.normal_(0.0, 1.0)


def incompatibilities(a, b):
    """``EnvSpec::incompatibilities``: the fields that differ (task, control mode, dims, cameras)."""
    keys = ["task", "control_mode", "proprio_dim", "extero_dim", "action_dim", "cameras"]
    return [f"{k}: {a.get(k)!r} vs {b.get(k)!r}" for k in keys if a.get(k) != b.get(k)]


def lr_at(a, step):
    """``TrainConfig::lr_at``: linear warmup to lr, then constant or cosine to min_lr at --steps."""
    base, low = f32(a.lr), f32(a.min_lr)
    if step < a.warmup:
        return f32(base * (step + 1) / a.warmup)
    if not a.cosine:
        return base
    if step >= a.steps or a.steps <= a.warmup:
        return base if step < a.steps else low
    p = (step - a.warmup) / (a.steps - a.warmup)
    return f32(low + (base - low) * 0.5 * (1.0 + math.cos(math.pi * p)))


class SequenceForward(nn.Module):
    """``forward`` = the policy's ``forward_sequence`` (raw units), so DDP can wrap it."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy

    def forward(self, proprio, extero, rgb, present):
        return self.policy.forward_sequence(proprio, extero, rgb, present)


def inner(model):
    return model.inner if isinstance(model, torch_twin.Normalized) else model


def save_atomic(path, write):
    """Calls ``write(tmp)`` for a temporary file next to ``path``, then renames it over ``path``."""
    tmp = f"{path}.tmp-{os.getpid()}-0"
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save_policy(path, model, stats, cfg, spec_json, meta):
    """A crosta policy checkpoint (checkpoint.rs ``save_policy``): parameters under their
    state_dict names, ``normalizer.*`` statistics, format / config / env_spec metadata."""
    from safetensors.torch import save_file

    tensors = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in inner(model).state_dict().items()}
    for name, t in tensors.items():
        if not bool(torch.isfinite(t).all()):
            raise RuntimeError(f"{path} not written: tensor '{name}' holds a non-finite value")
    for k, t in stats.items():
        tensors[torch_twin.NORMALIZER_PREFIX + k] = t.detach().to("cpu", torch.float32).contiguous()
    metadata = dict(meta)
    metadata.update(format="crosta-policy", format_version="1", config=json.dumps(cfg, separators=(",", ":")), env_spec=spec_json)
    save_atomic(path, lambda tmp: save_file(tensors, tmp, metadata=metadata))


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="dataset directory (holding manifest.json)")
    ap.add_argument("--arch", default="sta", choices=sorted(torch_twin.ARCHS))
    ap.add_argument("--config", default="small", help="small, paper or a TOML file of overrides")
    ap.add_argument("--out", required=True, help="policy checkpoint to write (.safetensors)")
    ap.add_argument("--init", default="", help="start from this crosta checkpoint's weights, config (--config is then ignored) and normalizer, if any")
    ap.add_argument("--resume", action="store_true", help="continue the run of --out from --out.state.pt")
    ap.add_argument("--steps", type=int, default=10_000, help="total optimizer steps (sets the cosine schedule)")
    ap.add_argument("--stop-at", type=int, default=0, help="stop (checkpointed, resumable) after this many steps")
    ap.add_argument("--batch", type=int, default=16, help="windows per global batch (all ranks together)")
    ap.add_argument("--lr", type=float, default=8e-5)
    ap.add_argument("--weight-decay", type=float, default=0.01)
    ap.add_argument("--clip", type=float, default=1.0, help="max global gradient norm (0: off)")
    ap.add_argument("--warmup", type=int, default=0, help="linear warmup steps")
    ap.add_argument("--cosine", action="store_true", help="cosine decay to --min-lr over the run")
    ap.add_argument("--min-lr", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=0, help="seed of the init, window order and masks")
    mask = ap.add_mutually_exclusive_group()
    mask.add_argument("--temporal-mask", dest="temporal_mask", action="store_const", const=True, default=None)
    mask.add_argument("--no-temporal-mask", dest="temporal_mask", action="store_const", const=False)
    ap.add_argument("--mask-prob", type=float, default=1.0)
    ap.add_argument("--window-len", type=int, default=16)
    ap.add_argument("--no-normalize", dest="normalize", action="store_false")
    ap.add_argument("--ckpt-every", type=int, default=500)
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--log", default="", help="metrics JSONL (default: --out with suffix .metrics.jsonl)")
    ap.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    ap.add_argument("--threads", type=int, default=0, help="torch threads per process (0: torch's default, OMP_NUM_THREADS)")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    for name in ("steps", "batch", "window_len", "ckpt_every", "log_every"):
        if getattr(a, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')}: expected >= 1, found {getattr(a, name)}")
    for name in ("warmup", "threads", "seed", "stop_at"):
        if getattr(a, name) < 0:
            raise UsageError(f"--{name.replace('_', '-')}: expected >= 0, found {getattr(a, name)}")
    if not (math.isfinite(a.lr) and a.lr > 0):
        raise UsageError(f"--lr: expected a finite number > 0, found {a.lr}")
    for name in ("weight_decay", "clip", "min_lr"):
        v = getattr(a, name)
        if not (math.isfinite(v) and v >= 0):
            raise UsageError(f"--{name.replace('_', '-')}: expected a finite number >= 0, found {v}")
    if not (0.0 <= a.mask_prob <= 1.0):
        raise UsageError(f"--mask-prob: expected a value in [0, 1], found {a.mask_prob}")
    if a.resume and a.init:
        raise UsageError("--resume continues from --out; leave out --init")
    a.log = a.log or os.path.splitext(a.out)[0] + ".metrics.jsonl"
    return a


def setup_distributed(a):
    """(rank, world, device): a process group when launched by torchrun (WORLD_SIZE set)."""
    if a.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA device is available")
    use_cuda = a.device == "cuda" or (a.device == "auto" and torch.cuda.is_available())
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    device = torch.device(f"cuda:{local}" if use_cuda else "cpu")
    if use_cuda:
        torch.cuda.set_device(device)
    if "WORLD_SIZE" in os.environ:
        dist.init_process_group("nccl" if use_cuda else "gloo")
    return rank, world, device


def build_model(a, ds, world):
    """(model, stats, cfg, step, optimizer state or None) for a fresh, --init or --resume run."""
    state = None
    if a.resume:
        spath = a.out + ".state.pt"
        if not (os.path.exists(a.out) and os.path.exists(spath)):
            raise UsageError(f"--resume: {a.out} and {spath} must both exist (start a new run instead)")
        state = torch.load(spath, map_location="cpu", weights_only=True)
        now = run_settings(a, world)
        diff = [k for k in RESUME_KEYS if state["settings"].get(k) != now.get(k)]
        if diff:
            raise UsageError(f"--resume: {spath} was trained with other settings ({', '.join(diff)}); use the same flags (only --steps may change)")
        src = a.out
    else:
        if os.path.exists(a.out):
            raise UsageError(f"--out {a.out} exists; choose another file or --resume it")
        src = a.init
    if src:
        try:
            model = torch_twin.load(src).train()
        except (OSError, ValueError, KeyError, RuntimeError) as e:
            raise UsageError(f"--init {src}: {str(e).splitlines()[0]}") from None
        diff = incompatibilities(ds.spec, model.spec)
        if diff:
            raise UsageError(f"{src}: its env spec does not fit dataset {a.data} ({'; '.join(diff)})")
        cfg = dict(model.cfg)
        if cfg["arch"] != a.arch:
            raise UsageError(f"{src}: arch is {cfg['arch']}, --arch says {a.arch}")
    else:
        cfg = model_config(a.arch, a.config)
        model = torch_twin.build(cfg, ds.spec)
        init_like_crosta(model, a.seed)
    if isinstance(model, torch_twin.Normalized):
        stats = {k.replace("_", "."): getattr(model, k) for k in ("proprio_mean", "proprio_std", "action_mean", "action_std")}
        if ds.spec["extero_dim"] > 0:
            stats.update({"extero.mean": model.extero_mean, "extero.std": model.extero_std})
    elif a.normalize and not a.resume:
        stats = ds.normalizer()
        model = torch_twin.Normalized(model, stats)
    else:
        stats = {}
    return model, stats, cfg, (state["step"] if state else 0), state


def run_settings(a, world):
    """The settings a resume must keep (the process count may change: rounding only)."""
    return {k: getattr(a, k) for k in RESUME_KEYS}


def train(a):
    rank, world, device = setup_distributed(a)
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.batch < world:
        raise UsageError(f"--batch {a.batch}: fewer windows than the {world} processes")
    ds = Dataset(a.data)
    model, stats, cfg, start, state = build_model(a, ds, world)
    if start > a.steps:
        raise UsageError(f"--steps {a.steps}: below the {start} steps already done")
    masking = a.temporal_mask if a.temporal_mask is not None else a.arch == "sta"
    mask = (a.seed, a.mask_prob) if masking else None
    sampler = WindowSampler(ds.lens(), a.window_len, a.seed)
    model.to(device)
    fwd = SequenceForward(model)
    if world > 1 or dist.is_initialized():
        # mask_token takes part only in a batch with a masked step: unless every window is
        # masked, DDP must look for unused parameters (an extra pass over the graph).
        has_masked_input = ds.spec["extero_dim"] > 0 or bool(ds.spec["cameras"])
        always_masked = mask is not None and a.mask_prob >= 1.0 and a.window_len >= 4 and has_masked_input
        fwd = nn.parallel.DistributedDataParallel(
            fwd, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=not always_masked
        )
    params = list(model.parameters())
    opt = torch.optim.AdamW(params, lr=f32(a.lr), weight_decay=f32(a.weight_decay), betas=(0.9, 0.999), eps=1e-8)
    if state:
        opt.load_state_dict(state["optimizer"])
    elapsed0 = state["elapsed_s"] if state else 0.0
    if rank == 0:
        keep_log_until(a.log, start)
    # This rank's contiguous share of the B windows (TrainBatch::split order).
    q, r = divmod(a.batch, world)
    lo = rank * q + min(rank, r)
    hi = lo + q + (1 if rank < r else 0)
    act_dim = ds.spec["action_dim"]
    log_sum, log_n, t0 = 0.0, 0, time.perf_counter()
    meta = {"trained_by": "tools/torch_train.py", "world_size": str(world), "train.settings": json.dumps(run_settings(a, world))}

    def checkpoint(step):
        if rank == 0:
            save_policy(a.out, model, stats, cfg, ds.spec_json, dict(meta, step=str(step)))
            st = {"step": step, "optimizer": opt.state_dict(), "settings": run_settings(a, world),
                  "elapsed_s": elapsed0 + time.perf_counter() - t0}
            save_atomic(a.out + ".state.pt", lambda tmp: torch.save(st, tmp))
        if dist.is_initialized():
            dist.barrier()

    end = min(a.stop_at, a.steps) if a.stop_at else a.steps
    for s in range(start, end):
        samples = sampler.batch(s, a.batch)
        total = ds.supervised_rows(samples)
        lr = lr_at(a, s)
        opt.zero_grad(set_to_none=True)
        loss, grad_norm = 0.0, 0.0
        if total > 0:  # crosta skips a batch without supervised rows (no update)
            b = ds.assemble(samples[lo:hi], a.window_len, mask)
            to = lambda x: None if x is None else x.to(device)  # noqa: E731
            pred = fwd(to(b["proprio"]), to(b["extero"]), [to(x) for x in b["rgb"]], to(b["present"]))
            tgt = to(b["targets"])
            if isinstance(model, torch_twin.Normalized):  # the loss is in normalized action units
                pred, tgt = model.normalize_action(pred), model.normalize_action(tgt)
            sq = ((pred - tgt) ** 2 * to(b["row_mask"]).unsqueeze(-1)).sum()
            local = sq / (act_dim * total)  # crosta's mse_masked over the global batch
            (local * world).backward()  # DDP averages over ranks: the global batch's gradient
            lsum = local.detach().double().reshape(1)
            if dist.is_initialized():
                dist.all_reduce(lsum)
            loss = float(lsum)
            max_norm = f32(a.clip) if a.clip > 0 else float("inf")
            grad_norm = float(torch.nn.utils.clip_grad_norm_(params, max_norm))
            if not (math.isfinite(loss) and math.isfinite(grad_norm)):
                raise RuntimeError(f"step {s + 1}: non-finite loss {loss} or gradient norm {grad_norm}; parameters not updated")
            for g in opt.param_groups:
                g["lr"] = lr
            opt.step()
        step = s + 1
        log_sum, log_n = log_sum + loss, log_n + 1
        if rank == 0 and (step % a.log_every == 0 or step == end):
            rec = {"step": step, "loss": log_sum / log_n, "lr": lr, "grad_norm": grad_norm,
                   "elapsed_s": elapsed0 + time.perf_counter() - t0}
            with open(a.log, "a", encoding="utf-8") as f:
                f.write(json.dumps(rec) + "\n")
            if not a.quiet:
                print(f"step {step}/{a.steps} loss {rec['loss']:.5f} lr {lr:.3g} grad_norm {grad_norm:.3f}", file=sys.stderr, flush=True)
            log_sum, log_n = 0.0, 0
        if step % a.ckpt_every == 0 or step == end:
            checkpoint(step)
    if start >= end:
        checkpoint(start)
    if dist.is_initialized():
        dist.destroy_process_group()


def keep_log_until(path, step):
    """Cuts the metrics log back to lines with step <= ``step`` (a fresh run: removes it)."""
    lines = []
    if step > 0 and os.path.exists(path):
        with open(path, encoding="utf-8") as f:
            lines = [ln for ln in f if ln.strip() and json.loads(ln)["step"] <= step]
    def write(tmp):
        with open(tmp, "w", encoding="utf-8") as f:
            f.writelines(lines)

    save_atomic(path, write)


def main(argv=None):
    rank = int(os.environ.get("RANK", "0"))
    try:
        train(parse_args(argv))
    except (UsageError, DatasetError, RuntimeError) as e:
        if rank == 0:
            print(f"torch_train.py: error: {str(e).splitlines()[0]}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
