"""crosta's ManiSkill 3 bridge, embedded into crosta-sim (include_str!) and run in-process.

`activate_venv` makes the venv's packages (and the private Vulkan driver) visible to whatever
libpython the binary loaded; `Bridge` wraps one env and flattens its `state_dict` observations
and Dict actions in sorted key order (see sim-bridge/src/maniskill/mod.rs for the layout).
With cameras (`image_size` given) the env uses obs_mode "rgb+state_dict": the same state layout
plus every camera's RGB image, resized by ManiSkill to image_size x image_size; the images
cross as one uint8 array, cameras in sorted name order, each [H, W, 3] row-major.
"""

import ctypes
import functools
import os
import site
import sys


def activate_venv(site_packages, vulkan_dir):
    """Put `site_packages` first on sys.path (dropping other site dirs) and, when the venv
    has a private lavapipe (tools/setup-maniskill.sh), point the Vulkan loader at it."""
    import warnings

    # crosta flushes subnormals to zero (MXCSR FTZ/DAZ) on its threads; numpy notices at import
    # and warns that the smallest subnormal is zero. Expected here, so not shown.
    warnings.filterwarnings("ignore", message="The value of the smallest subnormal")
    kept = [p for p in sys.path if "site-packages" not in p and "dist-packages" not in p]
    sys.path[:] = kept
    site.addsitedir(site_packages)
    added = [p for p in sys.path if p not in kept]
    sys.path[:] = added + kept
    if vulkan_dir:
        icd = os.path.join(vulkan_dir, "lvp_icd.json")
        if os.path.isfile(icd) and not os.environ.get("VK_ICD_FILENAMES"):
            os.environ["VK_ICD_FILENAMES"] = icd
            preload = os.path.join(vulkan_dir, "preload.txt")
            if os.path.isfile(preload):
                with open(preload) as f:
                    for line in f:
                        lib = line.strip()
                        if lib:
                            ctypes.CDLL(os.path.join(vulkan_dir, lib), mode=ctypes.RTLD_GLOBAL)
    return "%d.%d.%d" % sys.version_info[:3]


def without_autograd(fn):
    """`fn` run under `torch.inference_mode()`. ManiSkill keeps its state in torch tensors and
    updates them with many tiny ops; autograd's bookkeeping on each (version counters, grad
    metadata) is ~17% of a physx_cpu StackCube-v1 step (2.8 -> 2.3 ms of CPU, 2-core AMD EPYC),
    and nothing here ever differentiates. Observations are bit-identical either way. Every entry
    point crosta calls (the bridges' methods, the experts through `make_expert`, the trajectory
    import) is wrapped, so no tensor made outside the mode is updated in place inside it, or the
    other way round (torch refuses both)."""

    @functools.wraps(fn)
    def run(*args, **kwargs):
        import torch

        with torch.inference_mode():
            return fn(*args, **kwargs)

    return run


def _leaves(d, prefix=""):
    """(path, value) leaves of a nested dict in sorted key order."""
    out = []
    for k in sorted(d.keys()):
        v = d[k]
        p = prefix + str(k)
        if hasattr(v, "keys"):
            out.extend(_leaves(v, p + "/"))
        else:
            out.append((p, v))
    return out


def _flat_np(v):
    """One env's value as a 1-D float32 numpy array (drops the num_envs=1 batch dim)."""
    import numpy as np

    if hasattr(v, "detach"):
        v = v.detach().cpu().numpy()
    a = np.asarray(v, dtype=np.float32)
    if a.ndim >= 1 and a.shape[0] == 1:
        a = a[0]
    return a.reshape(-1)


