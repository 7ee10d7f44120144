#!/usr/bin/env python3
"""PyTorch twin of the crosta policies (sta, xattn, nohist, sa, tcn, lstm).

Every module's ``state_dict`` names equal the names in a crosta policy checkpoint (one
safetensors file, metadata ``format=crosta-policy``, ``format_version=1``, ``config`` and
``env_spec`` JSON), so a checkpoint trained in Rust loads here with ``strict=True``. A
checkpoint with ``normalizer.{proprio,extero,action}.{mean,std}`` tensors loads as the model
wrapped in ``Normalized`` (crosta's ``NormalizedPolicy``): raw units in and out.

API::

    model = load("policy.safetensors")           # eval mode, float32
    y = model.forward_sequence(proprio, extero, rgb, extero_present)   # [B,T,A]
    cache = model.new_cache(B)                   # incremental (KV / STA) caches
    a = model.step(cache, proprio_t, extero_t, rgb_t, present_t)       # [B,A]

Semantics (identical to crosta's ``Policy::forward_sequence``): the action at step t depends on
the window W(t) = max(0, t-k)..t. Transformers (sta/xattn/nohist/sa) apply the windowed
attention per layer, so for T > k+1 a sequence is the whole episode with per-layer sliding
windows (= crosta ``StepMode::Cached`` = ``model.step``). tcn/lstm run their temporal core on
each window W(t) separately from a zero state.

CLI (used by the Rust tests and ``crosta bench policy``)::

    torch_twin.py run --ckpt F --inputs IN.safetensors --out OUT.safetensors [--mode seq,cached,window]
    torch_twin.py bench --ckpt F [--ckpt G …] --batches 1,64 [--threads 2] [--budget 0.5]
        [--impls torch-window,torch-cached,ort] [--check CHECK.safetensors]
    torch_twin.py bench-train --ckpt F [--inputs BATCH.safetensors] [--threads 2] [--budget 3]

Inputs tensors: ``proprio`` f32 [B,T,P], ``extero`` f32 [B,T,E] (if E > 0), ``rgb.<cam>`` u8
[B,T,H,W,3], ``extero_present`` u8 [B,T] (optional, default all 1). Output: ``actions`` [B,T,A] (first mode)
and ``actions.<mode>`` per mode.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import deque

import torch
import torch.nn as nn
import torch.nn.functional as F

CNN_GRID = 4
RMS_EPS = 1e-6
LN_EPS = 1e-5


def cnn_layers(h: int, w: int) -> int:
    def steps(s):
        n = 0
        while s > CNN_GRID:
            s = (s + 1) // 2
            n += 1
        return n if s == CNN_GRID else None

    a, b = steps(h), steps(w)
    if a is None or a != b:
        raise ValueError(f"image {h}x{w} cannot be reduced to a 4x4 grid")
    return a


def mlp(inp, hid, out, act):
    return nn.Sequential(nn.Linear(inp, hid), act(), nn.Linear(hid, out))


def heads(x, h):
    """[..., X, d] -> [..., H, X, dh] with d index = h*dh + x (head-major)."""
    *lead, n, d = x.shape
    return x.reshape(*lead, n, h, d // h).transpose(-3, -2)


def merge(x):
    """[..., H, X, dh] -> [..., X, H*dh]."""
    x = x.transpose(-3, -2)
    *lead, n, h, dh = x.shape
    return x.reshape(*lead, n, h * dh)


def window_mask(t, x, k, device=None):
    """Boolean [T*X, T*X]: query step t sees key step tau iff t-k <= tau <= t."""
    s = torch.arange(t, device=device).repeat_interleave(x)
    d = s[:, None] - s[None, :]
    return (d >= 0) & (d <= k)


# --------------------------------------------------------------------------------------------
# Encoder
# --------------------------------------------------------------------------------------------


class CameraEncoder(nn.Module):
    def __init__(self, layers, c, d):
        super().__init__()
        self.convs = nn.ModuleList(
            nn.Conv2d(3 if j == 0 else c, c, 3, stride=2, padding=1) for j in range(layers)
        )
        self.proj = nn.Linear(c if layers > 0 else 3, d)

    def forward(self, img):  # [B,T,H,W,3] u8 -> [B,T,16,d]
        b, t, h, w, _ = img.shape
        x = (img.reshape(b * t, h, w, 3).to(torch.float32) * (1.0 / 255.0)).permute(0, 3, 1, 2)
        for conv in self.convs:
            x = F.gelu(conv(x))
        ch = x.shape[1]
        x = x.permute(0, 2, 3, 1).reshape(b, t, CNN_GRID * CNN_GRID, ch)
        return self.proj(x)


class Encoder(nn.Module):
    def __init__(self, cfg, spec):
        super().__init__()
        d = cfg["d_model"]
        self.d = d
        self.proprio = mlp(spec["proprio_dim"], d, d, nn.GELU)
        self.n_ext = cfg["n_extero_tokens"] if spec["extero_dim"] > 0 else 0
        if spec["extero_dim"] > 0:
            self.extero = mlp(spec["extero_dim"], d, self.n_ext * d, nn.GELU)
        else:
            self.extero = None
        self.cameras = nn.ModuleList(
            CameraEncoder(cnn_layers(c["height"], c["width"]), cfg["cnn_channels"], d)
            for c in spec["cameras"]
        )
        self.n_tokens = 1 + self.n_ext + CNN_GRID * CNN_GRID * len(spec["cameras"])
        self.state_emb = nn.Parameter(torch.zeros(self.n_tokens, d))
        self.mask_token = nn.Parameter(torch.zeros(d))
        self.norm = nn.RMSNorm(d, eps=RMS_EPS)

    def forward(self, proprio, extero, rgb, present):
        b, t, _ = proprio.shape
        parts = [self.proprio(proprio).reshape(b, t, 1, self.d)]
        ext = []
        if self.extero is not None:
            ext.append(self.extero(extero).reshape(b, t, self.n_ext, self.d))
        for cam, img in zip(self.cameras, rgb):
            ext.append(cam(img))
        if ext:
            e = torch.cat(ext, 2) if len(ext) > 1 else ext[0]
            if present is not None and not bool(present.all()):
                e = torch.where(present.reshape(b, t, 1, 1), e, self.mask_token)
            parts.append(e)
        z = torch.cat(parts, 2) if len(parts) > 1 else parts[0]
        return self.norm(z + self.state_emb)


class InputTokens(nn.Module):
    def __init__(self, p, m, d):
        super().__init__()
        self.proj = nn.Linear(p, d)
        self.joint_emb = nn.Parameter(torch.zeros(m, d))

    def forward(self, proprio):  # [B,T,P] -> [B,T,M,d]
        return self.proj(proprio).unsqueeze(2) + self.joint_emb


class SelfAttn(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))

    def seq(self, x, h, k):  # [B,T,X,d]
        b, t, n, d = x.shape
        q = heads(self.q(x).reshape(b, t * n, d), h)
        kk = heads(self.k(x).reshape(b, t * n, d), h)
        v = heads(self.v(x).reshape(b, t * n, d), h)
        a = F.scaled_dot_product_attention(q, kk, v, attn_mask=window_mask(t, n, k, x.device))
        return self.o(merge(a).reshape(b, t, n, d))

    def step(self, x, h, ring, nfill):  # x [B,X,d]; ring (K [B,H,L,X,dh], V, slot)
        kr, vr, slot = ring
        q, kk, v = heads(self.q(x), h), heads(self.k(x), h), heads(self.v(x), h)
        kr[:, :, slot] = kk
        vr[:, :, slot] = v
        b, hh, _, n, dh = kr.shape
        kw = kr[:, :, :nfill].reshape(b, hh, nfill * n, dh)
        vw = vr[:, :, :nfill].reshape(b, hh, nfill * n, dh)
        return self.o(merge(F.scaled_dot_product_attention(q, kw, vw)))


# --------------------------------------------------------------------------------------------
# Decoder policies: sta / nohist / xattn
# --------------------------------------------------------------------------------------------


class Cross(nn.Module):
    def __init__(self, d, k, n, sta):
        super().__init__()
        self.q, self.k, self.v = (nn.Linear(d, d) for _ in range(3))
        self.s = nn.Linear(d, d) if sta else None
        self.o = nn.Linear(d, d)
        self.lag_emb = nn.Parameter(torch.zeros(k + 1, n, d))


class DecBlock(nn.Module):
    def __init__(self, cfg, n, sta):
        super().__init__()
        d = cfg["d_model"]
        self.norm1 = nn.RMSNorm(d, eps=RMS_EPS)
        self.self_attn = SelfAttn(d)
        self.norm2 = nn.RMSNorm(d, eps=RMS_EPS)
        self.cross = Cross(d, cfg["history"], n, sta)
        self.norm3 = nn.RMSNorm(d, eps=RMS_EPS)
        self.ffn = mlp(d, cfg["ffn_mult"] * d, d, nn.GELU)


def sta_seq(q, k, s, e, v, hist):
    """STA, paper eq. 2 (prefix form). q [B,H,T,M,dh], k/s/v [B,H,T,N,dh], e [H,k+1,N,dh]."""
    t = q.shape[2]
    dk, ds = q.shape[-1], s.shape[-1]
    scale = 1.0 / math.sqrt(dk * ds * max(hist, 1))
    a = q @ k.transpose(-1, -2)  # A_tau [B,H,T,M,N]
    c = torch.zeros(*q.shape[:-1], ds, dtype=q.dtype, device=q.device)
    for j in range(min(hist + 1, t)):
        # queries t = j..T-1 take tau = t - j with lag embedding E_j
        c[:, :, j:] += a[:, :, : t - j] @ (s[:, :, : t - j] + e[:, j].unsqueeze(1))
    st = s + e[:, 0].unsqueeze(1)
    p = torch.softmax((c @ st.transpose(-1, -2)) * scale, dim=-1)
    return p @ v


def xattn_seq(q, kz, vz, ke, ve, hist):
    """Windowed cross-attention with lag embedding. q [B,H,T,M,dh], kz/vz [B,H,T,N,dh],
    ke/ve [H,k+1,N,dh] (lag embeddings through W_k / W_v, no bias)."""
    b, h, t, m, dh = q.shape
    n = kz.shape[3]
    lags = min(hist + 1, t)
    scale = 1.0 / math.sqrt(dh)
    sc = torch.full((b, h, t, m, lags, n), float("-inf"), dtype=q.dtype, device=q.device)
    for j in range(lags):
        kj = kz[:, :, : t - j] + ke[:, j].unsqueeze(1)
        sc[:, :, j:, :, j] = (q[:, :, j:] @ kj.transpose(-1, -2)) * scale
    p = torch.softmax(sc.reshape(b, h, t, m, lags * n), -1).reshape(b, h, t, m, lags, n)
    out = torch.zeros_like(q)
    for j in range(lags):
        vj = vz[:, :, : t - j] + ve[:, j].unsqueeze(1)
        out[:, :, j:] += p[:, :, j:, :, j] @ vj
    return out


class DecoderPolicy(nn.Module):
    def __init__(self, cfg, spec):
        super().__init__()
        self.cfg, self.spec = cfg, spec
        d = cfg["d_model"]
        self.sta = cfg["arch"] != "xattn"
        self.encoder = Encoder(cfg, spec)
        n = self.encoder.n_tokens
        self.input = InputTokens(spec["proprio_dim"], spec["action_dim"], d)
        self.blocks = nn.ModuleList(DecBlock(cfg, n, self.sta) for _ in range(cfg["n_layers"]))
        self.norm = nn.RMSNorm(d, eps=RMS_EPS)
        self.head = mlp(d, d, 1, nn.GELU)

    def _lag(self, blk):
        """Lag embeddings over heads: STA e [H,k+1,N,dh]; xattn (ke, ve) [H,k+1,N,dh]."""
        h = self.cfg["n_heads"]
        cr = blk.cross
        if self.sta:
            return heads(cr.lag_emb, h).transpose(0, 1).contiguous()
        ke = heads(cr.lag_emb @ cr.k.weight.T, h).transpose(0, 1).contiguous()
        ve = heads(cr.lag_emb @ cr.v.weight.T, h).transpose(0, 1).contiguous()
        return ke, ve

    def forward_sequence(self, proprio, extero, rgb, present):
        h, k = self.cfg["n_heads"], self.cfg["history"]
        z = self.encoder(proprio, extero, rgb, present)  # [B,T,N,d]
        x = self.input(proprio)  # [B,T,M,d]
        for blk in self.blocks:
            x = x + blk.self_attn.seq(blk.norm1(x), h, k)
            cr = blk.cross
            q = heads(cr.q(blk.norm2(x)), h).transpose(1, 2)  # [B,H,T,M,dh]
            kz = heads(cr.k(z), h).transpose(1, 2)
            vz = heads(cr.v(z), h).transpose(1, 2)
            if self.sta:
                s = heads(cr.s(z), h).transpose(1, 2)
                a = sta_seq(q, kz, s, self._lag(blk), vz, k)
            else:
                ke, ve = self._lag(blk)
                a = xattn_seq(q, kz, vz, ke, ve, k)
            x = x + cr.o(merge(a.transpose(1, 2)))
            x = x + blk.ffn(blk.norm3(x))
        return self.head(self.norm(x)).squeeze(-1)

    def new_cache(self, b):
        cfg = self.cfg
        h, dh, L = cfg["n_heads"], cfg["d_model"] // cfg["n_heads"], cfg["history"] + 1
        m, n = self.spec["action_dim"], self.encoder.n_tokens
        z = lambda *s: torch.zeros(*s)  # noqa: E731
        layers = []
        for blk in self.blocks:
            c = {"k": z(b, h, L, m, dh), "v": z(b, h, L, m, dh)}
            if self.sta:
                c.update(a=z(b, h, L, m, n), s=z(b, h, L, n, dh), e=self._lag(blk))
            else:
                ke, ve = self._lag(blk)
                c.update(kz=z(b, h, L, n, dh), vz=z(b, h, L, n, dh), ke=ke, ve=ve)
            layers.append(c)
        return {"t": 0, "layers": layers}

    def step(self, cache, proprio, extero, rgb, present):
        cfg = self.cfg
        h, k = cfg["n_heads"], cfg["history"]
        L = k + 1
        t = cache["t"]
        slot, nfill = t % L, min(t + 1, L)
        # lag of each filled ring slot: (t - slot) mod L
        lag = torch.tensor([(t - sl) % L for sl in range(nfill)])
        z = self.encoder(*_seq1(proprio, extero, rgb, present))[:, 0]  # [B,N,d]
        x = self.input(proprio.unsqueeze(1))[:, 0]  # [B,M,d]
        for blk, c in zip(self.blocks, cache["layers"]):
            x = x + blk.self_attn.step(blk.norm1(x), h, (c["k"], c["v"], slot), nfill)
            cr = blk.cross
            q = heads(cr.q(blk.norm2(x)), h)  # [B,H,M,dh]
            kz, vz = heads(cr.k(z), h), heads(cr.v(z), h)  # [B,H,N,dh]
            if self.sta:
                s = heads(cr.s(z), h)
                c["a"][:, :, slot] = q @ kz.transpose(-1, -2)
                c["s"][:, :, slot] = s
                e = c["e"]
                sw = c["s"][:, :, :nfill] + e[:, lag]  # [B,H,nfill,N,dh]
                ctx = torch.einsum("bhlmn,bhlnd->bhmd", c["a"][:, :, :nfill], sw)
                st = s + e[:, 0]
                scale = 1.0 / math.sqrt(q.shape[-1] * s.shape[-1] * max(k, 1))
                p = torch.softmax((ctx @ st.transpose(-1, -2)) * scale, -1)
                a = p @ vz
            else:
                c["kz"][:, :, slot] = kz
                c["vz"][:, :, slot] = vz
                b, hh, _, n, dh = c["kz"].shape
                kw = (c["kz"][:, :, :nfill] + c["ke"][:, lag]).reshape(b, hh, nfill * n, dh)
                vw = (c["vz"][:, :, :nfill] + c["ve"][:, lag]).reshape(b, hh, nfill * n, dh)
                a = F.scaled_dot_product_attention(q, kw, vw)
            x = x + cr.o(merge(a))
            x = x + blk.ffn(blk.norm3(x))
        cache["t"] = t + 1
        return self.head(self.norm(x)).squeeze(-1)


# --------------------------------------------------------------------------------------------
# sa
# --------------------------------------------------------------------------------------------


class SaBlock(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        d = cfg["d_model"]
        self.norm1 = nn.RMSNorm(d, eps=RMS_EPS)
        self.self_attn = SelfAttn(d)
        self.norm2 = nn.RMSNorm(d, eps=RMS_EPS)
        self.ffn = mlp(d, cfg["ffn_mult"] * d, d, nn.GELU)


class SaPolicy(nn.Module):
    def __init__(self, cfg, spec):
        super().__init__()
        self.cfg, self.spec = cfg, spec
        d = cfg["d_model"]
        self.encoder = Encoder(cfg, spec)
        self.input = InputTokens(spec["proprio_dim"], spec["action_dim"], d)
        self.blocks = nn.ModuleList(SaBlock(cfg) for _ in range(cfg["n_layers"]))
        self.norm = nn.RMSNorm(d, eps=RMS_EPS)
        self.head = mlp(d, d, 1, nn.GELU)

    def _tokens(self, proprio, extero, rgb, present):
        z = self.encoder(proprio, extero, rgb, present)
        return torch.cat([z, self.input(proprio)], 2)

    def _out(self, x):
        return self.head(self.norm(x[..., self.encoder.n_tokens :, :])).squeeze(-1)

    def forward_sequence(self, proprio, extero, rgb, present):
        h, k = self.cfg["n_heads"], self.cfg["history"]
        x = self._tokens(proprio, extero, rgb, present)
        for blk in self.blocks:
            x = x + blk.self_attn.seq(blk.norm1(x), h, k)
            x = x + blk.ffn(blk.norm2(x))
        return self._out(x)

    def new_cache(self, b):
        cfg = self.cfg
        h, dh, L = cfg["n_heads"], cfg["d_model"] // cfg["n_heads"], cfg["history"] + 1
        x = self.encoder.n_tokens + self.spec["action_dim"]
        return {
            "t": 0,
            "layers": [(torch.zeros(b, h, L, x, dh), torch.zeros(b, h, L, x, dh)) for _ in self.blocks],
        }

    def step(self, cache, proprio, extero, rgb, present):
        h, L = self.cfg["n_heads"], self.cfg["history"] + 1
        t = cache["t"]
        slot, nfill = t % L, min(t + 1, L)
        x = self._tokens(*_seq1(proprio, extero, rgb, present))[:, 0]
        for blk, (kr, vr) in zip(self.blocks, cache["layers"]):
            x = x + blk.self_attn.step(blk.norm1(x), h, (kr, vr, slot), nfill)
            x = x + blk.ffn(blk.norm2(x))
        cache["t"] = t + 1
        return self._out(x)


# --------------------------------------------------------------------------------------------
# tcn / lstm
# --------------------------------------------------------------------------------------------


class TcnLayer(nn.Module):
    def __init__(self, h, kernel, dilation):
        super().__init__()
        self.conv = nn.Conv1d(h, h, kernel, dilation=dilation)
        self.norm = nn.LayerNorm(h, eps=LN_EPS)
        self.pad = (kernel - 1) * dilation

    def forward(self, x):  # [Bw,L,h]
        y = self.conv(F.pad(x.transpose(1, 2), (self.pad, 0))).transpose(1, 2)
        return x + F.relu(self.norm(y))


class Feat(nn.Module):
    def __init__(self, p, n, d, h):
        super().__init__()
        self.proprio = nn.Linear(p, d)
        self.proj = nn.Linear((n + 1) * d, h)


class TemporalPolicy(nn.Module):
    def __init__(self, cfg, spec):
        super().__init__()
        self.cfg, self.spec = cfg, spec
        d, h = cfg["d_model"], cfg["rnn_hidden"]
        self.encoder = Encoder(cfg, spec)
        self.feat = Feat(spec["proprio_dim"], self.encoder.n_tokens, d, h)
        self.is_tcn = cfg["arch"] == "tcn"
        if self.is_tcn:
            self.tcn = nn.ModuleList(
                TcnLayer(h, cfg["tcn_kernel"], 1 << l) for l in range(cfg["temporal_layers"])
            )
        else:
            self.lstm = nn.LSTM(h, h, cfg["temporal_layers"], batch_first=True)
            self.norm = nn.LayerNorm(h, eps=LN_EPS)
        self.head = mlp(h, h, spec["action_dim"], nn.ReLU)

    def features(self, proprio, extero, rgb, present):
        b, t, _ = proprio.shape
        z = self.encoder(proprio, extero, rgb, present).reshape(b, t, -1)
        return self.feat.proj(torch.cat([z, self.feat.proprio(proprio)], 2))

    def core(self, x):  # [Bw,L,h] from a zero state
        if self.is_tcn:
            for layer in self.tcn:
                x = layer(x)
            return x
        y, _ = self.lstm(x)
        return F.relu(self.norm(y))

    def windowed(self, f):
        b, t, h = f.shape
        L = self.cfg["history"] + 1
        l0 = min(t, L)
        first = self.core(f[:, :l0])
        if t == l0:
            return first
        win = f.unfold(1, L, 1)[:, 1:]  # [B, T-L, h, L]: windows ending at L..T-1
        win = win.permute(0, 1, 3, 2).reshape(b * (t - L), L, h)
        last = self.core(win)[:, -1].reshape(b, t - L, h)
        return torch.cat([first, last], 1)

    def forward_sequence(self, proprio, extero, rgb, present):
        return self.head(self.windowed(self.features(proprio, extero, rgb, present)))

    def new_cache(self, b):
        return {"t": 0, "feats": deque(maxlen=self.cfg["history"] + 1)}

    def step(self, cache, proprio, extero, rgb, present):
        # The core restarts from zero at every window start: keep the features, rerun the core.
        f = self.features(*_seq1(proprio, extero, rgb, present))[:, 0]
        cache["feats"].append(f)
        cache["t"] += 1
        y = self.core(torch.stack(list(cache["feats"]), 1))[:, -1]
        return self.head(y)


# --------------------------------------------------------------------------------------------
# Loading, window stepping, CLI
# --------------------------------------------------------------------------------------------


def _seq1(proprio, extero, rgb, present):
    """One step [B,…] as a T = 1 sequence."""
    return (
        proprio.unsqueeze(1),
        None if extero is None else extero.unsqueeze(1),
        [im.unsqueeze(1) for im in rgb],
        None if present is None else present.reshape(-1, 1),
    )


ARCHS = {
    "sta": DecoderPolicy,
    "nohist": DecoderPolicy,
    "xattn": DecoderPolicy,
    "sa": SaPolicy,
    "tcn": TemporalPolicy,
    "lstm": TemporalPolicy,
}


def build(cfg, spec):
    if cfg["arch"] == "nohist":
        cfg = dict(cfg, history=0)
    return ARCHS[cfg["arch"]](cfg, spec)


NORMALIZER_PREFIX = "normalizer."


class Normalized(nn.Module):
    """crosta's ``NormalizedPolicy``: inputs (x - mean) / std per feature, the inner model,
    actions z * std + mean (raw units in and out). Images are not normalized."""

    def __init__(self, inner, stats):
        super().__init__()
        self.inner = inner
        self.cfg, self.spec = inner.cfg, inner.spec
        for name, t in stats.items():  # "proprio.mean" -> buffer "proprio_mean"
            self.register_buffer(name.replace(".", "_"), t.float(), persistent=False)

    def _inputs(self, proprio, extero):
        p = (proprio - self.proprio_mean) / self.proprio_std
        e = None if extero is None else (extero - self.extero_mean) / self.extero_std
        return p, e

    def normalize_action(self, a):
        return (a - self.action_mean) / self.action_std

    def _out(self, z):
        return z * self.action_std + self.action_mean

    def forward_sequence(self, proprio, extero, rgb, present):
        p, e = self._inputs(proprio, extero)
        return self._out(self.inner.forward_sequence(p, e, rgb, present))

    def new_cache(self, b):
        return self.inner.new_cache(b)

    def step(self, cache, proprio, extero, rgb, present):
        p, e = self._inputs(proprio, extero)
        return self._out(self.inner.step(cache, p, e, rgb, present))


def _split_normalizer(tensors, spec, path):
    """Removes the ``normalizer.*`` tensors from ``tensors``; returns them keyed by
    ``part.stat`` (empty when the checkpoint has none), checked like crosta does."""
    stats = {k[len(NORMALIZER_PREFIX) :]: tensors.pop(k) for k in list(tensors) if k.startswith(NORMALIZER_PREFIX)}
    if not stats:
        return stats
    dims = {"proprio": spec["proprio_dim"], "action": spec["action_dim"]}
    if spec["extero_dim"] > 0:
        dims["extero"] = spec["extero_dim"]
    want = {f"{p}.{s}" for p in dims for s in ("mean", "std")}
    if set(stats) != want:
        raise ValueError(f"{path}: normalizer tensors {sorted(stats)}, expected {sorted(want)}")
    for k, t in stats.items():
        n = dims[k.split(".")[0]]
        if tuple(t.shape) != (n,) or not torch.isfinite(t).all() or (k.endswith(".std") and (t <= 0).any()):
            raise ValueError(f"{path}: tensor '{NORMALIZER_PREFIX}{k}' must be {n} finite values (std > 0)")
    return stats


def load(path):
    """A crosta policy checkpoint as a PyTorch module (strict state_dict load, eval mode),
    wrapped in ``Normalized`` when the checkpoint stores ``normalizer.*`` statistics."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    with safe_open(path, framework="pt") as f:
        meta = f.metadata() or {}
    if meta.get("format") != "crosta-policy":
        raise ValueError(f"{path}: metadata format is {meta.get('format')!r}, expected 'crosta-policy'")
    if meta.get("format_version") != "1":
        raise ValueError(f"{path}: format_version {meta.get('format_version')!r}, this twin reads '1'")
    spec = json.loads(meta["env_spec"])
    model = build(json.loads(meta["config"]), spec)
    tensors = load_file(path)
    stats = _split_normalizer(tensors, spec, path)
    model.load_state_dict(tensors, strict=True)
    if stats:
        model = Normalized(model, stats)
    return model.eval()


