#!/usr/bin/env bash
# Install ys3am-edge as a systemd service on the harvester (Debian/Ubuntu, run as root):
#   sudo bash systemd/install.sh [--prefix /opt/ys3am-edge] [--root DIR] [--start]
# It copies this checkout to PREFIX, builds PREFIX/.venv (scripts/bootstrap.sh), creates the system
# user `ys3am` (groups plugdev, dialout), installs the unit, the udev rules, the CAN .network file and
# /etc/ys3am-edge/ys3am-edge.toml (kept if it exists), verifies the unit and enables it. It starts the
# service only with --start: first put this machine's hand-eye calibration into the config (the
# installed one is a placeholder) and check with `ys3am-edge doctor`.
# --root DIR installs into DIR instead of / (for packaging and the test); it skips user creation,
# the venv and systemctl.
set -euo pipefail
prefix=/opt/ys3am-edge
root=""
start=0
while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) prefix=$2; shift 2 ;;
    --root) root=$2; shift 2 ;;
    --start) start=1; shift ;;
    *) echo "usage: install.sh [--prefix DIR] [--root DIR] [--start]" >&2; exit 2 ;;
  esac
done
src="$(cd "$(dirname "$0")/.." && pwd)"
if [ -z "$root" ] && [ "$(id -u)" != 0 ]; then
  echo "install.sh: run as root (sudo bash systemd/install.sh)" >&2; exit 1
fi
dest="$root$prefix"
mkdir -p "$dest" "$root/etc/systemd/system" "$root/etc/udev/rules.d" "$root/etc/systemd/network" "$root/etc/ys3am-edge"
if [ "$src" != "$dest" ]; then
  tar -C "$src" --exclude=.venv --exclude=.git --exclude='*.egg-info' --exclude=ys3am-output -cf - . | tar -C "$dest" -xf -
fi
sed -e "s#/opt/ys3am-edge#$prefix#g" "$src/systemd/ys3am-edge.service" > "$root/etc/systemd/system/ys3am-edge.service"
install -m 0644 "$src/systemd/99-ys3am-edge.rules" "$root/etc/udev/rules.d/99-ys3am-edge.rules"
install -m 0644 "$src/systemd/80-ys3am-can.network" "$root/etc/systemd/network/80-ys3am-can.network"
if [ ! -e "$root/etc/ys3am-edge/ys3am-edge.toml" ]; then
  install -m 0644 "$src/systemd/harvester.toml" "$root/etc/ys3am-edge/ys3am-edge.toml"
fi
if [ -n "$root" ]; then
  echo "installed into $root (no user, venv or systemctl with --root)"
  exit 0
fi
getent group plugdev >/dev/null || groupadd --system plugdev
getent group dialout >/dev/null || groupadd --system dialout
id ys3am >/dev/null 2>&1 || useradd --system --home-dir /var/lib/ys3am-edge --shell /usr/sbin/nologin \
  --groups plugdev,dialout ys3am
(cd "$dest" && bash scripts/bootstrap.sh setup)
"$dest/.venv/bin/ys3am-edge" config check /etc/ys3am-edge/ys3am-edge.toml
systemd-analyze verify /etc/systemd/system/ys3am-edge.service
udevadm control --reload-rules && udevadm trigger || true
systemctl daemon-reload
systemctl enable systemd-networkd ys3am-edge.service
systemctl restart systemd-networkd
if [ "$start" = 1 ]; then
  systemctl restart ys3am-edge.service
  echo "started: journalctl -u ys3am-edge -f"
else
  echo "installed and enabled, not started: set [hand_eye] in /etc/ys3am-edge/ys3am-edge.toml, run"
  echo "  $dest/.venv/bin/ys3am-edge doctor --config /etc/ys3am-edge/ys3am-edge.toml"
  echo "then: systemctl start ys3am-edge   (it starts by itself at the next boot)"
fi