class Bridge:
    """One ManiSkill env (num_envs = 1, physx_cpu, render_backend cpu, state_dict obs, plus
    RGB cameras of image_size x image_size pixels when image_size is given)."""

    # How every call into the env is run; the experts wrap their methods with it too.
    guard = staticmethod(without_autograd)

    @without_autograd
    def __init__(self, env_id, control_mode, max_episode_steps, image_size=None):
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers the tasks)

        kwargs = dict(
            obs_mode="rgb+state_dict" if image_size else "state_dict",
            control_mode=control_mode,
            sim_backend="physx_cpu",
            render_backend="cpu",
            reward_mode="sparse",
            num_envs=1,
        )
        if max_episode_steps:
            kwargs["max_episode_steps"] = int(max_episode_steps)
        if image_size:
            kwargs["sensor_configs"] = dict(width=int(image_size), height=int(image_size))
        self.env_id = env_id
        self.env = gym.make(env_id, **kwargs)
        u = self.env.unwrapped
        self.control_hz = float(u.control_freq)
        self.max_episode_steps = self._find_max_steps(env_id)
        # Action layout: a Box, or a Dict of Boxes concatenated in sorted key order.
        space = self.env.action_space
        if hasattr(space, "spaces") and hasattr(space.spaces, "keys"):
            self.action_keys = sorted(space.spaces.keys())
            self.action_sizes = [int(space.spaces[k].shape[-1]) for k in self.action_keys]
            lows = [space.spaces[k].low for k in self.action_keys]
            highs = [space.spaces[k].high for k in self.action_keys]
        else:
            self.action_keys = None
            self.action_sizes = [int(space.shape[-1])]
            lows, highs = [space.low], [space.high]
        self.action_dim = sum(self.action_sizes)
        self.action_bounds = (
            float(min(l.min() for l in lows)),
            float(max(h.max() for h in highs)),
        )
        obs, _ = self.env.reset(seed=0)
        self.proprio_layout, self.extero_layout = self._layout(obs)
        # Cameras as (name, height, width), sorted by name; empty without image_size.
        self.camera_names = sorted(obs.get("sensor_data", {}).keys()) if image_size else []
        self.cameras = []
        for name in self.camera_names:
            img = self._rgb(obs, name)
            if img.ndim != 3 or img.shape[2] != 3:
                raise ValueError("camera %s of %s gives rgb of shape %s, expected [H, W, 3]" % (name, env_id, img.shape))
            self.cameras.append((name, int(img.shape[0]), int(img.shape[1])))

    def _find_max_steps(self, env_id):
        w = self.env
        while w is not None:
            m = getattr(w, "_max_episode_steps", None)
            if m:
                return int(m)
            w = getattr(w, "env", None)
        from mani_skill.utils.registration import REGISTERED_ENVS

        return int(REGISTERED_ENVS[env_id].max_episode_steps or 0)

    @staticmethod
    def _parts(obs):
        proprio = [(p, v) for p, v in _leaves(obs.get("agent", {}), "agent/") if p.endswith("/qpos")]
        extero = _leaves(obs.get("extra", {}), "extra/")
        return proprio, extero

    def _layout(self, obs):
        proprio, extero = self._parts(obs)
        return (
            [(p, int(_flat_np(v).size)) for p, v in proprio],
            [(p, int(_flat_np(v).size)) for p, v in extero],
        )

    def flatten(self, obs):
        """[proprio..., extero...] as one contiguous float32 array."""
        import numpy as np

        proprio, extero = self._parts(obs)
        parts = [_flat_np(v) for _, v in proprio + extero]
        return np.ascontiguousarray(np.concatenate(parts) if parts else np.zeros(0, np.float32))

    @staticmethod
    def _rgb(obs, name):
        """Camera `name`'s image of env 0 as a uint8 numpy array [H, W, 3]."""
        import numpy as np

        v = obs["sensor_data"][name]["rgb"]
        if hasattr(v, "detach"):
            v = v.detach().cpu().numpy()
        a = np.asarray(v)
        if a.ndim == 4:
            a = a[0]
        return a.astype(np.uint8, copy=False)

    def images(self, obs):
        """Every camera's image concatenated (sorted names) as one contiguous uint8 array;
        None without cameras."""
        import numpy as np

        if not self.cameras:
            return None
        return np.ascontiguousarray(np.concatenate([self._rgb(obs, n).reshape(-1) for n in self.camera_names]))

    @without_autograd
    def reset(self, seed, fresh_scene=False):
        """(state float32 array, images uint8 array or None). With `fresh_scene` the scene is
        rebuilt first (ManiSkill's `reconfigure`), so the episode does not depend on what the
        env simulated before (PhysX carries contact state across resets)."""
        options = {"reconfigure": True} if fresh_scene else None
        obs, _ = self.env.reset(seed=int(seed), options=options)
        return self.flatten(obs), self.images(obs)

    @without_autograd
    def step(self, action_bytes):
        """Step with float32 bytes; returns (obs, reward, terminated, truncated, success,
        elapsed_steps, holding, images or None)."""
        import numpy as np
        import torch

        a = np.frombuffer(action_bytes, dtype=np.float32)
        a = np.clip(a, self.action_bounds[0], self.action_bounds[1])
        if self.action_keys is None:
            action = torch.from_numpy(a.copy()).reshape(1, -1)
        else:
            action, i = {}, 0
            for k, n in zip(self.action_keys, self.action_sizes):
                action[k] = torch.from_numpy(a[i : i + n].copy()).reshape(1, n)
                i += n
        obs, reward, terminated, truncated, info = self.env.step(action)
        scalar = lambda v: _flat_np(v)[0] if hasattr(v, "__len__") or hasattr(v, "detach") else v
        holding = any(bool(scalar(v)) for k, v in info.items() if "grasped" in k)
        success = bool(scalar(info["success"])) if "success" in info else False
        elapsed = int(scalar(info.get("elapsed_steps", 0)))
        return (
            self.flatten(obs),
            float(scalar(reward)),
            bool(scalar(terminated)),
            bool(scalar(truncated)),
            success,
            elapsed,
            holding,
            self.images(obs),
        )

    @without_autograd
    def close(self):
        self.env.close()


