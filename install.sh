#!/usr/bin/env bash
# Install hybridforce and what it needs on a fresh Debian/Ubuntu machine (Python 3.11).
#   bash install.sh          the toolkit (with the optional readers)
#   bash install.sh test     the toolkit and the test tools
set -euo pipefail
cd "$(dirname "$0")"
extra="${1:-all}"

# open3d's wheel links against libusb-1.0 (and OpenMP); install them when missing.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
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
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  if command -v apt-get >/dev/null 2>&1; then
    $SUDO apt-get update -qq && \
      $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver \
        >/dev/null
  else
    echo "install.sh: please install Chromium and chromedriver (the display test needs them)" >&2
  fi
fi

python -m pip install -q -c constraints.txt -e ".[${extra}]"