class WindowStepper:
    """Recomputes forward_sequence over the window W(t) every step (crosta StepMode::Exact)."""

    def __init__(self, model, b):
        self.model = model
        self.obs = deque(maxlen=model.cfg["history"] + 1)

    def step(self, proprio, extero, rgb, present):
        self.obs.append((proprio, extero, rgb, present))
        o = list(self.obs)
        p = torch.stack([x[0] for x in o], 1)
        e = None if extero is None else torch.stack([x[1] for x in o], 1)
        r = [torch.stack([x[2][i] for x in o], 1) for i in range(len(rgb))]
        m = None if present is None else torch.stack([x[3] for x in o], 1)
        return self.model.forward_sequence(p, e, r, m)[:, -1]


class ExportStep(nn.Module):
    """One cached step of a decoder policy (sta / nohist / xattn, optionally ``Normalized``)
    with every cache an explicit input and output, for ``torch.onnx.export``.

    The rings are kept in lag order (slot l holds step t - l: the new entry is concatenated
    in front and the oldest dropped), so no index depends on t; ``fill`` [L] marks the filled
    slots (1.0) and masks the self-attention (xattn: the cross-attention too) over unfilled
    ones; STA's unfilled A slots are zero and add nothing. Equal to ``model.step`` (checked
    against crosta's actions by ``crosta bench policy --impls ort``). State observations only,
    every extero present.

    forward(proprio [B,P], extero [B,E] (E > 0), fill [L], *rings) -> (action [B,A], fill', *rings')
    with per layer: sta (k, v, a, s), xattn (k, v, kz, vz).
    """

    def __init__(self, model):
        super().__init__()
        self.model = model
        self.dec = model.inner if isinstance(model, Normalized) else model
        if not isinstance(self.dec, DecoderPolicy) or self.dec.spec["cameras"]:
            raise ValueError("ExportStep: decoder policies on state observations only")

    def initial(self, b):
        """Zero caches for batch ``b``: (fill, *rings)."""
        cfg, dec = self.dec.cfg, self.dec
        h, dh, L = cfg["n_heads"], cfg["d_model"] // cfg["n_heads"], cfg["history"] + 1
        m, n = dec.spec["action_dim"], dec.encoder.n_tokens
        rings = []
        for _ in dec.blocks:
            rings += [torch.zeros(b, h, L, m, dh), torch.zeros(b, h, L, m, dh)]
            if dec.sta:
                rings += [torch.zeros(b, h, L, m, n), torch.zeros(b, h, L, n, dh)]
            else:
                rings += [torch.zeros(b, h, L, n, dh), torch.zeros(b, h, L, n, dh)]
        return (torch.zeros(L), *rings)

    @staticmethod
    def _push(ring, new):
        return torch.cat([new.unsqueeze(2), ring[:, :, :-1]], 2)

    def forward(self, proprio, *rest):
        dec, cfg = self.dec, self.dec.cfg
        h, k = cfg["n_heads"], cfg["history"]
        has_ext = dec.spec["extero_dim"] > 0
        extero = rest[0] if has_ext else None
        fill, rings = (rest[1], rest[2:]) if has_ext else (rest[0], rest[1:])
        if isinstance(self.model, Normalized):
            proprio, extero = self.model._inputs(proprio, extero)
        fill = torch.cat([torch.ones(1), fill[:-1]])
        z = dec.encoder(*_seq1(proprio, extero, [], None))[:, 0]  # [B,N,d]
        x = dec.input(proprio.unsqueeze(1))[:, 0]  # [B,M,d]
        b, m = x.shape[0], x.shape[1]
        n = z.shape[1]
        out = []
        for i, blk in enumerate(dec.blocks):
            kr, vr, r2, r3 = rings[4 * i : 4 * i + 4]
            sa = blk.self_attn
            xn = blk.norm1(x)
            kr, vr = self._push(kr, heads(sa.k(xn), h)), self._push(vr, heads(sa.v(xn), h))
            dh = kr.shape[-1]
            keep = (fill.repeat_interleave(m) > 0).unsqueeze(0)  # [1, L*m]
            a = F.scaled_dot_product_attention(
                heads(sa.q(xn), h), kr.reshape(b, h, -1, dh), vr.reshape(b, h, -1, dh), attn_mask=keep
            )
            x = x + sa.o(merge(a))
            cr = blk.cross
            q = heads(cr.q(blk.norm2(x)), h)  # [B,H,M,dh]
            kz, vz = heads(cr.k(z), h), heads(cr.v(z), h)  # [B,H,N,dh]
            if dec.sta:
                s = heads(cr.s(z), h)
                ar, sr = self._push(r2, q @ kz.transpose(-1, -2)), self._push(r3, s)
                e = dec._lag(blk)  # [H,L,N,dh], lag order
                ctx = torch.einsum("bhlmn,bhlnd->bhmd", ar, sr + e)
                st = s + e[:, 0]
                scale = 1.0 / math.sqrt(q.shape[-1] * s.shape[-1] * max(k, 1))
                p = torch.softmax((ctx @ st.transpose(-1, -2)) * scale, -1)
                a = p @ vz
                out += [kr, vr, ar, sr]
            else:
                kzr, vzr = self._push(r2, kz), self._push(r3, vz)
                ke, ve = dec._lag(blk)
                kw = (kzr + ke).reshape(b, h, -1, dh)
                vw = (vzr + ve).reshape(b, h, -1, dh)
                a = F.scaled_dot_product_attention(q, kw, vw, attn_mask=(fill.repeat_interleave(n) > 0).unsqueeze(0))
                out += [kr, vr, kzr, vzr]
            x = x + cr.o(merge(a))
            x = x + blk.ffn(blk.norm3(x))
        y = dec.head(dec.norm(x)).squeeze(-1)
        if isinstance(self.model, Normalized):
            y = self.model._out(y)
        return (y, fill, *out)


