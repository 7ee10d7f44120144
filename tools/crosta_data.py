"""A crosta dataset directory read from Python, and the trainer's samples drawn exactly as
``crosta train`` draws them, for ``tools/torch_train.py``.

What it mirrors (file: what):

* ``models/src/data/manifest.rs``, ``reader.rs`` (docs/data-format.md §2): ``manifest.json``
  and its shards ``ep<i>.{proprio,extero,rgb.<cam>,action,clean}``, checked on open.
* ``core/src/rng.rs``: ``Rng`` (xoshiro256** seeded by splitmix64), ``below`` (Lemire),
  ``shuffle`` (Fisher-Yates), ``uniform_f64``, bit for bit.
* ``models/src/train/sampler.rs``: start-offset windows, the per-epoch permutation, the
  temporal mask of global sample g; all a pure function of (seed, index).
* ``models/src/train/batch.rs``: a batch of windows (right padding by repeating the last step),
  the loss row mask (clean and not padding), extero_present = not temporally masked.
* ``models/src/normalize.rs``: population mean / std per feature (observations over every
  step, actions over clean steps), stds floored at 1e-2 / 1e-3.

Every error is one ``DatasetError`` line naming the file and field.
"""

from __future__ import annotations

import json
import os

import torch

M64 = (1 << 64) - 1
FORMAT_VERSION = 1
OBS_STD_FLOOR = 1e-2
ACTION_STD_FLOOR = 1e-3
TAG_ORDER = 0x006F_7264_6572
TAG_MASK = 0x6D61_736B


class DatasetError(ValueError):
    """A dataset that cannot be trained on; the message is one line naming file and field."""


# --------------------------------------------------------------------------------------------
# core/src/rng.rs
# --------------------------------------------------------------------------------------------


def _splitmix_step(state):
    state = (state + 0x9E37_79B9_7F4A_7C15) & M64
    z = state
    z = ((z ^ (z >> 30)) * 0xBF58_476D_1CE4_E5B9) & M64
    z = ((z ^ (z >> 27)) * 0x94D0_49BB_1331_11EB) & M64
    return state, z ^ (z >> 31)


def _rotl(x, k):
    return ((x << k) | (x >> (64 - k))) & M64


class Rng:
    """crosta's ``Rng``: xoshiro256** seeded through splitmix64 (same stream, same draws)."""

    def __init__(self, seed):
        sm, s = seed & M64, []
        for _ in range(4):
            sm, z = _splitmix_step(sm)
            s.append(z)
        self.s = s

    def next_u64(self):
        s = self.s
        result = (_rotl((s[1] * 5) & M64, 7) * 9) & M64
        t = (s[1] << 17) & M64
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = _rotl(s[3], 45)
        return result

    def uniform_f64(self):
        return (self.next_u64() >> 11) * (1.0 / (1 << 53))

    def below(self, n):
        """Uniform in 0..n without modulo bias (Lemire's method)."""
        m = self.next_u64() * n
        if (m & M64) < n:
            threshold = ((1 << 64) - n) % n
            while (m & M64) < threshold:
                m = self.next_u64() * n
        return m >> 64

    def shuffle(self, xs):
        for i in range(len(xs) - 1, 0, -1):
            j = self.below(i + 1)
            xs[i], xs[j] = xs[j], xs[i]


def _mix(z):
    """splitmix64 finalizer (models/src/train/sampler.rs ``mix``)."""
    return _splitmix_step(z & M64)[1]


def stream(seed, tag, index):
    """The generator determined by (seed, tag, index) only."""
    return Rng(_mix(_mix(_mix(seed) ^ tag) ^ index))


# --------------------------------------------------------------------------------------------
# models/src/train/sampler.rs
# --------------------------------------------------------------------------------------------


