#!/usr/bin/env bash
# The suite and the demo on a busy machine (issue 12's acceptance): `make test` and then
# `make demo`, each run several times in a row while `stress-ng --cpu N` keeps every core busy.
# A cell engineer's PC and a CI runner are often busy; a suite that passes only on an idle
# machine teaches people to ignore it.
#
#   scripts/stress-ci.sh                 # make test x3, make demo x5, under stress-ng --cpu 2
#   scripts/stress-ci.sh --tests 1 --demos 2 --cpu 4
#
# Installs stress-ng (Debian package) when missing, as the set-up installs libusb. Prints one
# line per run (exit code, seconds, pytest's closing line) and a summary; exits non-zero if any
# run failed. Logs of every run go to $STRESS_LOGS (default: a fresh temporary directory).
set -uo pipefail
cd "$(dirname "$0")/.."

tests=3
demos=5
cpu=2
while (($#)); do
  case $1 in
    --tests) tests=$2; shift 2 ;;
    --demos) demos=$2; shift 2 ;;
    --cpu) cpu=$2; shift 2 ;;
    -h|--help) sed -n '2,12p' "$0"; exit 0 ;;
    *) echo "stress-ci: unknown argument '$1'; allowed: --tests N, --demos N, --cpu N" >&2; exit 2 ;;
  esac
done
for n in "$tests" "$demos" "$cpu"; do
  [[ $n =~ ^[0-9]+$ ]] || { echo "stress-ci: '$n' is not a whole number" >&2; exit 2; }
done

if ! command -v stress-ng >/dev/null 2>&1; then
  echo "stress-ci: installing stress-ng"
  SUDO=""
  [[ $(id -u) -eq 0 ]] || SUDO="sudo"
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq --no-install-recommends stress-ng \
    || { echo "stress-ci: could not install stress-ng (apt-get install stress-ng)" >&2; exit 1; }
fi

make setup >/dev/null || { echo "stress-ci: make setup failed" >&2; exit 1; }

logs=${STRESS_LOGS:-$(mktemp -d -t cellctl-stress.XXXXXX)}
mkdir -p "$logs"
echo "stress-ci: $(nproc) cores, stress-ng --cpu $cpu, logs in $logs"

stress-ng --cpu "$cpu" --timeout 0 --quiet &
hog=$!
trap 'kill "$hog" 2>/dev/null; wait "$hog" 2>/dev/null' EXIT
sleep 1

failed=0
run() {  # run LABEL LOG COMMAND...
  local label=$1 log=$2; shift 2
  local t0 t1 rc
  t0=$(date +%s.%N)
  "$@" >"$log" 2>&1
  rc=$?
  t1=$(date +%s.%N)
  local tail
  tail=$(grep -E '^(=+ )?[0-9]+ (passed|failed)' "$log" | tail -n 1 | tr -d '=' | sed 's/^ *//')
  printf '%-8s exit %d  %6.1f s  %s\n' "$label" "$rc" "$(awk "BEGIN {print $t1 - $t0}")" "$tail"
  ((rc == 0)) || failed=$((failed + 1))
}

for ((i = 1; i <= tests; i++)); do
  run "test $i" "$logs/test-$i.log" make test
done
for ((i = 1; i <= demos; i++)); do
  run "demo $i" "$logs/demo-$i.log" make demo
done

echo "stress-ci: $((tests + demos - failed)) of $((tests + demos)) runs passed under stress-ng --cpu $cpu"
((failed == 0))
