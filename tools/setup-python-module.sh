#!/usr/bin/env bash
# Builds and installs (idempotently) the `crosta` Python extension module (python/, pyo3 +
# maturin) into the crosta virtualenv, so `import crosta` works there.
#
#   tools/setup-python-module.sh [--venv DIR]
#
# Location: --venv DIR, else $CROSTA_VENV, else $HOME/.cache/crosta/maniskill-venv (made by
# tools/setup-maniskill.sh; it must exist and have numpy). Installs the pinned maturin into the
# venv, then `pip install --no-build-isolation ./python` (a release build in the workspace's
# target/, so the crates the `crosta` binary already built are reused where their features
# match). A stamp records a hash of the module's sources (python/, core/, autograd/, models/,
# ui/, the Cargo files): a second run with nothing changed does nothing.
# A wheel instead: `maturin build --release -m python/Cargo.toml` (written to target/wheels/).
set -euo pipefail
cd "$(dirname "$0")/.."

VENV="${CROSTA_VENV:-$HOME/.cache/crosta/maniskill-venv}"
while [ $# -gt 0 ]; do
  case "$1" in
    --venv) VENV="$2"; shift 2 ;;
    -h|--help) sed -n '2,13p' "$0"; exit 0 ;;
    *) echo "setup-python-module.sh: unknown argument '$1' (expected --venv DIR)" >&2; exit 2 ;;
  esac
done
PY="$VENV/bin/python"
if [ ! -x "$PY" ]; then
  echo "setup-python-module.sh: no venv python at $PY (run tools/setup-maniskill.sh first)" >&2
  exit 1
fi

MATURIN_PIN="maturin==1.16.0"
if [ "$("$PY" -m pip show maturin 2>/dev/null | sed -n 's/^Version: //p')" != "${MATURIN_PIN#maturin==}" ]; then
  echo "setup-python-module: installing $MATURIN_PIN into $VENV"
  "$PY" -m pip install --quiet "$MATURIN_PIN"
fi

STAMP="$VENV/.crosta-python-module-stamp"
WANT="$MATURIN_PIN $(find python/src python/Cargo.toml python/pyproject.toml core autograd models ui \
  Cargo.toml Cargo.lock -type f \( -name '*.rs' -o -name '*.toml' -o -name 'Cargo.lock' \) \
  -not -path '*/target/*' -print0 | sort -z | xargs -0 sha256sum | sha256sum | cut -d' ' -f1)"
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$WANT" ] && "$PY" -c "import crosta" 2>/dev/null; then
  echo "setup-python-module: crosta module in $VENV is up to date"
  exit 0
fi
echo "setup-python-module: building and installing the crosta module into $VENV (release build)"
PATH="$VENV/bin:$PATH" "$PY" -m pip install --quiet --no-build-isolation --no-deps --force-reinstall ./python
"$PY" -c "import crosta; crosta.Policy" # the module loads
echo "$WANT" > "$STAMP"
echo "setup-python-module: installed $("$PY" -c 'import crosta; print(crosta.__file__)')"
