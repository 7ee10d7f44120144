#!/usr/bin/env bash
# The project's test command (README): makes sure the ManiSkill/PyTorch virtualenv exists
# (tools/setup-maniskill.sh, idempotent: a no-op when it is already set up), then runs the
# workspace tests — which include the PyTorch-twin equality tests — and the real-ManiSkill tests.
# Set CROSTA_SKIP_VENV_SETUP=1 to run only the Rust tests on a machine without network access
# (the Python-backed tests then skip themselves and say so).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${CROSTA_VENV:-$HOME/.cache/crosta/maniskill-venv}"
if [ "${CROSTA_SKIP_VENV_SETUP:-0}" != "1" ]; then
  tools/setup-maniskill.sh
fi
cargo test --workspace
if [ -x "$VENV/bin/python" ]; then
  cargo test -p crosta-sim --features maniskill maniskill
else
  echo "test.sh: no ManiSkill venv at $VENV; skipped the ManiSkill tests" >&2
fi
