"""crosta's ManiSkill worker process: the venv's own python runs this file and holds a few
ManiSkill envs (each a `Bridge` of maniskill_bridge.py, physx_cpu, one env per gym.make); the
crosta binary drives it over stdin/stdout (sim-bridge/src/maniskill/worker.rs).

Framing, both directions: 8 bytes little-endian (header length, blob length), a UTF-8 JSON
header, then a raw blob. Actions and observations travel in the blob as one contiguous float32
array per message (states of every env of the message, then their camera images as uint8), so
no array is pickled. A reply header either has the command's fields or `"error"` with the last
lines of a Python traceback; an exception inside one env's step is reported for that env only
(the env is rebuilt and reset), so the other envs of the worker carry on.

stdout is the protocol channel: at start-up fd 1 is duplicated for the protocol and then
pointed at stderr, so whatever ManiSkill or SAPIEN print cannot corrupt a message.

Usage: python maniskill_worker.py <dir with maniskill_bridge.py and the expert modules>
                                  <site-packages> [<vulkan dir>]
"""

import importlib.util
import json
import os
import struct
import sys
import time
import traceback

TRACEBACK_LINES = 8


def _load(src_dir, file_name, module_name):
    """Loads src_dir/file_name as module `module_name` (registered in sys.modules, so the
    expert modules can import each other by their crosta_* names)."""
    spec = importlib.util.spec_from_file_location(module_name, os.path.join(src_dir, file_name))
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    spec.loader.exec_module(module)
    return module


def _tail(exc):
    lines = [l for l in "".join(traceback.format_exception(exc)).splitlines() if l.strip()]
    return "\n".join(lines[-TRACEBACK_LINES:])


def _hang_hook(path):
    """Tests: True (once) when `path` (CROSTA_WORKER_TEST_HANG_FILE) names this process's pid;
    the file is removed, so a restarted worker does not hang again."""
    try:
        with open(path) as f:
            if f.read().strip() != str(os.getpid()):
                return False
        os.remove(path)
        return True
    except OSError:
        return False


def _read_exact(f, n):
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        k = f.readinto(view[got:])
        if not k:
            return None
        got += k
    return bytes(buf)


def read_msg(f):
    head = _read_exact(f, 8)
    if head is None:
        return None, None
    hlen, blen = struct.unpack("<II", head)
    header = json.loads(_read_exact(f, hlen).decode())
    blob = _read_exact(f, blen) if blen else b""
    return header, blob


def write_msg(f, header, blob=b""):
    h = json.dumps(header).encode()
    f.write(struct.pack("<II", len(h), len(blob)) + h)
    if blob:
        f.write(blob)
    f.flush()


