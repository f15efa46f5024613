#!/usr/bin/env bash
# Install the system packages that the Python wheels and the tests need but do not bundle.
# Needed: open3d's wheel links libusb-1.0 (for its RealSense support) and libgomp.
# Wanted: stress-ng, the tests' CPU hog (tests/cpu_hog.py) and scripts/stress-ci.sh's; where
# it cannot be installed the tests hog the CPU with Python processes instead, so set-up goes on.
# mosquitto, the real MQTT broker the plant tests publish to (tests/mosquitto.py; they are
# skipped where it cannot be had). Only its binary is used: the package's own service is not
# needed, and the tests start their broker on a port of their own.
# postgresql, the real database `cellctl sync` is tested against (tests/postgres.py: a
# throwaway cluster by initdb in a temporary directory; skipped where it cannot be had).
# Idempotent: does nothing when everything is already there.
set -euo pipefail

need=()
want=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib 'libusb-1.0.so.0' || need+=(libusb-1.0-0)
have_lib 'libgomp.so.1' || need+=(libgomp1)
command -v stress-ng >/dev/null 2>&1 || want+=(stress-ng)
command -v mosquitto >/dev/null 2>&1 || [[ -x /usr/sbin/mosquitto ]] || want+=(mosquitto)
compgen -G '/usr/lib/postgresql/*/bin/initdb' >/dev/null || command -v initdb >/dev/null 2>&1 \
  || want+=(postgresql)

if ((${#need[@]} + ${#want[@]} == 0)); then
  exit 0
fi

# cannot MESSAGE: fail when something needed is missing, else say what is left out
cannot() {
  if ((${#need[@]})); then
    echo "system-deps: $1 ${need[*]}; run: apt-get install -y ${need[*]} ${want[*]}" >&2
    exit 1
  fi
  echo "system-deps: $1 ${want[*]} (optional: the tests use a Python CPU hog instead of" \
    "stress-ng, and skip the MQTT and PostgreSQL tests without mosquitto and postgresql)" >&2
  exit 0
}

echo "system-deps: installing ${need[*]} ${want[*]}"
if [[ $(id -u) -eq 0 ]]; then
  SUDO=""
elif command -v sudo >/dev/null 2>&1; then
  SUDO="sudo"
else
  cannot "need root to install"
fi
command -v apt-get >/dev/null 2>&1 || cannot "no apt-get here; install with your package manager:"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq || cannot "apt-get update failed; could not install"
$SUDO apt-get install -y -qq --no-install-recommends "${need[@]}" "${want[@]}" \
  || cannot "apt-get install failed for"
