"""`ys3am-edge bridge ...`: the controller simulator, the bus monitor and the one-target test send."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from ys3am_edge.config import load_config
from ys3am_edge.errors import UserError


def _fault(text: str):
    from firmware_bridge.simulator import parse_fault

    try:
        return parse_fault(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _positive(kind: type):
    """argparse type: a `kind` (int or float) above zero and finite, else a one-line error (exit 2)."""

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") \
                from None
        if not (v > 0 and v != float("inf")):
            raise argparse.ArgumentTypeError(f"{text} must be above 0")
        return v

    return parse


def _vector(text: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3:
        raise argparse.ArgumentTypeError(f"{text!r} is not three comma-separated numbers, e.g. 0,0,-1")
    return v  # type: ignore[return-value]


def _link_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, help="TOML config file; its [bridge] section gives the defaults")
    p.add_argument("--transport", choices=("can", "serial"), help="default: config bridge.transport")
    p.add_argument("--interface", help="python-can interface, e.g. socketcan, pcan, udp_multicast (default: config)")
    p.add_argument("--channel", help="python-can channel, e.g. can0 (default: config)")
    p.add_argument("--bitrate", type=_positive(int), help="CAN bitrate in bit/s (default: config)")
    p.add_argument("--fd", action="store_true", default=None, help="send CAN FD frames")
    p.add_argument("--serial-url", help="pyserial URL, e.g. /dev/ttyACM0 (default: config)")


def add_parser(sub) -> None:
    bridge = sub.add_parser("bridge", help="the end-effector link: controller simulator, monitor, test send")
    bsub = bridge.add_subparsers(dest="bridge_command", metavar="ACTION")
    bsub.required = True

    sim = bsub.add_parser("sim-controller", help="run the controller simulator in the foreground")
    _link_options(sim)
    sim.add_argument("--pty", action="store_true",
                     help="serial only: make a pty cable and print the path the host should open")
    sim.add_argument("--cycle-time", type=_positive(float), help="seconds per cut (default: config, 3.44)")
    sim.add_argument("--fault", type=_fault, action="append", default=[],
                     help="switch a fault on, e.g. drop=0.2, delay_s=0.1, corrupt_crc=0.1, duplicate=0.5, "
                          "reorder, silent, reject=busy, estop, bus_off (repeatable)")
    sim.add_argument("--duration", type=_positive(float), help="stop after this many seconds (default: until Ctrl-C)")

    mon = bsub.add_parser("monitor", help="decode live traffic with the DBC, one line per frame")
    _link_options(mon)
    mon.add_argument("--duration", type=_positive(float), help="stop after this many seconds")
    mon.add_argument("--count", type=_positive(int), help="stop after this many frames")

    res = bsub.add_parser("resume", help="the operator's resume after an e-stop: clears the latch the running "
                          "service holds (it then sends RESUME to the controller)")
    res.add_argument("--config", type=Path, help="the service's config (the latch file is in run.output_dir)")

    send = bsub.add_parser("send", help="send one test target (robot frame, metres) and wait for its answer")
    _link_options(send)
    send.add_argument("--x", type=float, required=True, help="metres, robot base frame")
    send.add_argument("--y", type=float, required=True, help="metres")
    send.add_argument("--z", type=float, required=True, help="metres")
    send.add_argument("--approach", type=_vector, default=(0.0, 0.0, -1.0), help="direction, default 0,0,-1")
    send.add_argument("--radius", type=float, default=0.006, help="stem radius, metres")
    send.add_argument("--length", type=float, default=0.20, help="stem length, metres")
    send.add_argument("--wait", type=_positive(float), default=2.0, help="seconds to wait for the controller's status")


def _settings(args):
    from ys3am_edge.runtime.bridge import link_settings

    cfg = load_config(args.config)
    ls = link_settings(cfg.bridge)
    over = {k: v for k, v in (("transport", args.transport), ("interface", args.interface),
                              ("channel", args.channel), ("bitrate", args.bitrate), ("fd", args.fd),
                              ("serial_url", args.serial_url)) if v is not None}
    return cfg, dataclasses.replace(ls, **over)


def _open(ls):
    from firmware_bridge.transport import LinkError, open_link

    try:
        return open_link(ls)
    except LinkError as err:
        raise UserError(str(err)) from None


def run(args) -> int:
    from firmware_bridge import tools
    from ys3am_edge.runtime.bridge import client_settings, simulator_settings

    if args.bridge_command == "resume":
        from ys3am_edge.runtime.estop import clear_latch, latch_path

        latch = latch_path(load_config(args.config))
        why = clear_latch(latch)
        if why is None:
            print(f"no e-stop latched ({latch} does not exist)")
            return 0
        print(f"e-stop latch cleared ({why}); the running service resumes the controller")
        return 0
    cfg, ls = _settings(args)
    if args.bridge_command == "monitor":
        if ls.transport == "can" and ls.interface == "virtual":
            print("note: the virtual bus is per process; to watch another process use udp_multicast or socketcan")
        with _open(ls) as link:
            n = tools.monitor(link, args.duration, args.count)
        print(f"{n} frames")
        return 0
    if args.bridge_command == "send":
        from firmware_bridge.tools import TestTarget

        t = TestTarget((args.x, args.y, args.z), args.approach, args.radius, args.length)
        return tools.send_one(_open(ls), client_settings(cfg.bridge), t, args.wait)
    from firmware_bridge.simulator import Faults

    settings = simulator_settings(cfg.bridge)
    if args.cycle_time is not None:
        if not args.cycle_time > 0:
            raise UserError(f"--cycle-time {args.cycle_time} must be above 0")
        settings = dataclasses.replace(settings, cycle_time_s=args.cycle_time)
    faults = Faults()
    for name, value in args.fault:
        setattr(faults, name, value)
    cable = None
    if args.pty:
        if ls.transport != "serial":
            raise UserError("--pty needs --transport serial")
        from firmware_bridge.ptycable import PtyCable

        cable = PtyCable()
        ls = dataclasses.replace(ls, serial_url=cable.ends[1])
        print(f"controller simulator on a pty cable: point the host at {cable.ends[0]}", flush=True)
    print(f"controller simulator on {ls.transport} "
          f"({ls.interface + ':' + ls.channel if ls.transport == 'can' else ls.serial_url}), "
          f"cycle {settings.cycle_time_s:g} s, faults: "
          f"{', '.join(f'{k}={v}' for k, v in args.fault) or 'none'}", flush=True)
    from firmware_bridge.transport import hardware_reason

    hw = hardware_reason(ls)
    if hw is not None:  # checked before anything opens; the simulator itself refuses such a link too
        if cable is not None:
            cable.close()
        raise UserError(f"the controller simulator never opens a hardware interface: {hw}")
    import signal

    def _terminate(_signum, _frame):  # SIGTERM (systemd, kill) ends it like Ctrl-C: with its summary
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _terminate)
    try:
        counters = tools.run_sim_controller(_open(ls), settings, faults, args.duration)
    finally:
        if cable is not None:
            cable.close()
    print("summary: " + (", ".join(f"{k} {v}" for k, v in sorted(counters.items())) or "no traffic"))
    return 0