class Worker:
    """The envs of this process and, for collection, one expert per env."""

    def __init__(self, src_dir):
        self.src_dir = src_dir
        self.bridge_mod = sys.modules["crosta_maniskill_bridge"]
        self.envs = []
        self.experts = {}
        self.make_args = None
        self.expert_mod = None

    def _new_env(self):
        return self.bridge_mod.Bridge(*self.make_args)

    def make(self, h):
        import numpy as np  # noqa: F401

        self.make_args = (h["env_id"], h["control_mode"], h.get("max_episode_steps"), h.get("image_size"))
        self.envs = [self._new_env() for _ in range(int(h["count"]))]
        b = self.envs[0]
        return dict(
            pid=os.getpid(),
            control_hz=b.control_hz,
            max_episode_steps=b.max_episode_steps,
            action_dim=b.action_dim,
            proprio_layout=b.proprio_layout,
            extero_layout=b.extero_layout,
            cameras=b.cameras,
            startup_cpu_s=time.process_time(),  # imports and env creation (parent's profile)
        ), b""

    def _rebuild(self, i):
        try:
            self.envs[i].close()
        except Exception:  # the old env may be what failed
            pass
        self.envs[i] = self._new_env()
        if i in self.experts:
            self.experts[i] = self.expert_mod.make_expert(self.envs[i])

    @staticmethod
    def _pack(states, images):
        import numpy as np

        blob = np.concatenate(states).astype(np.float32).tobytes() if states else b""
        imgs = [im for im in images if im is not None]
        if imgs:
            blob += np.concatenate(imgs).tobytes()
        return blob

    def reset(self, h):
        """Resets envs `envs` with `seeds` (with `fresh_scene`: the scene rebuilt first, and
        the expert with it); blob = their states, then their images."""
        states, images = [], []
        fresh = bool(h.get("fresh_scene"))
        for i, s in zip(h["envs"], h["seeds"]):
            st, im = self.envs[i].reset(int(s), fresh)
            if i in self.experts:
                if fresh:
                    self.experts[i] = self.expert_mod.make_expert(self.envs[i])
                self.experts[i].reset()
            states.append(st)
            images.append(im)
        return {}, self._pack(states, images)

    def step(self, h, blob):
        """Steps envs `envs` with the float32 actions of the blob. With `next_seeds`, an env
        whose episode ended (or raised) is reset with its next seed and its first observation
        follows its last one. A Python exception in one env rebuilds that env and reports the
        traceback's tail as that env's `error` (a terminated, failed step)."""
        import numpy as np

        envs, next_seeds = h["envs"], h.get("next_seeds")
        a_dim = self.envs[0].action_dim
        actions = np.frombuffer(blob, dtype=np.float32).reshape(len(envs), a_dim)
        results, states, images = [], [], []
        reset_s = 0.0
        for k, i in enumerate(envs):
            b = self.envs[i]
            error = None
            try:
                obs, rew, term, trunc, succ, elapsed, holding, img = b.step(actions[k].tobytes())
            except Exception as e:  # reported per env, the env rebuilt
                error = _tail(e)
                sys.stderr.write("ManiSkill worker %d, env %d: %s\n" % (os.getpid(), i, error))
                self._rebuild(i)
                b = self.envs[i]
                obs, img = np.zeros(sum(n for _, n in b.proprio_layout + b.extero_layout), np.float32), None
                if b.cameras:
                    img = np.zeros(sum(hh * ww * 3 for _, hh, ww in b.cameras), np.uint8)
                rew, term, trunc, succ, elapsed, holding = 0.0, True, False, False, 0, False
            states.append(obs)
            images.append(img)
            reset = next_seeds is not None and (term or trunc)
            if reset:
                t0 = time.perf_counter()
                st, im = b.reset(int(next_seeds[k]))
                reset_s += time.perf_counter() - t0
                states.append(st)
                images.append(im)
            results.append([rew, term, trunc, succ, elapsed, holding, reset, error])
        return {"results": results, "reset_s": reset_s}, self._pack(states, images)

    def expert_make(self, h):
        if self.expert_mod is None:
            self.expert_mod = _load(self.src_dir, "maniskill_expert.py", "crosta_maniskill_expert")
            for file_name in sorted(os.listdir(self.src_dir)):
                if file_name.startswith("maniskill_expert_") and file_name.endswith(".py"):
                    _load(self.src_dir, file_name, "crosta_" + file_name[: -len(".py")])
        i = int(h["env"])
        self.experts[i] = self.expert_mod.make_expert(self.envs[i])
        return {}, b""

    def expert_act(self, h):
        """The expert's action (blob, float32) and flags for env `env`'s current state."""
        import numpy as np

        e = self.experts[int(h["env"])]
        action, flags = e.act(float(h["dx"]), float(h["dy"]), float(h["dtheta"]), h["target"])
        a = np.ascontiguousarray(np.asarray(action, dtype=np.float32).reshape(-1))
        return {"flags": [bool(flags[0]), bool(flags[1]), bool(flags[2]), int(flags[3])]}, a.tobytes()

    def rebuild(self, h):
        self._rebuild(int(h["env"]))
        return {}, b""


def main():
    src_dir, site_packages = sys.argv[1], sys.argv[2]
    vulkan = sys.argv[3] if len(sys.argv) > 3 and sys.argv[3] else None
    proto_out = os.fdopen(os.dup(1), "wb", buffering=0)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    proto_in = sys.stdin.buffer
    bridge = _load(src_dir, "maniskill_bridge.py", "crosta_maniskill_bridge")
    bridge.activate_venv(site_packages, vulkan)
    import torch

    torch.set_num_threads(1)  # one core per worker: the pool is the parallelism
    worker = Worker(src_dir)
    hang_file = os.environ.get("CROSTA_WORKER_TEST_HANG_FILE")
    while True:
        header, blob = read_msg(proto_in)
        if header is None:
            return
        started, started_cpu = time.perf_counter(), time.process_time()
        cmd = header.get("cmd")
        try:
            if hang_file and cmd == "step" and _hang_hook(hang_file):
                time.sleep(1e6)  # tests: a worker that neither answers nor dies
            if cmd == "step":
                out, data = worker.step(header, blob)
            elif cmd in ("make", "reset", "expert_make", "expert_act", "rebuild"):
                out, data = getattr(worker, cmd)(header)
            elif cmd == "exit":
                write_msg(proto_out, {})
                return
            elif cmd == "crash":  # tests: a worker that dies mid-run
                os._exit(int(header.get("code", 3)))
            else:
                raise ValueError("unknown worker command %r" % (cmd,))
        except Exception as e:
            out, data = {"error": _tail(e)}, b""
        # For the parent's profile (CROSTA_WORKER_PROFILE): wall and CPU time of this command.
        out["busy_s"] = time.perf_counter() - started
        out["cpu_s"] = time.process_time() - started_cpu
        write_msg(proto_out, out, data)


if __name__ == "__main__":
    main()
