#!/usr/bin/env bash
# Set up ys3am-edge in ./.venv on a fresh Debian/Ubuntu machine that has only Python 3.10+, then
#   bootstrap.sh run  [ARGS]   run the main job (`ys3am-edge run ARGS`; embedded default: simulated)
#   bootstrap.sh test [ARGS]   run the test suite (`pytest ARGS`)
#   bootstrap.sh setup         only set up (systemd/install.sh uses this)
# System packages (python3-venv, libusb-1.0-0 for pyrealsense2; for tests also gcc, iproute2, systemd) are
# installed with apt when run as root; otherwise the exact command is printed.
set -euo pipefail
mode=${1:-run}
[ $# -gt 0 ] && shift
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

if ! command -v "$PY" >/dev/null; then
  echo "ys3am-edge setup: $PY not found; install Python 3.10 or newer" >&2; exit 1
fi
"$PY" -c 'import sys; sys.exit(sys.version_info < (3, 10))' || {
  echo "ys3am-edge setup: $("$PY" --version) is too old; Python 3.10 or newer is needed" >&2; exit 1; }

pyver=$("$PY" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
need=()
"$PY" -c 'import ensurepip' 2>/dev/null || need+=("python${pyver}-venv")
if ! { ldconfig -p 2>/dev/null || true; } | grep -q 'libusb-1.0.so.0'; then need+=(libusb-1.0-0); fi
# The tests also build the firmware's generated C (gcc), run a two-process CAN test inside a private
# network namespace (iproute2's `ip` brings its loopback up) and check the unit file (systemd-analyze);
# without them those tests skip, saying why.
if [ "$mode" = test ]; then
  command -v gcc >/dev/null || need+=(gcc libc6-dev)
  command -v ip >/dev/null || need+=(iproute2)
  command -v systemd-analyze >/dev/null || need+=(systemd)  # the unit file checks
fi
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "ys3am-edge setup: installing ${need[*]} with apt-get" >&2
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
  else
    echo "ys3am-edge setup: missing system packages; run:  sudo apt-get install -y ${need[*]}" >&2
    # Without venv support nothing can be set up; libusb is needed only by the RealSense camera,
    # gcc and ip only by the tests that skip (saying why) without them.
    "$PY" -c 'import ensurepip' 2>/dev/null || exit 1
  fi
fi

if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
extra=""
[ "$mode" = test ] && extra="[dev]"
# With YS3AM_WITH_TRAIN=1 (as .ci/run does) the `train` extra (torch 2.13.0, a CPU build on this
# project's machines) comes too, so the train/export/quantize smoke test runs instead of skipping.
[ "$mode" = test ] && [ "${YS3AM_WITH_TRAIN:-0}" = 1 ] && extra="[dev,train]"
# With YS3AM_WITH_FLEET=1 (as .ci/run does) the `fleet` extra (Ray) comes too, so the test that runs
# `logs eval` on a local Ray instance runs instead of skipping.
if [ "$mode" = test ] && [ "${YS3AM_WITH_FLEET:-0}" = 1 ]; then
  extra="${extra%]},fleet]"
fi
.venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip >/dev/null
.venv/bin/python -m pip install -q --disable-pip-version-check -e ".${extra}"

case "$mode" in
  run)  exec .venv/bin/ys3am-edge run "$@" ;;
  test) exec .venv/bin/python -m pytest -q "$@" ;;
  setup) echo "ys3am-edge set up in $(pwd)/.venv" ;;
  *)    echo "usage: bash scripts/bootstrap.sh run|test|setup [ARGS]" >&2; exit 2 ;;
esac
