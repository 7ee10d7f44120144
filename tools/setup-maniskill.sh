#!/usr/bin/env bash
# Creates (idempotently) the Python virtualenv that crosta uses for ManiSkill 3, the PyTorch
# twin and the PyTorch side-by-side benchmarks.
#
#   tools/setup-maniskill.sh [--venv DIR] [--cpu-render]
#
# Location: --venv DIR, else $CROSTA_VENV, else $HOME/.cache/crosta/maniskill-venv.
# The interpreter that creates the venv is $CROSTA_PYTHON, else `python3` on PATH; the same one
# must be used to build the pyo3 bridge (see README).
# A stamp file records what was installed; a second run with the same pins does nothing.
set -euo pipefail

VENV="${CROSTA_VENV:-$HOME/.cache/crosta/maniskill-venv}"
CPU_RENDER=0
while [ $# -gt 0 ]; do
  case "$1" in
    --venv) VENV="$2"; shift 2 ;;
    --cpu-render) CPU_RENDER=1; shift ;;
    -h|--help) sed -n '2,11p' "$0"; exit 0 ;;
    *) echo "setup-maniskill.sh: unknown argument '$1' (expected --venv DIR or --cpu-render)" >&2; exit 2 ;;
  esac
done

PY="${CROSTA_PYTHON:-python3}"
# Pins: DESIGN.md §7 (mplib 0.1.1 needs numpy<2).
PINS=("mani-skill==3.0.1" "numpy<2" "safetensors" "torch")
STAMP="$VENV/.crosta-setup-stamp"
WANT="pins=${PINS[*]}"

if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$WANT" ] && "$VENV/bin/python" -c "import torch, safetensors" 2>/dev/null; then
  echo "setup-maniskill: venv at $VENV is up to date"
else
  if [ ! -x "$VENV/bin/python" ]; then
    echo "setup-maniskill: creating venv at $VENV"
    mkdir -p "$(dirname "$VENV")"
    "$PY" -m venv "$VENV"
  fi
  "$VENV/bin/python" -m pip install --upgrade --quiet pip
  echo "setup-maniskill: installing ${PINS[*]} (first time: several GB, several minutes)"
  "$VENV/bin/python" -m pip install --quiet "${PINS[@]}"
  echo "$WANT" > "$STAMP"
fi

if [ "$CPU_RENDER" = 1 ]; then
  echo "setup-maniskill: --cpu-render is not implemented yet (see issue: ManiSkill bridge)" >&2
  exit 3
fi
echo "setup-maniskill: ok ($VENV)"