class OrtStepper:
    """``model``'s cached step exported to ONNX (``ExportStep``) and run by onnxruntime with
    ``threads`` intra-op threads; ``step(proprio, extero)`` -> actions (numpy)."""

    def __init__(self, model, b, threads, path):
        import onnxruntime as ort

        self.wrap = ExportStep(model).eval()
        spec = self.wrap.dec.spec
        self.has_ext = spec["extero_dim"] > 0
        state = self.wrap.initial(b)
        ex = [torch.zeros(b, spec["proprio_dim"])]
        if self.has_ext:
            ex.append(torch.zeros(b, spec["extero_dim"]))
        self.in_names = ["proprio"] + (["extero"] if self.has_ext else []) + ["fill"]
        self.in_names += [f"cache{i}" for i in range(len(state) - 1)]
        out_names = ["action", "fill_out"] + [f"cache{i}_out" for i in range(len(state) - 1)]
        # aten::rms_norm has no opset-17 export: spell RMSNorm out while exporting.
        norms = [mod for mod in model.modules() if isinstance(mod, nn.RMSNorm)]
        for mod in norms:
            mod.forward = lambda x, mod=mod: x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + mod.eps) * mod.weight
        try:
            with torch.no_grad():
                torch.onnx.export(
                    self.wrap,
                    tuple(ex) + tuple(state),
                    path,
                    input_names=self.in_names,
                    output_names=out_names,
                    opset_version=17,
                    dynamo=False,
                )
        finally:
            for mod in norms:
                del mod.forward
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        self.state = [t.numpy() for t in state]

    def step(self, proprio, extero):
        feed = [proprio] + ([extero] if self.has_ext else []) + self.state
        outs = self.sess.run(None, dict(zip(self.in_names, feed)))
        self.state = outs[1:]
        return outs[0]


