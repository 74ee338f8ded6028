"""The safety interlock: may this configuration talk to a real end-effector controller?

The one place that decides, before any link opens (`decide`), again on the bus itself before
the in-process controller simulator starts (`check_bus_is_private`), and for as long as it runs
(`watch_for_other_controllers`):

- a real controller (`bridge.simulate_controller = false`) only with a live camera
  (`camera.source = "realsense"`): synthetic (`sim`) or replayed (`recording`) scenes must never
  reach a real arm as fresh targets — unless `bridge.dry_run = true`, a bench test in which every
  target carries the dry-run flag the controller must never act on (the client sets it on every
  target, and refuses everything from the moment a controller queues one);
- the controller simulator only on a software bus (`can_interface = "virtual"` or
  `"udp_multicast"`), never on a hardware interface or a serial port (the simulator enforces this
  too, `firmware_bridge.simulator.ControllerSimulator`); a `virtual` bus is private to this process,
  on any other bus the interlock listens first and refuses to start when another node is there
  (a controller's heartbeat, CTRL_STATUS, above all): both would answer, and the real one would
  act on what it hears. While it runs, a controller frame the simulator did not send (one that
  joined later) latches a refusal in the client: STOP, and no target goes out again.

A refusal before the start is one line (`InterlockRefused`, a `UserError`: exit status 2); one
while running is one log line and the `interlock_refused` event, and `run` then exits 1. `config check`
and `run` apply the configuration rules the same way (`ys3am_edge.config_rules`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from ys3am_edge.errors import UserError

LIVE_SOURCES = ("realsense",)
SOURCE_KINDS = {"realsense": "live", "recording": "replay", "mcap": "replay", "sim": "synthetic"}
PRIVATE_INTERFACES = ("virtual",)  # python-can's virtual bus exists only inside this process
PROBE_S = 0.5  # how long to listen for other nodes: five periods of the controller's 10 Hz status


class InterlockRefused(UserError):
    pass


@dataclass(frozen=True)
class Decision:
    source: str  # camera.source
    source_kind: str  # live, replay or synthetic
    controller: str  # "real" or "simulated"
    bus: str  # what the link is, for people
    probe: bool  # listen on the bus for other nodes before the simulator starts, and watch it after
    dry_run: bool = False  # every target flagged: the controller must not act on it

    def line(self) -> str:
        probe = ", checked free of other nodes at start and watched" if self.probe else ""
        dry = ", DRY RUN (every target flagged: the controller must not act on it)" if self.dry_run else ""
        return f"{self.source_kind} source ({self.source}) -> {self.controller} controller on {self.bus}{probe}{dry}"


def _bus(b) -> str:
    return f"can:{b.can_interface}:{b.can_channel}" if b.transport == "can" else f"serial:{b.serial_url}"


def static_refusal(cfg) -> str | None:
    """Why the configuration alone breaks the interlock, or None. Depends on nothing but `cfg`."""
    from firmware_bridge.transport import SOFTWARE_CAN_INTERFACES

    source, b = cfg.camera.source, cfg.bridge
    if source not in LIVE_SOURCES and not b.simulate_controller and not b.dry_run:
        return (f"camera.source = {source!r} is not a live camera, and bridge.simulate_controller = false would "
                f"send its {SOURCE_KINDS.get(source, 'non-live')} scenes to a real arm as fresh targets; a real "
                "controller only with camera.source = 'realsense', otherwise set bridge.simulate_controller = true "
                "(on a private bus), or bridge.dry_run = true for a bench test the controller must not act on")
    if b.simulate_controller and b.transport != "can":
        return ("bridge.simulate_controller = true needs bridge.transport = 'can' on a software bus: the in-process "
                "controller simulator never opens a serial port")
    if b.simulate_controller and b.can_interface not in SOFTWARE_CAN_INTERFACES:
        return (f"bridge.simulate_controller = true on can_interface {b.can_interface!r}: the controller simulator "
                f"never opens a hardware interface (use {' or '.join(map(repr, SOFTWARE_CAN_INTERFACES))})")
    return None


def decide(cfg) -> Decision:
    """The decision for `cfg`, before anything opens; `InterlockRefused` (one line) when it may not run."""
    why = static_refusal(cfg)
    if why is not None:
        raise InterlockRefused(f"safety interlock: {why}")
    b = cfg.bridge
    sim = b.simulate_controller
    return Decision(cfg.camera.source, SOURCE_KINDS.get(cfg.camera.source, "unknown"),
                    "simulated" if sim else "real", _bus(b), probe=sim and b.can_interface not in PRIVATE_INTERFACES,
                    dry_run=b.dry_run)


def foreign_traffic(link, window_s: float = PROBE_S) -> str | None:
    """Listen on `link` (opened, nothing sent yet) for `window_s`; a description of the first other
    node heard — a controller's heartbeat above all — or None when the bus stayed quiet."""
    from firmware_bridge.protocol import CTRL_STATUS, TARGET_REPLY, database

    end = time.monotonic() + window_s
    while (left := end - time.monotonic()) > 0:
        frame = link.recv(min(left, 0.05))
        if frame is None or frame.is_error:
            continue
        if frame.arbitration_id in (CTRL_STATUS, TARGET_REPLY):
            what = "heartbeat, CTRL_STATUS" if frame.arbitration_id == CTRL_STATUS else "TARGET_REPLY"
            return f"another controller is on {link.name} (its {what} was heard)"
        try:
            name = database().get_message_by_frame_id(frame.arbitration_id).name
        except KeyError:
            name = "unknown"
        return f"another node is on {link.name} (frame 0x{frame.arbitration_id:03X} {name} was heard)"
    return None


def watch_for_other_controllers(decision: Decision, sim_link, client) -> object:
    """After the start-up check, on a shared bus: the simulator's link (returned, to build the
    simulator on) records what it sends, and `client` latches a refusal (`client.refuse`) at the
    first controller frame that is not in that record — a controller that joined later."""
    if not decision.probe:
        return sim_link
    from firmware_bridge.ownframes import OwnFrames, RecordingLink

    own = OwnFrames()
    client.own_controller = own
    return RecordingLink(sim_link, own)


def check_bus_is_private(link, decision: Decision, window_s: float = PROBE_S) -> None:
    """For a simulated controller on a shared software bus: refuse (one line) if anyone else is on it."""
    if not decision.probe:
        return
    other = foreign_traffic(link, window_s)
    if other is not None:
        raise InterlockRefused(f"safety interlock: {other}; the in-process controller simulator needs a bus of its "
                               "own (refusing to start: both would answer, and a real arm would act on the targets)")
