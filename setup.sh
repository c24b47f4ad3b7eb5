#!/usr/bin/env bash
# Set up curate on a fresh Debian machine: system libraries, a virtual environment, the CPU
# build of torch, then the package itself. Idempotent; re-running only checks.
#   bash setup.sh          runtime dependencies
#   bash setup.sh --dev    plus test tools (pytest, ruff; onnx and onnxscript for the ONNX export
#                          test), Ray (the curate[ray] extra, so its test runs) and headless
#                          Chromium for the gallery test
set -euo pipefail
cd "$(dirname "$0")"
DEV=0
[[ "${1:-}" == "--dev" ]] && DEV=1

need_apt=()
# open3d's wheel links libusb-1.0 without shipping it.
ldconfig -p | grep -q 'libusb-1.0.so.0' || need_apt+=(libusb-1.0-0)
if ((DEV)); then
  command -v chromium >/dev/null || need_apt+=(chromium)
fi
# apt runs in the background while pip installs (the two do not touch each other's files), so
# a fresh machine waits for the longer of them rather than their sum.
apt_pid=""
if ((${#need_apt[@]})); then
  SUDO=""; [[ $(id -u) -ne 0 ]] && SUDO="sudo"
  ( $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_apt[@]}" ) &
  apt_pid=$!
fi

# Some machines' pip configuration names local package folders that do not exist; pip warns
# about each on every run. The warning is about the machine, not this project: drop it.
quiet_pip() { "$@" 2> >(grep -v "^WARNING: Location '.*' is ignored" >&2); }

PY=${PYTHON:-python3}
[[ -x .venv/bin/python ]] || "$PY" -m venv .venv
# torch first, pinned: the CPU wheel is on this machine's disk, and a looser request would pull CUDA.
# --no-compile, then compileall on every core: pip compiles the bytecode of torch, ray and
# open3d one file at a time. The bytecode must exist before the tests run: with
# PYTHONDONTWRITEBYTECODE set (as on these machines) Python would compile on every import.
quiet_pip .venv/bin/python -m pip install -q --no-compile --disable-pip-version-check "torch==2.13.0"
if ((DEV)); then
  quiet_pip .venv/bin/python -m pip install -q --no-compile --disable-pip-version-check -e ".[dev,ray]"
else
  quiet_pip .venv/bin/python -m pip install -q --no-compile --disable-pip-version-check -e .
fi
.venv/bin/python -m compileall -q -j 0 .venv/lib/python*/site-packages > /dev/null 2>&1 || true
if [[ -n "$apt_pid" ]]; then
  wait "$apt_pid" || { echo "setup.sh: apt-get install ${need_apt[*]} failed" >&2; exit 1; }
fi
.venv/bin/python -c "import open3d, pybullet, coacd, torch, trimesh, mcap, mujoco" 2>/dev/null \
  || { echo "setup.sh: an installed dependency failed to import" >&2; exit 1; }
echo "setup.sh: ready (.venv)"
