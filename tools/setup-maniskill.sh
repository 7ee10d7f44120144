#!/usr/bin/env bash
# Creates (idempotently) the Python virtualenv that crosta uses for ManiSkill 3, the PyTorch
# twin and the PyTorch side-by-side benchmarks.
#
#   tools/setup-maniskill.sh [--venv DIR] [--cpu-render]
#
# --cpu-render also installs a software-Vulkan runtime for camera observations into a private
# prefix ($CROSTA_CPU_RENDER_PREFIX, default `maniskill-cpu-render` next to the venv).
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
    -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
    *) echo "setup-maniskill.sh: unknown argument '$1' (expected --venv DIR or --cpu-render)" >&2; exit 2 ;;
  esac
done

PY="${CROSTA_PYTHON:-python3}"
# Pins: docs/maniskill.md §3 (mplib 0.1.1 needs numpy<2).
# h5py: `crosta dataset import-maniskill` (also a mani-skill dependency; pinned here explicitly).
# onnxruntime + onnx: `crosta bench policy --impls ort` (torch.onnx.export needs onnx; ml_dtypes
# 0.5.4 is the newest onnx 1.23 accepts that still runs on numpy<2, a newer one pulls numpy 2).
PINS=("mani-skill==3.0.1" "numpy<2" "safetensors" "torch" "h5py" "onnxruntime==1.32.0" "onnx==1.23.2" "ml_dtypes==0.5.4")
STAMP="$VENV/.crosta-setup-stamp"
WANT="pins=${PINS[*]}"

if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$WANT" ] && "$VENV/bin/python" -c "import torch, safetensors, h5py, onnxruntime, onnx" 2>/dev/null; then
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

# --- Vulkan for SAPIEN on CPU -----------------------------------------------------------------
# SAPIEN creates a Vulkan render system even for state observations, and needs a device with
# descriptorBindingPartiallyBound + VK_EXT_extended_dynamic_state. Debian 12's lavapipe (Mesa
# 22.3) lacks the former; bookworm-backports' (Mesa 25.0) has it. So: bookworm's
# mesa-vulkan-drivers + libvulkan1 through apt (they bring lavapipe's libraries, e.g. libLLVM-15),
# then, only if that driver is not enough, backports' lavapipe + libdrm extracted into
# $VENV/vulkan with a private apt state (the system's apt config untouched). crosta's bridge
# points VK_ICD_FILENAMES at $VENV/vulkan/lvp_icd.json and preloads the libraries listed in
# $VENV/vulkan/preload.txt; outside crosta do the same (see sim-bridge/python/maniskill_bridge.py).
VKDIR="$VENV/vulkan"
VK_WANT="vulkan=state-v1"

have_pkgs() {
  for p in "$@"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || return 1
  done
}

# Creates a StackCube-v1 env on CPU; $1 = vulkan dir to use, or empty for the system driver.
smoke_test() {
  CROSTA_VKDIR="$1" "$VENV/bin/python" - <<'PY' >/dev/null 2>&1
import ctypes, os
d = os.environ.get("CROSTA_VKDIR")
if d:
    os.environ["VK_ICD_FILENAMES"] = os.path.join(d, "lvp_icd.json")
    for lib in open(os.path.join(d, "preload.txt")).read().split():
        ctypes.CDLL(os.path.join(d, lib), mode=ctypes.RTLD_GLOBAL)
import gymnasium as gym, mani_skill.envs
e = gym.make("StackCube-v1", obs_mode="state_dict", control_mode="pd_joint_delta_pos",
             sim_backend="physx_cpu", render_backend="cpu")
e.reset(seed=0); e.step(e.action_space.sample()); e.close()
PY
}

if [ -f "$VKDIR/.stamp" ] && [ "$(cat "$VKDIR/.stamp")" = "$VK_WANT" ]; then
  echo "setup-maniskill: Vulkan for CPU rendering already set up"