# --- Batched simulation (crosta --sim-backend gpu) ------------------------------------------


def cuda_available():
    """Whether torch sees a CUDA device (ManiSkill's physx_cuda needs one)."""
    import torch

    return bool(torch.cuda.is_available())


def _rows(v, n):
    """A batched value as a float32 numpy array [n, size] (on the CPU)."""
    import numpy as np

    if hasattr(v, "detach"):
        v = v.detach().cpu().numpy()
    a = np.asarray(v, dtype=np.float32)
    return a.reshape(n, -1)


def _per_env(v, n, dtype):
    """A per-env info value ([n] tensor, or a scalar for every env) as a numpy array [n]."""
    import numpy as np

    if hasattr(v, "detach"):
        v = v.detach().cpu().numpy()
    a = np.asarray(v).reshape(-1)
    if a.size == 1 and n > 1:
        a = np.repeat(a, n)
    return a.astype(dtype)


class BatchBridge:
    """`num_envs` envs of one task in ONE ManiSkill env (sim_backend "physx_cuda" on a GPU;
    "physx_cpu" with num_envs=1 runs the same code on CPU for tests), state_dict observations
    in `Bridge`'s layout, batched torch tensors, no per-env loop in the step.

    Seeds (ManiSkill's BaseEnv.reset): a reset with `seed=[s]` and `options={"env_idx": [i]}`
    seeds torch with s before initializing just env i, so env i's episode depends on its seed
    only (not on the other envs or their order); a reset of all envs at once with a list of
    seeds would seed torch with the first seed only. So an env whose episode ends is reset
    alone, with its own seed (one reset call per ended episode, not per step).
    """

    @without_autograd
    def __init__(self, env_id, control_mode, max_episode_steps, num_envs, sim_backend):
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers the tasks)

        if sim_backend == "physx_cuda" and not cuda_available():
            raise RuntimeError("--sim-backend gpu needs a CUDA device; torch.cuda.is_available() is False")
        kwargs = dict(
            obs_mode="state_dict",
            control_mode=control_mode,
            sim_backend=sim_backend,
            reward_mode="sparse",
            num_envs=int(num_envs),
        )
        # State observations only: no renderer on the GPU; "cpu" as `Bridge` on the CPU.
        kwargs["render_backend"] = "cpu" if sim_backend == "physx_cpu" else "none"
        if max_episode_steps:
            kwargs["max_episode_steps"] = int(max_episode_steps)
        self.env_id = env_id
        self.num_envs = int(num_envs)
        self.env = gym.make(env_id, **kwargs)
        u = self.env.unwrapped
        self.device = u.device
        self.control_hz = float(u.control_freq)
        self.max_episode_steps = Bridge._find_max_steps(self, env_id)
        space = u.single_action_space
        if hasattr(space, "spaces") and hasattr(space.spaces, "keys"):
            raise ValueError("%s has a Dict action space; batched simulation supports Box actions only" % env_id)
        self.action_dim = int(space.shape[-1])
        self.action_bounds = (float(space.low.min()), float(space.high.max()))
        obs, _ = self.env.reset(seed=0)
        proprio, extero = Bridge._parts(obs)
        n = self.num_envs
        self.proprio_layout = [(p, int(_rows(v, n).shape[1])) for p, v in proprio]
        self.extero_layout = [(p, int(_rows(v, n).shape[1])) for p, v in extero]
        self.cameras = []

    def _flatten(self, obs):
        """[n, proprio... extero...] float32, rows per env."""
        import numpy as np

        proprio, extero = Bridge._parts(obs)
        n = self.num_envs
        parts = [_rows(v, n) for _, v in proprio + extero]
        return np.ascontiguousarray(np.concatenate(parts, axis=1))

    def _reset_one(self, i, seed):
        import torch

        idx = torch.tensor([int(i)], device=self.device)
        obs, _ = self.env.reset(seed=[int(seed)], options={"env_idx": idx})
        return obs

    @without_autograd
    def reset(self, seeds):
        """Resets env i with seeds[i] (each alone, see the class doc); [n, S] float32."""
        obs = None
        for i, s in enumerate(seeds):
            obs = self._reset_one(i, s)
        return self._flatten(obs)

    @without_autograd
    def step(self, action_bytes, next_seeds):
        """Steps every env with float32 bytes [n, A]; resets each env whose episode ended with
        next_seeds[i]. Returns (obs [n, S] after the step, reset rows [k, S] (the first
        observation of each new episode, in env order), reward, terminated, truncated, success,
        elapsed, holding ([n] arrays))."""
        import numpy as np
        import torch

        n = self.num_envs
        a = np.frombuffer(action_bytes, dtype=np.float32).reshape(n, self.action_dim)
        a = np.clip(a, self.action_bounds[0], self.action_bounds[1])
        action = torch.from_numpy(a.copy()).to(self.device)
        obs, reward, terminated, truncated, info = self.env.step(action)
        flat = self._flatten(obs)
        holding = np.zeros(n, dtype=bool)
        for k, v in info.items():
            if "grasped" in k:
                holding |= _per_env(v, n, bool)
        success = _per_env(info["success"], n, bool) if "success" in info else np.zeros(n, dtype=bool)
        elapsed = _per_env(info.get("elapsed_steps", 0), n, np.int64)
        terminated = _per_env(terminated, n, bool)
        truncated = _per_env(truncated, n, bool)
        ended = [i for i in range(n) if terminated[i] or truncated[i]]
        rows = []
        last = None
        for i in ended:
            last = self._reset_one(i, next_seeds[i])
        if last is not None:
            after = self._flatten(last)
            rows = [after[i] for i in ended]
        reset_rows = np.ascontiguousarray(np.stack(rows)) if rows else np.zeros((0, flat.shape[1]), np.float32)
        return (
            flat,
            reset_rows,
            _per_env(reward, n, np.float32),
            terminated,
            truncated,
            success,
            elapsed,
            holding,
        )

    @without_autograd
    def close(self):
        self.env.close()


