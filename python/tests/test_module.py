"""The `crosta` extension module against crosta's Rust step (run by tools/tests/python_module.rs).

    python python/tests/test_module.py DIR

DIR holds, per case (`state`: a normalized sta on state observations; `image`: an sta with one
camera), the checkpoint `<case>.safetensors` and `<case>-case.safetensors`: inputs `[T, B, ...]`
and the actions crosta's own Rust step took on them (cached f32 / bf16 / int8, exact f32).
Checks: the module's actions equal them (ACTION_TOL), bf16 / int8 also within their stated
tolerance of f32, converted inputs (float64, non-contiguous views, lists) give the same actions,
and every bad input raises ValueError naming the key and the expected shape.
Plain script (no pytest needed); exits non-zero on the first failure.
"""

import sys
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file

import crosta

# The same Rust step on the same inputs: only thread-count-dependent summation order differs.
ACTION_TOL = 1e-6
# The documented reduced-precision tolerances vs f32 (EpisodeState::with_bf16_weights /
# with_int8_weights): 5e-3 * (1 + max|a|) and 1e-2 * (1 + max|a|).
REL_TOL = {"bf16": 5e-3, "int8": 1e-2}


def check(cond, msg):
    if not cond:
        print(f"FAIL: {msg}")
        sys.exit(1)


def obs_at(case, t, n_cams):
    o = {
        "proprio": case["proprio"][t],
        "extero_present": case["extero_present"][t].astype(bool),
        "episode_start": case["episode_start"][t].astype(bool),
    }
    if "extero" in case:
        o["extero"] = case["extero"][t]
    if n_cams:
        o["rgb"] = [case[f"rgb{c}"][t] for c in range(n_cams)]
    return o


def run(policy, case, n_cams, convert=lambda o: o):
    steps = case["proprio"].shape[0]
    b = case["proprio"].shape[1]
    state = policy.new_state(b)
    ys = []
    for t in range(steps):
        o = convert({k: np.ascontiguousarray(v) if isinstance(v, np.ndarray) else v
                     for k, v in obs_at(case, t, n_cams).items()})
        y = policy.step(state, o)
        check(isinstance(y, np.ndarray) and y.dtype == np.float32, f"step returns {type(y)}")
        check(y.shape == (b, case["actions_f32"].shape[2]), f"action shape {y.shape}")
        ys.append(y)
    return np.stack(ys), state


def max_diff(a, b):
    return float(np.max(np.abs(a - b)))


def check_case(d, name):
    ckpt = d / f"{name}.safetensors"
    case = load_file(str(d / f"{name}-case.safetensors"))
    f32 = crosta.Policy.load(ckpt)
    n_cams = len(f32.spec["cameras"])
    check(f32.config["arch"] == "sta", f"config {f32.config}")
    check(f32.spec["action_dim"] == case["actions_f32"].shape[2], f"spec {f32.spec}")
    ref = case["actions_f32"]
    scale = 1.0 + float(np.max(np.abs(ref)))

    y, state = run(f32, case, n_cams)
    diff = max_diff(y, ref)
    check(diff <= ACTION_TOL, f"{name} cached f32: max |module - crosta| = {diff:.3g}")
    print(f"{name} cached f32: max |module - crosta| = {diff:.3g} over {y.shape}")
    check(state.steps == [ref.shape[0], 4, ref.shape[0]], f"{name} steps {state.steps}")

    for fmt in ("bf16", "int8"):
        p = crosta.Policy.load(ckpt, **{fmt: True})
        check(p.weights == fmt, f"weights {p.weights}")
        y, _ = run(p, case, n_cams)
        diff = max_diff(y, case[f"actions_{fmt}"])
        check(diff <= ACTION_TOL, f"{name} {fmt}: max |module - crosta {fmt}| = {diff:.3g}")
        vs_f32 = max_diff(y, ref)
        check(vs_f32 <= REL_TOL[fmt] * scale,
              f"{name} {fmt}: max |{fmt} - f32| = {vs_f32:.3g} > {REL_TOL[fmt]} * {scale:.3g}")
        print(f"{name} {fmt}: max |module - crosta| = {diff:.3g}, vs f32 {vs_f32:.3g} "
              f"(tolerance {REL_TOL[fmt] * scale:.3g})")

    exact = crosta.Policy.load(str(ckpt), step_mode="exact")
    y, _ = run(exact, case, n_cams)
    diff = max_diff(y, case["actions_exact"])
    check(diff <= ACTION_TOL, f"{name} exact: max |module - crosta| = {diff:.3g}")
    print(f"{name} exact f32: max |module - crosta| = {diff:.3g}")

    # Converted inputs: float64, Fortran-order / strided views, Python lists, tuples of images.
    def converted(o):
        o = dict(o)
        o["proprio"] = o["proprio"].astype(np.float64)
        if "extero" in o:
            wide = np.zeros((o["extero"].shape[0], 2 * o["extero"].shape[1]), np.float32)
            wide[:, ::2] = o["extero"]
            o["extero"] = wide[:, ::2]  # a strided view
        o["episode_start"] = list(map(bool, o["episode_start"]))
        if "rgb" in o:
            o["rgb"] = tuple(np.asfortranarray(x) for x in o["rgb"])
        return o

    y, _ = run(f32, case, n_cams, converted)
    diff = max_diff(y, ref)
    check(diff <= ACTION_TOL, f"{name} converted inputs: max diff {diff:.3g}")
    print(f"{name} converted inputs (float64, strided, lists): max diff {diff:.3g}")
    return f32, case, n_cams


