"""Config -> firmware_bridge settings, so the bridge package itself never depends on our config."""

from __future__ import annotations

from firmware_bridge.client import ClientSettings, Workspace
from firmware_bridge.simulator import SimulatorSettings
from firmware_bridge.transport import LinkSettings
from ys3am_edge.config import BridgeConfig
from ys3am_edge.errors import UserError


def workspace(cfg: BridgeConfig) -> Workspace:
    w = cfg.workspace
    ws = Workspace(w.x_min_m, w.x_max_m, w.y_min_m, w.y_max_m, w.z_min_m, w.z_max_m)
    try:
        ws.validate()
    except ValueError as err:
        raise UserError(f"config: bridge.{err}") from None
    return ws


def link_settings(cfg: BridgeConfig) -> LinkSettings:
    return LinkSettings(cfg.transport, cfg.can_interface, cfg.can_channel, cfg.can_bitrate, cfg.can_fd,
                        cfg.serial_url, cfg.serial_baudrate)


def client_settings(cfg: BridgeConfig) -> ClientSettings:
    return ClientSettings(cfg.max_target_age_s, cfg.ack_timeout_s, cfg.retries, cfg.heartbeat_hz,
                          cfg.link_timeout_s, workspace(cfg), dry_run=cfg.dry_run)


def simulator_settings(cfg: BridgeConfig) -> SimulatorSettings:
    return SimulatorSettings(workspace(cfg), cfg.simulator.cycle_time_s, cfg.simulator.queue_size)