def _ort_check(model, path, threads, onnx_path, tol):
    """Runs the ORT step over the observation sequence in ``path`` (``proprio`` [B,T,P],
    ``extero``) and compares with crosta's ``actions`` [B,T,A] there; raises on a mismatch."""
    from safetensors.torch import load_file

    t = load_file(path)
    p = t["proprio"].float().numpy()
    e = t["extero"].float().numpy() if "extero" in t else None
    want = t["actions"].float().numpy()
    st = OrtStepper(model, p.shape[0], threads, onnx_path)
    worst = 0.0
    for i in range(p.shape[1]):
        y = st.step(p[:, i], None if e is None else e[:, i])
        worst = max(worst, float(abs(y - want[:, i]).max() / max(1e-3, float(abs(want[:, i]).max()))))
    if not worst <= tol:
        raise SystemExit(f"ort: actions differ from crosta's by {worst:.2e} relative (tolerance {tol:.0e})")
    return worst


def _inputs(model, path):
    from safetensors.torch import load_file

    t = load_file(path)
    proprio = t["proprio"].float()
    b, tt, _ = proprio.shape
    extero = t["extero"].float() if "extero" in t else None
    rgb = [t[f"rgb.{c['name']}"] for c in model.spec["cameras"]]
    present = t["extero_present"].bool() if "extero_present" in t else torch.ones(b, tt, dtype=torch.bool)
    return proprio, extero, rgb, present