else
  if ! have_pkgs mesa-vulkan-drivers libvulkan1; then
    if [ "$(id -u)" != 0 ]; then
      echo "setup-maniskill: need root to apt-get install mesa-vulkan-drivers libvulkan1 (or install them and rerun)" >&2
      exit 4
    fi
    echo "setup-maniskill: apt-get install mesa-vulkan-drivers libvulkan1"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends mesa-vulkan-drivers libvulkan1 >/dev/null
  fi
  rm -rf "$VKDIR"
  if smoke_test ""; then
    echo "setup-maniskill: the system's Vulkan driver works for ManiSkill on CPU"
    mkdir -p "$VKDIR"
  else
    . /etc/os-release
    if [ "${VERSION_CODENAME:-}" != bookworm ]; then
      echo "setup-maniskill: the system's lavapipe cannot run SAPIEN and no fix is known for ${PRETTY_NAME:-this OS}" >&2
      exit 5
    fi
    echo "setup-maniskill: installing lavapipe from bookworm-backports into $VKDIR"
    APT="$VKDIR/apt"
    mkdir -p "$APT/state/lists/partial" "$APT/cache/archives/partial" "$APT/deb" "$APT/root" "$VKDIR/lib"
    echo "deb [signed-by=/usr/share/keyrings/debian-archive-keyring.gpg] http://deb.debian.org/debian bookworm-backports main" > "$APT/sources.list"
    OPTS=(-o "Dir::State=$APT/state" -o "Dir::State::status=/var/lib/dpkg/status" -o "Dir::Cache=$APT/cache"
          -o "Dir::Etc::SourceList=$APT/sources.list" -o "Dir::Etc::SourceParts=/nonexistent" -o "APT::Sandbox::User=root")
    apt-get "${OPTS[@]}" update -qq
    (cd "$APT/deb" && apt-get "${OPTS[@]}" download -qq mesa-vulkan-drivers/bookworm-backports libdrm2/bookworm-backports)
    for deb in "$APT/deb"/*.deb; do dpkg -x "$deb" "$APT/root"; done
    LVP="$(find "$APT/root" -name libvulkan_lvp.so | head -n1)"
    DRM="$(find "$APT/root" -name 'libdrm.so.2' | head -n1)"
    [ -n "$LVP" ] && [ -n "$DRM" ] || { echo "setup-maniskill: backports lavapipe not found in the downloaded packages" >&2; exit 5; }
    cp -L "$LVP" "$DRM" "$VKDIR/lib/"
    printf '{"ICD": {"api_version": "1.3.0", "library_path": "%s"}, "file_format_version": "1.0.0"}\n' "$VKDIR/lib/libvulkan_lvp.so" > "$VKDIR/lvp_icd.json"
    echo "lib/libdrm.so.2" > "$VKDIR/preload.txt"
    rm -rf "$APT"
    if ! smoke_test "$VKDIR"; then
      echo "setup-maniskill: ManiSkill still fails to create StackCube-v1 with $VKDIR; see docs/maniskill.md §3" >&2
      exit 5
    fi
  fi
  echo "$VK_WANT" > "$VKDIR/.stamp"
fi

# --- --cpu-render: software Vulkan for camera observations (docs/maniskill.md §4) --------------
# Camera rendering on CPU needs a lavapipe with VK_KHR_external_semaphore_fd: Mesa from Debian's
# trixie-backports, which needs trixie's glibc. Everything goes into a private prefix
# ($CROSTA_CPU_RENDER_PREFIX, default: maniskill-cpu-render next to the venv) with `apt-get
# download` + `dpkg -x` and a private apt sources list and state dir (the system's apt config,
# packages and libraries are untouched). Processes that render are started through the prefix's
# dynamic loader:
#   $PREFIX/usr/lib/x86_64-linux-gnu/ld-linux-x86-64.so.2 --library-path $PREFIX/usr/lib/x86_64-linux-gnu PROGRAM ARGS
# with VK_ICD_FILENAMES=$PREFIX/lvp_icd.json; crosta does that itself (it re-executes itself
# that way when a ManiSkill env with cameras is requested).
if [ "$CPU_RENDER" = 1 ]; then
  PREFIX="${CROSTA_CPU_RENDER_PREFIX:-$(dirname "$VENV")/maniskill-cpu-render}"
  RENDER_PKGS=(mesa-vulkan-drivers/trixie-backports libllvm19 libc6 libstdc++6 libgcc-s1 libelf1t64
    libdrm2 libdrm-amdgpu1 libdisplay-info2 libpng16-16t64 libzstd1 libwayland-client0 libx11-xcb1
    libxcb1 libxcb-dri3-0 libxcb-present0 libxcb-randr0 libxcb-shm0 libxcb-sync1 libxcb-xfixes0
    libxshmfence1 libexpat1 zlib1g libvulkan1 libffi8 libedit2 libxml2 libtinfo6 libbsd0 libmd0
    libxau6 libxdmcp6 libx11-6 liblzma5 libicu76)
  RENDER_WANT="cpu-render-v1 ${RENDER_PKGS[*]}"
  LIBDIR="$PREFIX/usr/lib/x86_64-linux-gnu"
  LOADER="$LIBDIR/ld-linux-x86-64.so.2"

  # Creates StackCube-v1 with rgb observations under the prefix's loader; checks the images.
  render_smoke_test() {
    VK_ICD_FILENAMES="$PREFIX/lvp_icd.json" "$LOADER" --library-path "$LIBDIR" "$VENV/bin/python" - <<'PY'
import gymnasium as gym, mani_skill.envs, numpy as np
e = gym.make("StackCube-v1", obs_mode="rgb", control_mode="pd_joint_delta_pos",
             sim_backend="physx_cpu", render_backend="cpu")
obs, _ = e.reset(seed=0)
obs, *_ = e.step(e.action_space.sample())
for name, cam in sorted(obs["sensor_data"].items()):
    img = np.asarray(cam["rgb"])
    assert img.dtype == np.uint8 and img.ndim == 4 and img.shape[-1] == 3, (name, img.shape)
    assert img.std() > 1.0, "camera %s rendered a constant image" % name
    print("setup-maniskill: camera %s renders %s" % (name, "x".join(map(str, img.shape[1:]))))
e.close()
PY
  }

  if [ -f "$PREFIX/.stamp" ] && [ "$(cat "$PREFIX/.stamp")" = "$RENDER_WANT" ] && [ -x "$LOADER" ]; then
    echo "setup-maniskill: CPU-render runtime at $PREFIX is up to date"
  else
    T0=$(date +%s)
    echo "setup-maniskill: installing the CPU-render runtime (trixie-backports lavapipe + trixie glibc, ~64 MB) into $PREFIX"
    rm -rf "$PREFIX"
    APT="$PREFIX/.apt"
    mkdir -p "$APT/state/lists/partial" "$APT/cache/archives/partial" "$APT/deb" "$APT/parts"
    : > "$APT/status"
    KEY=/usr/share/keyrings/debian-archive-keyring.gpg
    [ -f "$KEY" ] || { echo "setup-maniskill: $KEY missing (install debian-archive-keyring)" >&2; exit 6; }
    for suite in trixie trixie-updates trixie-backports; do
      echo "deb [signed-by=$KEY] http://deb.debian.org/debian $suite main"
    done > "$APT/sources.list"
    OPTS=(-o "Dir::State=$APT/state" -o "Dir::State::status=$APT/status" -o "Dir::Cache=$APT/cache"
          -o "Dir::Etc::SourceList=$APT/sources.list" -o "Dir::Etc::SourceParts=$APT/parts"
          -o "Dir::Etc::Preferences=$APT/parts/none" -o "Dir::Etc::PreferencesParts=$APT/parts"
          -o "APT::Architecture=amd64" -o "APT::Architectures=amd64" -o "APT::Sandbox::User=root")
    apt-get "${OPTS[@]}" update -qq
    (cd "$APT/deb" && apt-get "${OPTS[@]}" download -qq "${RENDER_PKGS[@]}")
    for deb in "$APT/deb"/*.deb; do dpkg -x "$deb" "$PREFIX"; done
    [ -x "$LOADER" ] || { echo "setup-maniskill: $LOADER missing after extracting libc6" >&2; exit 6; }
    LVP="$LIBDIR/libvulkan_lvp.so"
    [ -f "$LVP" ] || { echo "setup-maniskill: $LVP missing after extracting mesa-vulkan-drivers" >&2; exit 6; }
    # Every library lavapipe needs must resolve inside the prefix (or to the system's).
    if "$LOADER" --library-path "$LIBDIR" --list "$LVP" | grep -q "not found"; then
      echo "setup-maniskill: lavapipe has unresolved libraries:" >&2
      "$LOADER" --library-path "$LIBDIR" --list "$LVP" | grep "not found" >&2
      exit 6
    fi
    # The ICD file with its library_path made absolute.
    printf '{"file_format_version": "1.0.1", "ICD": {"library_path": "%s", "api_version": "1.4.0"}}\n' "$LVP" > "$PREFIX/lvp_icd.json"
    rm -rf "$APT"
    if ! render_smoke_test; then
      echo "setup-maniskill: StackCube-v1 with rgb observations fails under $PREFIX; see docs/maniskill.md §4" >&2
      exit 6
    fi
    echo "$RENDER_WANT" > "$PREFIX/.stamp"
    echo "setup-maniskill: CPU-render runtime ready in $(( $(date +%s) - T0 )) s"
  fi
fi
echo "setup-maniskill: ok ($VENV)"
