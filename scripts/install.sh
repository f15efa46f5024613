#!/usr/bin/env bash
# Install cellctl as a systemd service on the cell PC (docs/service.md). Run as root from a
# checkout:  sudo scripts/install.sh   (or: sudo make install)
#
# Idempotent: running it again upgrades the code and the unit, keeps the operator's
# /etc/cellctl/cell.yaml and the run database, and does not duplicate the user or groups.
#
#   --prefix DIR   where the code goes (a venv at DIR/.venv); default /opt/cellctl
#   --root DIR     stage the user, unit and config into DIR instead of / (an image being
#                  built; the tests' dry run). The venv is not built there (its scripts would
#                  name DIR): build it inside the root, e.g. chroot DIR .../install.sh
#   --extras LIST  pip extras to install (comma-separated); default: realsense; "" for none
#   --no-system-deps  do not apt-get the libraries the wheels need (scripts/system-deps.sh)
#   --dry-run      print every step, change nothing (needs no root)
set -euo pipefail

PREFIX=/opt/cellctl
ROOT=/
EXTRAS=realsense
SYSTEM_DEPS=1
DRY_RUN=0
SERVICE_USER=cellctl
DEVICE_GROUPS=(dialout plugdev video)   # serial ports; RealSense USB (udev rule); /dev/video*
DEFAULT_PREFIX=/opt/cellctl             # what systemd/cellctl.service says

usage() { sed -n '2,14p' "$0" | sed 's/^# \{0,1\}//'; }

while (($#)); do
  case $1 in
    --prefix) PREFIX=${2:?--prefix needs a directory}; shift 2 ;;
    --prefix=*) PREFIX=${1#*=}; shift ;;
    --root) ROOT=${2:?--root needs a directory}; shift 2 ;;
    --root=*) ROOT=${1#*=}; shift ;;
    --extras) EXTRAS=${2?--extras needs a list}; shift 2 ;;
    --extras=*) EXTRAS=${1#*=}; shift ;;
    --no-system-deps) SYSTEM_DEPS=0; shift ;;
    --dry-run|-n) DRY_RUN=1; shift ;;
    -h|--help) usage; exit 0 ;;
    *) echo "install.sh: unknown option: $1 (see --help)" >&2; exit 2 ;;
  esac
done