def run_mode(model, mode, p, e, r, m):
    """Actions [B,T,A]: ``seq`` = forward_sequence, ``cached`` = model.step per step,
    ``window`` = forward_sequence recomputed over W(t) per step."""
    if mode == "seq":
        return model.forward_sequence(p, e, r, m)
    b, t = p.shape[:2]
    if mode == "cached":
        cache = model.new_cache(b)
        stepper = lambda *o: model.step(cache, *o)  # noqa: E731
    elif mode == "window":
        stepper = WindowStepper(model, b).step
    else:
        raise ValueError(f"unknown mode {mode!r}")
    ys = [
        stepper(p[:, i], None if e is None else e[:, i], [im[:, i] for im in r], m[:, i])
        for i in range(t)
    ]
    return torch.stack(ys, 1)


def cmd_run(args):
    from safetensors.torch import save_file

    model = load(args.ckpt)
    p, e, r, m = _inputs(model, args.inputs)
    out = {}
    with torch.inference_mode():
        for i, mode in enumerate(args.mode.split(",")):
            y = run_mode(model, mode, p, e, r, m).contiguous()
            out[f"actions.{mode}"] = y
            if i == 0:
                out["actions"] = y.clone()
    save_file(out, args.out)


def _median_ms(fn, budget, min_reps, max_reps):
    ts = []
    start = time.perf_counter()
    while len(ts) < max_reps and (len(ts) < min_reps or time.perf_counter() - start < budget):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    ts.sort()
    return ts[len(ts) // 2]


def cmd_bench(args):
    torch.set_num_threads(args.threads)
    batches = [int(x) for x in args.batches.split(",") if x]
    impls = [x for x in args.impls.split(",") if x]
    labels = args.labels.split(",") if args.labels else [""] * len(args.ckpt)
    rows = []
    g = torch.Generator().manual_seed(0)
    for ckpt, label in zip(args.ckpt, labels):
        model = load(ckpt)
        spec, cfg = model.spec, model.cfg
        L = cfg["history"] + 1
        for b in batches:
            obs = (
                torch.randn(b, spec["proprio_dim"], generator=g),
                torch.randn(b, spec["extero_dim"], generator=g) if spec["extero_dim"] > 0 else None,
                [
                    torch.randint(0, 256, (b, c["height"], c["width"], 3), generator=g, dtype=torch.uint8)
                    for c in spec["cameras"]
                ],
                torch.ones(b, dtype=torch.bool),
            )
            for imp in impls:
                if imp == "ort":
                    import tempfile

                    check = dict(zip(args.labels.split(","), args.check.split(","))).get(label) if args.check else None
                    with tempfile.TemporaryDirectory() as td:
                        onnx_path = f"{td}/step.onnx"
                        if check:
                            err = _ort_check(model, check.replace("{b}", str(b)), args.threads, onnx_path, args.ort_tol)
                            print(f"ort {cfg['arch']} {label} B={b}: actions match crosta's ({err:.1e} relative)", file=sys.stderr)
                        st = OrtStepper(model, b, args.threads, onnx_path)
                        pn = obs[0].numpy()
                        en = None if obs[1] is None else obs[1].numpy()
                        fn = lambda: st.step(pn, en)  # noqa: E731
                        for _ in range(L + 2):
                            fn()
                        ms = _median_ms(fn, args.budget, args.min_reps, args.max_reps)
                    rows.append({"arch": cfg["arch"], "config": label, "batch": b, "impl": imp, "median_ms": ms})
                    print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
                    continue
                with torch.inference_mode():
                    if imp == "torch-cached":
                        st = model.new_cache(b)
                        fn = lambda: model.step(st, *obs)  # noqa: E731
                    else:
                        ws = WindowStepper(model, b)
                        fn = lambda: ws.step(*obs)  # noqa: E731
                    for _ in range(L + 2):  # warm: full window, then two more steps
                        fn()
                    ms = _median_ms(fn, args.budget, args.min_reps, args.max_reps)
                rows.append(
                    {"arch": cfg["arch"], "config": label, "batch": b, "impl": imp, "median_ms": ms}
                )
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    json.dump(rows, sys.stdout)
    sys.stdout.write("\n")


def _peak_rss_mb():
    """Peak RSS of this process in MiB: VmHWM of /proc/self/status, else ru_maxrss."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    try:
        import resource

        kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
        return kb / 1024.0
    except (ImportError, OSError):
        return None


def _train_batch(model, path, b, t, g):
    """The batch of ``crosta bench train-one --save-batch`` (if ``path``), else random inputs
    of shape [b,t,…] with every row supervised and all exteroception present."""
    spec = model.spec
    if path:
        from safetensors.torch import load_file

        x = load_file(path)
        p = x["proprio"].float()
        e = x["extero"].float() if "extero" in x else None
        present = x["extero_present"].bool()
        return p, e, [x[f"rgb.{c['name']}"] for c in spec["cameras"]], present, x["targets"].float(), x["row_mask"].float()
    p = torch.randn(b, t, spec["proprio_dim"], generator=g)
    e = torch.randn(b, t, spec["extero_dim"], generator=g) if spec["extero_dim"] > 0 else None
    rgb = [
        torch.randint(0, 256, (b, t, c["height"], c["width"], 3), generator=g, dtype=torch.uint8)
        for c in spec["cameras"]
    ]
    present = torch.ones(b, t, dtype=torch.bool)
    y = 0.5 * torch.randn(b, t, spec["action_dim"], generator=g)
    return p, e, rgb, present, y, torch.ones(b, t)


def cmd_bench_train(args):
    """One training-step timing row (forward, masked MSE, backward, clip 1.0, AdamW) as JSON."""
    torch.set_num_threads(args.threads)
    model = load(args.ckpt).train()
    g = torch.Generator().manual_seed(0)
    p, e, rgb, present, y, mask = _train_batch(model, args.inputs, args.batch, args.window, g)
    # Trainer defaults of crosta: AdamW lr 8e-5, PyTorch betas/eps, weight decay 0.01, clip 1.0.
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    a = y.shape[-1]
    denom = a * max(float(mask.sum()), 1.0)
    w = mask.unsqueeze(-1)
    first = []  # loss of the first step, on stderr to cross-check crosta on the same batch

    def step():
        opt.zero_grad(set_to_none=True)
        pred = model.forward_sequence(p, e, rgb, present)
        if isinstance(model, Normalized):  # crosta's loss is in normalized action units
            pred, tgt = model.normalize_action(pred), model.normalize_action(y)
        else:
            tgt = y
        # crosta's mse_masked: squared error summed over supervised rows / (A * rows).
        loss = ((pred - tgt) ** 2 * w).sum() / denom
        if not first:
            first.append(float(loss.detach()))
        loss.backward()
        if args.clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip)
        opt.step()

    for _ in range(args.warmup):
        step()
    ms = _median_ms(step, args.budget, max(args.min_reps, 1), args.max_reps)
    print(f"first step loss {first[0]}", file=sys.stderr)
    row = {
        "arch": model.cfg["arch"],
        "config": args.label,
        "impl": "torch",
        "median_ms": ms,
        "peak_rss_mb": _peak_rss_mb(),
    }
    print(json.dumps(row), flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="actions for an input file")
    r.add_argument("--ckpt", required=True)
    r.add_argument("--inputs", required=True)
    r.add_argument("--out", required=True)
    r.add_argument("--mode", default="seq", help="comma-separated: seq, cached, window")
    bp = sub.add_parser("bench", help="step latency, JSON rows on stdout")
    bp.add_argument("--ckpt", action="append", required=True)
    bp.add_argument("--labels", default="", help="comma-separated config label per --ckpt")
    bp.add_argument("--batches", default="1,64")
    bp.add_argument("--impls", default="torch-window,torch-cached")
    bp.add_argument("--threads", type=int, default=2)
    bp.add_argument("--budget", type=float, default=0.5, help="seconds per measurement")
    bp.add_argument("--min-reps", type=int, default=3)
    bp.add_argument("--max-reps", type=int, default=200)
    bp.add_argument(
        "--check",
        default="",
        help="ort: comma-separated per --labels, safetensors with proprio/extero [B,T,·] and crosta's actions [B,T,A] ({b}: batch)",
    )
    bp.add_argument("--ort-tol", type=float, default=1e-3, help="ort: max relative action error vs --check")
    tp = sub.add_parser("bench-train", help="training step time of one checkpoint, one JSON row")
    tp.add_argument("--ckpt", required=True)
    tp.add_argument("--inputs", default="", help="batch file of crosta bench train-one (default: random)")
    tp.add_argument("--label", default="", help="config label of the row")
    tp.add_argument("--batch", type=int, default=16, help="windows per random batch")
    tp.add_argument("--window", type=int, default=16, help="steps per window of a random batch")
    tp.add_argument("--threads", type=int, default=2)
    tp.add_argument("--budget", type=float, default=3.0, help="seconds of timed steps")
    tp.add_argument("--min-reps", type=int, default=3)
    tp.add_argument("--max-reps", type=int, default=500)
    tp.add_argument("--warmup", type=int, default=1)
    tp.add_argument("--lr", type=float, default=8e-5)
    tp.add_argument("--weight-decay", type=float, default=0.01)
    tp.add_argument("--clip", type=float, default=1.0, help="max global grad norm (0: off)")
    a = ap.parse_args(argv)
    torch.manual_seed(0)
    {"run": cmd_run, "bench": cmd_bench, "bench-train": cmd_bench_train}[a.cmd](a)


if __name__ == "__main__":
    main()
