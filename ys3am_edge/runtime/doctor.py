"""`ys3am-edge doctor`: is this machine ready to harvest with this config? One line per check.

Checks: config valid (its cross-field rules and the safety interlock's configuration rules
included); model files match their cards, load, fit their role and run once; the safety interlock
(`interlock.py`, with its listen for another node on a shared bus); the hand-eye is a proper
rotation and, for a real controller, not the shipped placeholder; camera present (and its firmware), or the
recording readable, or the simulator; the CAN interface up (socketcan) or the serial port there and
openable; free disk for the field log. Exit status 1 when any check fails.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ys3am_edge.errors import UserError


@dataclass
class Check:
    name: str
    ok: bool
    detail: str
    warn: bool = False

    def line(self) -> str:
        mark = ("warn" if self.warn else "ok  ") if self.ok else "FAIL"
        return f"[{mark}] {self.name}: {self.detail}"


def check_config(path) -> tuple[Check, object]:
    from ys3am_edge.config import load_config

    try:
        cfg = load_config(path)
    except UserError as err:
        return Check("config", False, str(err)), None
    return Check("config", True, f"{path or 'embedded default'} is valid"), cfg


def check_models(cfg) -> list[Check]:
    """Each model: its card's sha256, then loaded as `run` loads it, checked against its role's
    contract, and one inference (the warm-up run)."""
    from ys3am_edge.perception.session import open_session
    from ys3am_edge.runtime.perception import resolve_model

    out = []
    m = cfg.models
    cards = {}
    for role in ("detector", "segmenter"):
        name = getattr(m, role)
        try:
            p = resolve_model(name)
            s = open_session(p, m.provider, getattr(m, f"{role}_threads"), True, warmup=True, role=role)
            cards[p.name] = s.card
            out.append(Check(f"model {role}", True, f"{p.name} matches its card (sha256 {s.card['sha256'][:12]}...), "
                             f"loads, fits the {role} contract (input {list(s.input_shape)}) and runs"))
        except UserError as err:
            out.append(Check(f"model {role}", False, str(err)))
    out.append(check_int8_cpu(cards))
    return out


def check_int8_cpu(cards: dict[str, dict], cpuinfo: str | None = None) -> Check:
    """Without VNNI, ORT sums pairs of int8 products in saturating 16 bits: a model with 8-bit weights
    gives other boxes there than where it was measured; one with 7-bit weights (its card's
    `weight_bits`, train/qdq.py) computes the same (perception/session.py: `int8_dot_product`)."""
    from ys3am_edge.perception.session import int8_dot_product

    kind = int8_dot_product(cpuinfo)
    int8 = {name: c for name, c in cards.items() if "int8" in str((c or {}).get("precision", ""))}
    wide = sorted(name for name, c in int8.items() if not isinstance(c.get("weight_bits"), int) or c["weight_bits"] > 7)
    if kind == "vnni":
        return Check("int8 CPU", True, "VNNI: int8 sums are exact here")
    if not wide:
        why = "the int8 models have 7-bit weights, whose sums are exact here too" if int8 else "no int8 model"
        return Check("int8 CPU", True, f"no VNNI ({kind}); {why}")
    return Check("int8 CPU", True, f"no VNNI ({kind}): {', '.join(wide)} has 8-bit weights, whose sums saturate here "
                 "and give other boxes than where it was measured; `ys3am-edge models requantize` makes a 7-bit copy "
                 "(docs/perception-field.md §23)", warn=True)


def check_hand_eye(cfg) -> Check:
    """A real controller needs this machine's calibration, not the shipped placeholder (the defaults)."""
    from ys3am_edge.config import HandEyeConfig
    from ys3am_edge.harvest.handeye import HandEye

    h = cfg.hand_eye
    try:
        he = HandEye.from_config(h)  # a proper rotation, or one line
    except UserError as err:
        return Check("hand-eye", False, str(err))
    placeholder = h == HandEyeConfig()
    where = f"t = [{h.tx_m:g}, {h.ty_m:g}, {h.tz_m:g}] m, rpy = [{h.roll_deg:g}, {h.pitch_deg:g}, {h.yaw_deg:g}] deg"
    if placeholder and not cfg.bridge.simulate_controller:
        return Check("hand-eye", False, f"[hand_eye] is the uncalibrated placeholder ({where}); a real arm would "
                                        "be sent targets in the wrong place: calibrate and set it first")
    det = float(np.linalg.det(he.rotation))
    return Check("hand-eye", True, f"{where} (det R = {det:.6f})" +
                 (" - the placeholder, fine for the simulated controller" if placeholder else ""))