[[ $PREFIX == /* ]] || { echo "install.sh: --prefix must be absolute: $PREFIX" >&2; exit 2; }
[[ $ROOT == /* ]] || ROOT=$(cd "$ROOT" && pwd)
ROOT=${ROOT%/}   # "" for /: every target path below is "$ROOT/..."

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
VENV=$PREFIX/.venv
UNIT_SRC=$REPO/systemd/cellctl.service
UNIT_DST=$ROOT/etc/systemd/system/cellctl.service
CONFIG_DIR=$ROOT/etc/cellctl
CONFIG=$CONFIG_DIR/cell.yaml
CONFIG_SRC=$REPO/config/sim.yaml

say() { echo "install.sh: $*"; }
# Run a command, or in --dry-run print it (shell-quoted) instead.
run() {
  if ((DRY_RUN)); then
    printf '[dry-run]'; printf ' %q' "$@"; printf '\n'
  else
    "$@"
  fi
}

if ((!DRY_RUN)) && [[ $(id -u) -ne 0 ]]; then
  echo "install.sh: must run as root (sudo $0 $*), or try --dry-run" >&2
  exit 1
fi
((DRY_RUN)) && say "dry run: nothing is changed"
say "source $REPO -> prefix $ROOT$PREFIX"

# Users and groups: in another root, look in its files (and pass --root to the tools).
ROOT_OPT=()
[[ -n $ROOT ]] && ROOT_OPT=(--root "$ROOT")
has_group() {
  if [[ -n $ROOT ]]; then grep -q "^$1:" "$ROOT/etc/group" 2>/dev/null; else getent group "$1" >/dev/null; fi
}
has_user() {
  if [[ -n $ROOT ]]; then grep -q "^$1:" "$ROOT/etc/passwd" 2>/dev/null; else getent passwd "$1" >/dev/null; fi
}

# ---- 1. System packages the wheels need, and a Python that can make a venv ------------------
if [[ -n $ROOT ]]; then
  say "--root: not installing system packages or building the venv in $ROOT (see --help)"
elif ((SYSTEM_DEPS)); then
  run "$REPO/scripts/system-deps.sh"
  # Debian/Ubuntu ship `python3 -m venv` without ensurepip until python3-venv is installed.
  if ! python3 -c 'import ensurepip, venv' >/dev/null 2>&1; then
    run apt-get install -y -qq --no-install-recommends python3-venv
  fi
fi
if [[ -z $ROOT ]] && ! python3 -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
  echo "install.sh: cellctl needs Python 3.11+; python3 is $(python3 -V 2>&1)" >&2
  exit 1
fi

# ---- 2. The service user and the device groups ------------------------------------------------
for group in "$SERVICE_USER" "${DEVICE_GROUPS[@]}"; do
  if has_group "$group"; then
    say "group $group exists"
  else
    run groupadd "${ROOT_OPT[@]}" --system "$group"
  fi
done
groups_csv=$(IFS=,; echo "${DEVICE_GROUPS[*]}")
if has_user "$SERVICE_USER"; then
  say "user $SERVICE_USER exists; making sure it is in $groups_csv"
  run usermod "${ROOT_OPT[@]}" --append --groups "$groups_csv" "$SERVICE_USER"
else
  # Home is the state directory systemd creates (StateDirectory=cellctl); no login shell.
  run useradd "${ROOT_OPT[@]}" --system --no-create-home --home-dir /var/lib/cellctl \
    --shell /usr/sbin/nologin --gid "$SERVICE_USER" --groups "$groups_csv" \
    --comment "cellctl robot cell daemon" "$SERVICE_USER"
fi

# ---- 3. The code: a venv at the prefix, the repo installed into it (not editable) --------------
# Owned by root: the service (user cellctl, ProtectSystem=strict) cannot modify its own code.
if [[ -z $ROOT ]]; then
  if [[ -x $VENV/bin/python ]]; then
    say "venv $VENV exists; upgrading cellctl in it"
  else
    run python3 -m venv "$VENV"
  fi
  spec=$REPO
  [[ -n $EXTRAS ]] && spec="$REPO[$EXTRAS]"
  run "$VENV/bin/python" -m pip install --quiet --upgrade pip
  # A local directory is always rebuilt and reinstalled, so a re-run upgrades the code.
  run "$VENV/bin/python" -m pip install --quiet --upgrade "$spec"
fi
# The unit's Documentation= points here.
run install -D -m 0644 "$REPO/docs/service.md" "$ROOT$PREFIX/docs/service.md"

# ---- 4. The unit -------------------------------------------------------------------------------
if [[ $PREFIX == "$DEFAULT_PREFIX" ]]; then
  run install -D -m 0644 "$UNIT_SRC" "$UNIT_DST"
else
  say "rewriting $DEFAULT_PREFIX to $PREFIX in the unit"
  if ((DRY_RUN)); then
    echo "[dry-run] sed 's#$DEFAULT_PREFIX/#$PREFIX/#g' $UNIT_SRC > $UNIT_DST"
  else
    install -d -m 0755 "$(dirname "$UNIT_DST")"
    sed "s#$DEFAULT_PREFIX/#$PREFIX/#g" "$UNIT_SRC" > "$UNIT_DST.tmp"
    chmod 0644 "$UNIT_DST.tmp"
    mv -f "$UNIT_DST.tmp" "$UNIT_DST"
  fi
fi
say "unit: $UNIT_DST"

# ---- 5. The configuration: never overwrite the operator's ------------------------------------
# root-owned and group cellctl readable: the daemon reads it but cannot change it. In another
# root the group is that root's (its gid from DIR/etc/group), not this machine's.
config_group=$SERVICE_USER
if [[ -n $ROOT ]]; then
  gid=$(awk -F: -v g="$SERVICE_USER" '$1 == g { print $3 }' "$ROOT/etc/group" 2>/dev/null || true)
  config_group=${gid:-$SERVICE_USER}
fi
run install -d -m 0750 -o root -g "$config_group" "$CONFIG_DIR"
NEW_CONFIG=0
if [[ -e $CONFIG ]]; then
  say "config $CONFIG exists: keeping it (not overwritten)"
else
  run install -m 0640 -o root -g "$config_group" "$CONFIG_SRC" "$CONFIG"
  NEW_CONFIG=1
fi

# ---- 6. systemd --------------------------------------------------------------------------------
if [[ -z $ROOT && -d /run/systemd/system ]]; then
  run systemctl daemon-reload
  SYSTEMD=1
else
  SYSTEMD=0
fi

# ---- Next steps --------------------------------------------------------------------------------
echo
say "done$( ((DRY_RUN)) && echo ' (dry run)')."
if ((NEW_CONFIG)); then
  cat <<EOF
  EDIT $CONFIG before starting the service: it is a copy of
  config/sim.yaml, the SIMULATED cell (fake camera, fake valve, robot on 127.0.0.1).
  Set camera.driver, actuator.*, robot.listen_host and robot.allow for this cell
  (docs/configuration.md), then check it:
    $VENV/bin/cellctl check-config /etc/cellctl/cell.yaml
EOF
fi
cat <<EOF
  RealSense over USB as user $SERVICE_USER needs librealsense's udev rule (it gives the camera
  group plugdev): install 99-realsense-libusb.rules into /etc/udev/rules.d/, then
  udevadm control --reload && udevadm trigger (docs/service.md).
  Narrow IPAddressAllow= to the robot and the Modbus host: systemctl edit cellctl.
EOF
if ((SYSTEMD)); then
  echo "  Next: systemctl enable --now cellctl && journalctl -u cellctl -f -o cat"
else
  cat <<EOF
  systemd is not running here (no /run/systemd/system: a container or another root), so
  nothing was reloaded. On the cell PC, run:
    systemctl daemon-reload
  Next: systemctl enable --now cellctl && journalctl -u cellctl -f -o cat
EOF
fi
