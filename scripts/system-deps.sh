#!/usr/bin/env bash
# Install the system libraries that the Python wheels need but do not bundle.
# open3d's wheel links libusb-1.0 (for its RealSense support) and libgomp.
# Idempotent: does nothing when the libraries are already there.
set -euo pipefail

need=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib 'libusb-1.0.so.0' || need+=(libusb-1.0-0)
have_lib 'libgomp.so.1' || need+=(libgomp1)

if ((${#need[@]} == 0)); then
  exit 0
fi

echo "system-deps: installing ${need[*]} (needed by the open3d wheel)"
if [[ $(id -u) -eq 0 ]]; then
  SUDO=""
elif command -v sudo >/dev/null 2>&1; then
  SUDO="sudo"
else
  echo "system-deps: need root to install ${need[*]}; run: apt-get install -y ${need[*]}" >&2
  exit 1
fi
if ! command -v apt-get >/dev/null 2>&1; then
  echo "system-deps: no apt-get here; install these with your package manager: ${need[*]}" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${need[@]}"
