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
# Ownership: whoever owns the checkout, everything under PREFIX (code, models, model cards, the venv)
# and the files under /etc are owned by root:root, mode 644 (755 for directories and executables);
# symlinks in the checkout are copied as the files they point to. Neither the service user nor the
# checkout's owner can change what runs; the service writes only its StateDirectory
# (/var/lib/ys3am-edge) and LogsDirectory (/var/log/ys3am-edge), ProtectSystem=strict in the unit.
set -euo pipefail
umask 022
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
case "$prefix" in
  /*) ;;
  *) echo "install.sh: --prefix must be an absolute path, got $prefix" >&2; exit 2 ;;
esac
dest="$root$prefix"
as_root=0
[ "$(id -u)" = 0 ] && as_root=1
# secure SUBTREE: owned by root, no group/other write, no set-id bits (a no-op without root, said once)
secure() {
  if [ "$as_root" = 1 ]; then
    chown -R -h root:root "$@"
  fi
  chmod -R a-st,u=rwX,go=rX "$@"
}
# an earlier install that someone other than root could write (an older install.sh, a manual copy) may
# hold planted files (a .pth in the venv, an extra module): it is removed and installed afresh
if [ "$as_root" = 1 ] && [ "$src" != "$dest" ] && [ -d "$dest" ] && \
   [ -n "$(find "$dest" \( ! -user 0 -o -perm /022 \) ! -type l -print -quit)" ]; then
  echo "install.sh: $dest was writable by a user other than root; removing it and installing afresh" >&2
  rm -rf "$dest"
fi
mkdir -p "$dest" "$root/etc/systemd/system" "$root/etc/udev/rules.d" "$root/etc/systemd/network" "$root/etc/ys3am-edge"
# every directory from the root down to PREFIX must be safe too: one the service user or the checkout's
# owner could write lets them swap PREFIX itself
d="$prefix"
while [ "$d" != "/" ]; do
  p="$root$d"
  if [ "$as_root" = 1 ] && { [ "$(stat -c %u "$p")" != 0 ] || [ -n "$(find "$p" -maxdepth 0 -perm /022)" ]; }; then
    if [ "$d" = "$prefix" ]; then
      secure "$p"
    else
      echo "install.sh: $p is writable by a user other than root; fix it (chown root:root, chmod go-w) first" >&2
      exit 1
    fi
  fi
  d=$(dirname "$d")
done
# --no-same-owner/--no-same-permissions: the checkout's owner and modes are not carried over;
# --dereference: a symlink in the checkout (maybe to a file its owner can change) becomes a root-owned copy
if [ "$src" != "$dest" ]; then
  tar -C "$src" --dereference --exclude=.venv --exclude=.git --exclude='*.egg-info' --exclude=ys3am-output \
  --exclude=__pycache__ --exclude=.pytest_cache --exclude=.ruff_cache --exclude=.hypothesis --exclude=./build \
  --exclude=./dist -cf - . | tar -C "$dest" --no-same-owner --no-same-permissions -xf -
fi
secure "$dest"
sed -e "s#/opt/ys3am-edge#$prefix#g" "$src/systemd/ys3am-edge.service" > "$root/etc/systemd/system/ys3am-edge.service"
install -m 0644 "$src/systemd/99-ys3am-edge.rules" "$root/etc/udev/rules.d/99-ys3am-edge.rules"
install -m 0644 "$src/systemd/80-ys3am-can.network" "$root/etc/systemd/network/80-ys3am-can.network"
if [ ! -e "$root/etc/ys3am-edge/ys3am-edge.toml" ]; then
  install -m 0644 "$src/systemd/harvester.toml" "$root/etc/ys3am-edge/ys3am-edge.toml"
fi
# The unit denies binding any IP port (SocketBindDeny=any); a config with run.metrics_port gets that
# one TCP port allowed by a drop-in. Changing the port later: run install.sh again (or edit the drop-in).
dropin="$root/etc/systemd/system/ys3am-edge.service.d"
py=python3
[ -x "$dest/.venv/bin/python" ] && py="$dest/.venv/bin/python"
port=$("$py" -c 'import sys
try:
    import tomllib
except ImportError:
    import tomli as tomllib
with open(sys.argv[1], "rb") as f:
    print(int(tomllib.load(f).get("run", {}).get("metrics_port", 0)))' "$root/etc/ys3am-edge/ys3am-edge.toml" 2>/dev/null) || {
  echo "install.sh: cannot read run.metrics_port from $root/etc/ys3am-edge/ys3am-edge.toml; no port allowed" >&2
  port=0; }
rm -f "$dropin/metrics.conf"
if [ "$port" != 0 ]; then
  mkdir -p "$dropin"
  printf '# written by install.sh: run.metrics_port = %s in /etc/ys3am-edge/ys3am-edge.toml\n[Service]\nSocketBindAllow=tcp:%s\n' \
    "$port" "$port" > "$dropin/metrics.conf"
fi
[ -d "$dropin" ] && secure "$dropin"
# a kept config (hand-eye, workspace) is made root-owned too
secure "$root/etc/ys3am-edge" "$root/etc/systemd/system/ys3am-edge.service" \
  "$root/etc/udev/rules.d/99-ys3am-edge.rules" "$root/etc/systemd/network/80-ys3am-can.network"
if [ "$as_root" = 0 ]; then
  echo "install.sh: not run as root: the files keep uid $(id -u); package them with fakeroot or chown root:root" >&2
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
"$dest/.venv/bin/python" -m compileall -q "$dest/ys3am_edge" "$dest/firmware_bridge" >/dev/null || true
secure "$dest"  # the venv root built, and its bytecode: root-owned like the rest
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
