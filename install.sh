#!/usr/bin/env bash
# Install hybridforce and what it needs on a fresh Debian/Ubuntu machine (Python 3.11).
#   bash install.sh          the toolkit (with the optional readers)
#   bash install.sh test     the toolkit and the test tools
# Everything goes into the virtual environment .venv of this folder: made with python3 when
# there is none (a stock Debian/Ubuntu refuses pip outside one), or, when this script runs
# inside an active virtual environment, .venv is a link to that one. Either way the
# README's commands run .venv/bin/hybridforce and .venv/bin/python.
set -euo pipefail
cd "$(dirname "$0")"
extra="${1:-all}"
if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi

# The virtual environment: the active one, else .venv (python3 -m venv; Debian's python3-venv).
active="${VIRTUAL_ENV:-}"
if [ -z "$active" ] && [ -n "${CONDA_PREFIX:-}" ] && [ -x "$CONDA_PREFIX/bin/python" ]; then
  active="$CONDA_PREFIX"
fi
if [ -n "$active" ] && [ "$(cd "$active" && pwd -P)" != "$(pwd -P)/.venv" ]; then
  if [ -e .venv ] && [ ! -L .venv ]; then
    echo "install.sh: .venv exists here and is not the active environment $active;" \
         "remove it or deactivate $active" >&2
    exit 2
  fi
  ln -sfn "$active" .venv
elif [ ! -x .venv/bin/python ]; then
  if ! python3 -m venv .venv 2>/dev/null; then
    rm -rf .venv
    if command -v apt-get >/dev/null 2>&1; then
      pyver="$(python3 -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')"
      $SUDO apt-get update -qq && $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install \
        -y -qq "python${pyver}-venv" >/dev/null
    fi
    python3 -m venv .venv
  fi
fi
python=".venv/bin/python"

# open3d's wheel links against libusb-1.0 (and OpenMP); install them when missing.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if command -v apt-get >/dev/null 2>&1; then
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 libgomp1 >/dev/null
  else
    echo "install.sh: please install libusb-1.0 with your package manager (open3d needs it)" >&2
  fi
fi

# The display's browser test drives Debian's Chromium through its own chromedriver
# (nothing is downloaded at test time); install both for the test tools when missing.
if [ "$extra" = test ] && ! { command -v chromium >/dev/null 2>&1 \
    && command -v chromedriver >/dev/null 2>&1; }; then
  if command -v apt-get >/dev/null 2>&1; then
    $SUDO apt-get update -qq && \
      $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver \
        >/dev/null
  else
    echo "install.sh: please install Chromium and chromedriver (the display test needs them)" >&2
  fi
fi

"$python" -m pip install -q -c constraints.txt -e ".[${extra}]"