class WindowSampler:
    """Every (episode, start, len) window of episodes of lengths ``lens`` and the seeded
    epoch order; ``batch(step, b)`` = global samples step*b .. step*b + b."""

    def __init__(self, lens, window_len, seed):
        if window_len < 1:
            raise DatasetError("window_len: expected >= 1, found 0")
        self.windows = []
        for ep, t in enumerate(lens):
            if t == 0:
                continue
            if t < window_len:
                self.windows.append((ep, 0, t))
            else:
                self.windows.extend((ep, s, window_len) for s in range(t - window_len + 1))
        if not self.windows:
            raise DatasetError("dataset: has no steps to train on (0 episodes or all empty)")
        self.window_len, self.seed = window_len, seed
        self._epoch = None

    def __len__(self):
        return len(self.windows)

    def epoch_order(self, epoch):
        order = list(range(len(self.windows)))
        stream(self.seed, TAG_ORDER, epoch).shuffle(order)
        return order

    def sample(self, g):
        n = len(self.windows)
        epoch, pos = divmod(g, n)
        if self._epoch is None or self._epoch[0] != epoch:
            self._epoch = (epoch, self.epoch_order(epoch))
        return self.windows[self._epoch[1][pos]]

    def batch(self, step, b):
        return [(g, self.sample(g)) for g in range(step * b, step * b + b)]