def expect_error(exc, fn, *needles):
    try:
        fn()
    except exc as e:
        msg = str(e)
        for n in needles:
            check(n in msg, f"{exc.__name__} message {msg!r} lacks {n!r}")
        print(f"  {exc.__name__}: {msg}")
        return
    except Exception as e:  # noqa: BLE001 - any other type is a failure
        check(False, f"expected {exc.__name__} containing {needles}, got {type(e).__name__}: {e}")
    check(False, f"expected {exc.__name__} containing {needles}, nothing raised")


def check_bad_inputs(d, policy, case, n_cams, image_policy, image_case):
    print("bad inputs:")
    state = policy.new_state(3)
    good = obs_at(case, 0, 0)
    p, e = good["proprio"].shape[1], good["extero"].shape[1]

    def step(**change):
        o = dict(good)
        for k, v in change.items():
            if v is None:
                del o[k]
            else:
                o[k] = v
        return lambda: policy.step(state, o)

    expect_error(ValueError, step(proprio=None), 'obs["proprio"] is missing', f"[3, {p}]")
    expect_error(ValueError, step(proprio=np.zeros((3, p + 1), np.float32)),
                 'obs["proprio"]', f"[B, P] = [3, {p}]", f"got shape [3, {p + 1}]")
    expect_error(ValueError, step(extero=np.zeros((2, e), np.float32)),
                 'obs["extero"]', f"[B, E] = [3, {e}]", f"got shape [2, {e}]")
    expect_error(ValueError, step(extero=None), 'obs["extero"] is missing')
    expect_error(ValueError, step(proprio=np.zeros((3, p), np.complex64)),
                 'obs["proprio"]', "float32", "got dtype complex64")
    expect_error(ValueError, step(proprio="abc"), 'obs["proprio"]', "got dtype")
    expect_error(ValueError, step(episode_start=np.zeros(3, np.int64)),
                 'obs["episode_start"]', "bool array of shape [B] = [3]", "got dtype int64")
    expect_error(ValueError, step(extero_present=np.ones(4, bool)),
                 'obs["extero_present"]', "[B] = [3]", "got shape [4]")
    expect_error(ValueError, step(extro=np.zeros(3)), 'unknown key "extro"', "proprio, extero")
    expect_error(ValueError, step(rgb=[np.zeros((3, 8, 8, 3), np.uint8)]),
                 'obs["rgb"]', "list of 0 uint8 arrays", "got 1 arrays")
    expect_error(ValueError, lambda: policy.step(state, [good["proprio"]]), "obs: expected a dict")
    other = crosta.Policy.load(d / "state.safetensors")
    expect_error(ValueError, lambda: other.step(state, good), "another Policy")
    expect_error(ValueError, lambda: policy.new_state(0), "num_envs")
    expect_error(ValueError, lambda: policy.new_state(1, history=99), "history")

    # Images: wrong dtype, wrong size, missing list.
    istate = image_policy.new_state(3)
    igood = obs_at(image_case, 0, n_cams=1)
    h, w = igood["rgb"][0].shape[1:3]
    ibad = lambda **ch: (lambda: image_policy.step(istate, {**igood, **ch}))  # noqa: E731
    expect_error(ValueError, ibad(rgb=[igood["rgb"][0].astype(np.float32)]),
                 'obs["rgb"][0] (camera "hand")', f"uint8 array of shape [B, H, W, 3] = [3, {h}, {w}, 3]",
                 "got dtype float32")
    expect_error(ValueError, ibad(rgb=[igood["rgb"][0][:, :-1]]),
                 'obs["rgb"][0]', f"got shape [3, {h - 1}, {w}, 3]")
    expect_error(ValueError, ibad(rgb=igood["rgb"][0]), 'obs["rgb"]: expected a list of 1')
    expect_error(ValueError, ibad(extero=np.zeros((3, 2), np.float32)),
                 "no exteroceptive input")

    # Loading.
    expect_error(FileNotFoundError, lambda: crosta.Policy.load(d / "missing.safetensors"),
                 "missing.safetensors", "not found")
    junk = d / "junk.safetensors"
    junk.write_bytes(b"not a checkpoint")
    expect_error(ValueError, lambda: crosta.Policy.load(junk), "junk.safetensors")
    expect_error(ValueError, lambda: crosta.Policy.load(d / "state.safetensors", bf16=True,
                                                        step_mode="exact"), "cached")
    expect_error(ValueError, lambda: crosta.Policy.load(d / "state.safetensors", step_mode="fast"),
                 "step_mode")
    # The state is still usable after all the rejected steps.
    y = policy.step(state, good)
    check(y.shape == (3, case["actions_f32"].shape[2]), "step after errors")


def main():
    if len(sys.argv) != 2:
        print("usage: test_module.py DIR", file=sys.stderr)
        sys.exit(2)
    d = Path(sys.argv[1])
    print(f"crosta module {crosta.__version__} from {crosta.__file__}")
    policy, case, _ = check_case(d, "state")
    image_policy, image_case, _ = check_case(d, "image")
    check_bad_inputs(d, policy, case, 0, image_policy, image_case)
    print("all checks passed")


if __name__ == "__main__":
    main()
