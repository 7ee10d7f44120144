#!/usr/bin/env bash
# The project's test command (README): makes sure the ManiSkill/PyTorch virtualenv exists
# (tools/setup-maniskill.sh, idempotent: a no-op when it is already set up) together with the
# CPU-render runtime for camera observations (--cpu-render: ~70 s and 64 MB the first time),
# then builds the `crosta` Python module into the venv (tools/setup-python-module.sh) and runs
# the workspace tests — which include the PyTorch-twin equality tests and the
# torchrun/DDP training test (tools/tests/torch_train.rs, ~1-2 min) — and the real-ManiSkill
# tests. If only the --cpu-render part fails (e.g. no Debian archive reachable), the venv is
# still set up and the camera test skips itself, saying why.
# Set CROSTA_SKIP_VENV_SETUP=1 to run only the Rust tests on a machine without network access
# (the Python-backed tests then skip themselves and say so).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${CROSTA_VENV:-$HOME/.cache/crosta/maniskill-venv}"
if [ "${CROSTA_SKIP_VENV_SETUP:-0}" != "1" ]; then
  if ! tools/setup-maniskill.sh --cpu-render; then
    echo "test.sh: tools/setup-maniskill.sh --cpu-render failed; setting up without camera rendering" >&2
    tools/setup-maniskill.sh
  fi
fi
# The `crosta` Python module (python/) into the venv (idempotent; tools/setup-python-module.sh);
# once installed, its test (tools/tests/python_module.rs) must run, not skip.
if [ "${CROSTA_SKIP_VENV_SETUP:-0}" != "1" ] && [ -x "$VENV/bin/python" ]; then
  tools/setup-python-module.sh --venv "$VENV"
  export CROSTA_REQUIRE_PYTHON_MODULE=1
fi
cargo test --workspace
if [ -x "$VENV/bin/python" ]; then
  # The real-ManiSkill tests, worker processes included (sim-bridge/src/maniskill/worker_tests.rs:
  # vector stepping and collection over 2 workers, a worker killed with kill -9 mid-run survived
  # (its episode reported failed / redone), byte-identical datasets for 1, 2 and 3 workers).
  cargo test -p crosta-sim --features maniskill maniskill
else
  echo "test.sh: no ManiSkill venv at $VENV; skipped the ManiSkill tests" >&2
fi
