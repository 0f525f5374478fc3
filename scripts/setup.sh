#!/usr/bin/env bash
# Set up pdx on a fresh Debian machine (Python >= 3.11, no GPU): system library, virtual
# environment in .venv, the CPU build of torch, then pdx itself.
#   bash scripts/setup.sh          # pdx
#   bash scripts/setup.sh --dev    # pdx + test tools (pytest, ruff, hypothesis, Chromium) + the simulator extra
set -euo pipefail
cd "$(dirname "$0")/.."

extras=""
[[ "${1:-}" == "--dev" ]] && extras="[dev,sim]"

py="${PYTHON:-python3}"
if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
  echo "setup: pdx needs Python >= 3.11 (found: $("$py" --version 2>&1)); set PYTHON=/path/to/python3.11" >&2
  exit 1
fi

# open3d needs libusb-1.0 at import time.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [[ "$(id -u)" == 0 ]] && command -v apt-get >/dev/null; then
    echo "setup: installing libusb-1.0-0 (needed by open3d)" >&2
    apt-get update -qq && apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "setup: open3d needs the system library libusb-1.0-0: run 'sudo apt-get install -y libusb-1.0-0', then again" >&2
    exit 1
  fi
fi

if [[ ! -x .venv/bin/python ]]; then
  if ! "$py" -m venv .venv 2>/dev/null; then
    rm -rf .venv
    if [[ "$(id -u)" == 0 ]] && command -v apt-get >/dev/null; then
      ver=$("$py" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
      apt-get update -qq && apt-get install -y -qq "python${ver}-venv" >/dev/null
      "$py" -m venv .venv
    else
      echo "setup: Python's venv module is missing: run 'sudo apt-get install -y python3-venv', then again" >&2
      exit 1
    fi
  fi
fi

# --dev installs the simulator extra; its frame strips render offscreen through EGL (Mesa).
if [[ -n "$extras" ]] && ! ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1'; then
  if [[ "$(id -u)" == 0 ]] && command -v apt-get >/dev/null; then
    echo "setup: installing libegl1 libgl1-mesa-dri (offscreen rendering for pdx eval sim)" >&2
    apt-get update -qq && apt-get install -y -qq libegl1 libgl1-mesa-dri >/dev/null
  else
    echo "setup: note: without libEGL (sudo apt-get install -y libegl1 libgl1-mesa-dri) pdx eval sim needs --frames 0" >&2
  fi
fi

# --dev: the viewer test of pdx stream opens it in a real headless Chromium (Debian's package).
if [[ -n "$extras" ]] && ! command -v chromium >/dev/null; then
  if [[ "$(id -u)" == 0 ]] && command -v apt-get >/dev/null; then
    echo "setup: installing chromium (the pdx stream viewer test)" >&2
    apt-get update -qq && apt-get install -y -qq chromium >/dev/null
  else
    echo "setup: note: without Chromium (sudo apt-get install -y chromium) the viewer test of pdx stream is skipped" >&2
  fi
fi

pip=(.venv/bin/python -m pip install --quiet --disable-pip-version-check)
# The CPU build of torch first, so that resolving pdx never pulls a multi-GB CUDA build.
.venv/bin/python -c 'import torch' 2>/dev/null || "${pip[@]}" "torch==2.13.0"
"${pip[@]}" -e ".${extras}"
echo "setup: ready (.venv/bin/pdx)" >&2