def check_camera(cfg) -> Check:
    c = cfg.camera
    if c.source == "sim":
        return Check("camera", True, "simulated camera (embedded default)")
    if c.source == "recording":
        p = Path(c.recording_path)
        ok = p.is_file() and os.access(p, os.R_OK)
        return Check("camera", ok, f"recording {p} " + ("is readable" if ok else "is missing or unreadable"))
    try:
        import pyrealsense2 as rs
    except ImportError as err:
        return Check("camera", False, f"pyrealsense2 not importable ({err}); install libusb-1.0-0")
    devices = list(rs.context().query_devices())
    if not devices:
        return Check("camera", False, "no RealSense device found (USB cable, udev rule 99-ys3am-edge.rules, "
                                      "user in the plugdev group?)")
    infos = []
    for d in devices:
        info = {k: d.get_info(getattr(rs.camera_info, k)) for k in ("name", "serial_number", "firmware_version")
                if d.supports(getattr(rs.camera_info, k))}
        infos.append(info)
    wanted = [i for i in infos if not c.serial or i.get("serial_number") == c.serial]
    if not wanted:
        return Check("camera", False, f"no device with serial {c.serial} (found {infos})")
    i = wanted[0]
    return Check("camera", True,
                 f"{i.get('name')} serial {i.get('serial_number')} firmware {i.get('firmware_version')}")


def check_link(cfg) -> Check:
    b = cfg.bridge
    if b.transport == "serial":
        p = Path(b.serial_url)
        if "://" in b.serial_url:
            return Check("controller link", True, f"serial URL {b.serial_url} (not a device path: not checked)")
        if not p.exists():
            return Check("controller link", False, f"{p} does not exist (controller plugged in? udev rule for "
                                                   "/dev/ys3am-controller?)")
        if not os.access(p, os.R_OK | os.W_OK):
            return Check("controller link", False, f"{p}: no read/write permission (user in the dialout group?)")
        return Check("controller link", True, f"{p} is there and read/writable")
    if b.can_interface == "socketcan":
        sys_dir = Path("/sys/class/net") / b.can_channel
        if not sys_dir.exists():
            return Check("controller link", False, f"CAN interface {b.can_channel} does not exist "
                                                   "(CAN adapter? systemd-networkd 80-ys3am-can.network?)")
        state = (sys_dir / "operstate").read_text().strip() if (sys_dir / "operstate").exists() else "unknown"
        up = state in ("up", "unknown")
        return Check("controller link", up, f"CAN interface {b.can_channel} is {state}")
    if b.can_interface in ("virtual", "udp_multicast"):
        sim = " with the controller simulator" if b.simulate_controller else ""
        return Check("controller link", True, f"python-can {b.can_interface} bus {b.can_channel}{sim}",
                     warn=not b.simulate_controller and b.can_interface == "virtual")
    return Check("controller link", True, f"python-can {b.can_interface} {b.can_channel} (not checked further)")


def check_interlock(cfg) -> Check:
    """The safety interlock as `run` applies it, the bus probe included (nothing is sent)."""
    from firmware_bridge.transport import LinkError, open_link
    from ys3am_edge.runtime import interlock
    from ys3am_edge.runtime.bridge import link_settings

    try:
        decision = interlock.decide(cfg)
    except UserError as err:
        return Check("safety interlock", False, str(err).removeprefix("safety interlock: "))
    if decision.probe:
        try:
            with open_link(link_settings(cfg.bridge)) as link:
                other = interlock.foreign_traffic(link)
        except LinkError as err:
            return Check("safety interlock", False, f"cannot listen on the bus: {err}")
        if other is not None:
            return Check("safety interlock", False, f"{other}; the controller simulator needs a bus of its own")
    return Check("safety interlock", True, decision.line())


def check_disk(cfg, min_free_gb: float = 2.0) -> Check:
    root = Path(cfg.run.log_dir or Path(cfg.run.output_dir) / "fieldlog")
    probe = root
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    usage = shutil.disk_usage(probe)
    free = usage.free / 1e9
    writable = os.access(probe, os.W_OK)
    ok = free >= min_free_gb and writable
    why = f"{free:.1f} GB free at {probe}" + ("" if writable else ", NOT writable")
    return Check("field log disk", ok, why + (f" (need {min_free_gb:g} GB)" if free < min_free_gb else ""))


def run_doctor(config_path, out) -> int:
    first, cfg = check_config(config_path)
    checks = [first]
    if cfg is not None:
        checks += check_models(cfg)
        for fn in (check_interlock, check_hand_eye, check_camera, check_link, check_disk):
            try:
                checks.append(fn(cfg))
            except Exception as err:  # noqa: BLE001 - a check that crashes is a failed check, said plainly
                checks.append(Check(fn.__name__.removeprefix("check_"), False, f"{type(err).__name__}: {err}"))
    for c in checks:
        out.write(c.line() + "\n")
    failed = [c for c in checks if not c.ok]
    out.write(f"{len(checks) - len(failed)}/{len(checks)} checks passed\n")
    return 1 if failed else 0