def temporal_mask(seed, g, window_len, prob):
    """None, or (start, k): positions start..start+k masked, k ~ U[2, L/2], start ~ U[1, L-k]."""
    n = window_len
    if n < 4 or prob <= 0.0:
        return None
    rng = stream(seed, TAG_MASK, g)
    if rng.uniform_f64() >= prob:
        return None
    k = 2 + rng.below(n // 2 - 1)
    return 1 + rng.below(n - k), k


# --------------------------------------------------------------------------------------------
# The dataset directory (models/src/data/)
# --------------------------------------------------------------------------------------------


class Dataset:
    """A crosta dataset directory: the spec, and per episode proprio / extero / action (f32)
    and clean flags in memory; camera images read per window from the shard files."""

    def __init__(self, root):
        from safetensors import safe_open

        self.root = root
        path = os.path.join(root, "manifest.json")
        try:
            with open(path, encoding="utf-8") as f:
                man = json.load(f)
        except OSError as e:
            raise DatasetError(f"{path}: cannot read the dataset manifest ({e.strerror})") from None
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: not valid JSON ({e})") from None
        if not isinstance(man, dict):
            raise DatasetError(f"{path}: expected a JSON object")
        for key in ("format_version", "spec", "shards"):
            if key not in man:
                raise DatasetError(f"{path}: field '{key}' is missing")
        if man["format_version"] != FORMAT_VERSION:
            raise DatasetError(f"{path}: format_version {man['format_version']}, this reader reads {FORMAT_VERSION}")
        self.spec = spec = man["spec"]
        for key in ("task", "backend", "control_mode"):
            if man.get(key) != spec.get(key):
                raise DatasetError(f"{path}: field '{key}' is {man.get(key)!r}, the spec says {spec.get(key)!r}")
        self.spec_json = json.dumps(spec, separators=(",", ":"))
        p, e, a = spec["proprio_dim"], spec["extero_dim"], spec["action_dim"]
        self.proprio, self.extero, self.action, self.clean = [], [], [], []
        self._images = []  # per episode: (shard handle, episode index)
        self._handles = []
        expected_first = 0
        for entry in man["shards"]:
            name = entry.get("file", "")
            if not name or os.path.basename(name) != name:
                raise DatasetError(f"{path}: shard file {name!r} is not a plain file name")
            if entry.get("first_episode") != expected_first:
                raise DatasetError(f"{path}: shard {name} starts at episode {entry.get('first_episode')}, expected {expected_first}")
            spath = os.path.join(root, name)
            try:
                h = safe_open(spath, framework="pt")
            except Exception as err:  # noqa: BLE001 (safetensors raises several types)
                raise DatasetError(f"{spath}: cannot open the shard ({err})") from None
            self._handles.append(h)
            keys = set(h.keys())
            for i in range(expected_first, expected_first + entry["episode_count"]):
                def get(field, dtype, shape_tail, i=i):
                    key = f"ep{i}.{field}"
                    if key not in keys:
                        raise DatasetError(f"{spath}: tensor '{key}' is missing")
                    t = h.get_tensor(key)
                    if t.dtype != dtype or tuple(t.shape[1:]) != shape_tail or t.dim() != 1 + len(shape_tail):
                        raise DatasetError(f"{spath}: tensor '{key}' is {t.dtype} {list(t.shape)}, expected {dtype} [T, {', '.join(map(str, shape_tail))}]")
                    return t

                cl = get("clean", torch.uint8, ())
                t = cl.shape[0]
                if t == 0:
                    raise DatasetError(f"{spath}: episode {i} has no steps")
                if bool((cl > 1).any()):
                    raise DatasetError(f"{spath}: tensor 'ep{i}.clean' holds values other than 0 and 1")
                fields = [("proprio", p), ("action", a)] + ([("extero", e)] if e > 0 else [])
                got = {}
                for field, dim in fields:
                    x = get(field, torch.float32, (dim,))
                    if x.shape[0] != t:
                        raise DatasetError(f"{spath}: tensor 'ep{i}.{field}' has {x.shape[0]} steps, 'ep{i}.clean' has {t}")
                    if not bool(torch.isfinite(x).all()):
                        raise DatasetError(f"{spath}: tensor 'ep{i}.{field}' holds a non-finite value: datasets must hold finite numbers")
                    got[field] = x
                for cam in spec["cameras"]:
                    img = get(f"rgb.{cam['name']}", torch.uint8, (cam["height"], cam["width"], 3))
                    if img.shape[0] != t:
                        raise DatasetError(f"{spath}: tensor 'ep{i}.rgb.{cam['name']}' has {img.shape[0]} steps, expected {t}")
                self.proprio.append(got["proprio"])
                self.extero.append(got.get("extero"))
                self.action.append(got["action"])
                self.clean.append(cl)
                self._images.append((h, i))
            expected_first += entry["episode_count"]
        if not self.clean:
            raise DatasetError(f"{path}: the dataset has no episodes")

    def __len__(self):
        return len(self.clean)

    def lens(self):
        return [c.shape[0] for c in self.clean]

    def rgb(self, ep, cam, start, stop):
        h, i = self._images[ep]
        return h.get_slice(f"ep{i}.rgb.{cam}")[start:stop]

    def normalizer(self):
        """``normalizer.<part>.<mean|std>`` tensors (f32) of the data (normalize.rs)."""

        def stats(rows, floor):
            x = rows.double()
            mean = x.mean(0)
            std = x.var(0, unbiased=False).sqrt().float().clamp_min(floor)
            return mean.float(), std

        out = {}
        parts = [("proprio", torch.cat(self.proprio), OBS_STD_FLOOR)]
        if self.spec["extero_dim"] > 0:
            parts.append(("extero", torch.cat(self.extero), OBS_STD_FLOOR))
        clean = torch.cat(self.clean).bool()
        if not bool(clean.any()):
            raise DatasetError(f"{self.root}: cannot compute normalization statistics: it has no clean steps (clean = 1)")
        parts.append(("action", torch.cat(self.action)[clean], ACTION_STD_FLOOR))
        for name, rows, floor in parts:
            out[f"{name}.mean"], out[f"{name}.std"] = stats(rows, floor)
        return out

    def supervised_rows(self, samples):
        """Rows of ``samples`` that count in the loss (clean and not padding)."""
        return sum(int(self.clean[ep][s : s + n].sum()) for _, (ep, s, n) in samples)

    def assemble(self, samples, window_len, mask):
        """The batch of ``samples`` [(g, (ep, start, len))]: a dict of proprio [B,L,P],
        extero [B,L,E] or None, rgb (list per camera, u8 [B,L,H,W,3]), present bool [B,L],
        targets [B,L,A], row_mask f32 [B,L]. ``mask`` is None or (seed, prob)."""
        n = window_len
        idx_all, pres, rows = [], [], []
        for g, (ep, s, ln) in samples:
            idx = torch.arange(n).clamp_max(ln - 1) + s
            idx_all.append((ep, idx))
            span = temporal_mask(mask[0], g, n, mask[1]) if mask else None
            pm = torch.ones(n, dtype=torch.bool)
            if span:
                pm[span[0] : span[0] + span[1]] = False
            pres.append(pm)
            rm = (self.clean[ep][idx] == 1) & (torch.arange(n) < ln)
            rows.append(rm.float())
        stack = lambda src: torch.stack([src[ep][idx] for ep, idx in idx_all])  # noqa: E731
        rgb = []
        for cam in self.spec["cameras"]:
            frames = []
            for _, (ep, s, ln) in samples:
                img = self.rgb(ep, cam["name"], s, s + ln)
                if ln < n:
                    img = torch.cat([img, img[-1:].expand(n - ln, *img.shape[1:])])
                frames.append(img)
            rgb.append(torch.stack(frames))
        return {
            "proprio": stack(self.proprio),
            "extero": stack(self.extero) if self.spec["extero_dim"] > 0 else None,
            "rgb": rgb,
            "present": torch.stack(pres),
            "targets": stack(self.action),
            "row_mask": torch.stack(rows),
        }