# --- ManiSkill trajectory files (HDF5 + JSON sidecar) -------------------------------------


def _sidecar(h5_path):
    import json

    base = h5_path[: -len(".h5")] if h5_path.endswith(".h5") else h5_path
    path = base + ".json"
    if not os.path.isfile(path):
        raise FileNotFoundError(
            "%s has no JSON sidecar (expected %s, written next to it by ManiSkill)" % (h5_path, path)
        )
    with open(path) as f:
        return json.load(f)


def h5_info(h5_path):
    """(env_id, control_mode, max_episode_steps or 0, episode count) of a trajectory file."""
    meta = _sidecar(h5_path)
    info = meta.get("env_info", {})
    kwargs = info.get("env_kwargs", {})
    episodes = meta.get("episodes", [])
    mode = kwargs.get("control_mode") or (episodes[0].get("control_mode") if episodes else None)
    return (
        str(info["env_id"]),
        str(mode),
        int(info.get("max_episode_steps") or kwargs.get("max_episode_steps") or 0),
        len(episodes),
    )


def _batch(x):
    """Adds a batch dim of 1 to every array of a nested dict."""
    import numpy as np

    if hasattr(x, "keys"):
        return {k: _batch(x[k]) for k in x.keys()}
    return np.asarray(x)[None]


@without_autograd
def import_episode(bridge, h5_path, index):
    """Episode `index` of a trajectory file as (seed, success, obs[T, P+E], actions[T, A]):
    the env is reset with the episode's seed (scene randomization, e.g. PegInsertionSide's peg
    size) and set to each recorded env state, so observations follow our layout whatever
    obs_mode the file was recorded with."""
    import h5py
    import numpy as np

    meta = _sidecar(h5_path)
    ep = meta["episodes"][index]
    seed = ep.get("episode_seed", ep.get("reset_kwargs", {}).get("seed", 0))
    if isinstance(seed, list):
        seed = seed[0]
    u = bridge.env.unwrapped
    with h5py.File(h5_path, "r") as f:
        key = "traj_%d" % ep["episode_id"]
        if key not in f:
            raise KeyError("%s has no group %s (episode %d of its JSON)" % (h5_path, key, index))
        g = f[key]
        actions = np.asarray(g["actions"], dtype=np.float32)
        if actions.ndim != 2 or actions.shape[1] != bridge.action_dim:
            raise ValueError(
                "%s/%s: actions have shape %s, expected [T, %d]"
                % (h5_path, key, actions.shape, bridge.action_dim)
            )
        if "env_states" not in g:
            raise KeyError("%s/%s has no env_states (record with RecordEpisode's default record_env_state=True)" % (h5_path, key))

        def load(x):
            return {k: load(x[k]) for k in x.keys()} if hasattr(x, "keys") else np.asarray(x)

        states = load(g["env_states"])
        success = bool(np.asarray(g["success"])[-1]) if "success" in g else bool(ep.get("success", False))
    bridge.env.reset(seed=int(seed))

    def at(x, t):
        return {k: at(v, t) for k, v in x.items()} if isinstance(x, dict) else x[t]

    obs = []
    for t in range(actions.shape[0]):
        u.set_state_dict(_batch(at(states, t)))
        obs.append(bridge.flatten(u.get_obs()))
    return int(seed), success, np.ascontiguousarray(np.stack(obs)), np.ascontiguousarray(actions)
