"""One builder for the harvest loop, used by `run`, `bench loop`, `replay` and the tests.

Whatever differs between them (where frames come from, whether there is a controller or a field
log) is an argument; how a config becomes a selector, geometry parameters, a soil tracker and a
loop is written once here, so a benchmark or a replay measures the loop the service runs.
"""

from __future__ import annotations


def simulated_controller(cfg):
    """The controller simulator and a started client on `cfg`'s bus (bench, replay, fixtures: a
    private virtual bus), after the controller's first status (up to 2 s). Close both."""
    from firmware_bridge.client import ControllerClient
    from firmware_bridge.simulator import ControllerSimulator
    from firmware_bridge.transport import open_link
    from ys3am_edge.runtime.bridge import client_settings, link_settings, simulator_settings

    ls = link_settings(cfg.bridge)
    sim = ControllerSimulator(open_link(ls), simulator_settings(cfg.bridge)).start()
    client = ControllerClient(open_link(ls), client_settings(cfg.bridge)).start()
    client.wait_link_up(2.0)
    return sim, client


def soil_tracker(cfg):
    """The soil-plane reuse of `[geometry] soil_reuse` (None: fitted on every frame)."""
    if not cfg.geometry.soil_reuse:
        return None
    from ys3am_edge.geometry.frame import SoilTracker

    return SoilTracker()


def selector(cfg, detector_card: dict | None):
    from ys3am_edge.harvest.handeye import HandEye
    from ys3am_edge.harvest.select import SelectionRules, TargetSelector
    from ys3am_edge.runtime.bridge import workspace

    return TargetSelector(SelectionRules.from_config(cfg.harvest, detector_card), HandEye.from_config(cfg.hand_eye),
                          workspace(cfg.bridge))


def freeze_start_up() -> None:
    """Take everything built so far (modules, models, sessions, the bus) out of the collector's
    sight: it lives as long as the process, and a full collection in the middle of a frame would
    otherwise scan ~50 000 start-up objects (measured: 13-20 ms per full collection, ~0 after).
    Collected first, so that nothing that is garbage already is frozen for good. For a process with
    one long-lived set of these (the service, its benchmark), not for one that builds many (a replay
    of many logs: each replay's models would stay frozen after it ends)."""
    import gc

    gc.collect()
    gc.freeze()


def harvest_loop(cfg, frames, perception, client=None, fieldlog=None, log=None, source=None,
                 pipeline: bool | None = None):
    """The loop of `cfg` over `frames` (a LatestFrame, a FrameSource, or None for `process()` calls)."""
    from ys3am_edge.geometry.stem import params_from_config
    from ys3am_edge.runtime.loop import HarvestLoop

    return HarvestLoop(frames, perception, params_from_config(cfg), selector(cfg, perception.card), client, fieldlog,
                       log=log, source=source, pipeline=cfg.run.pipeline if pipeline is None else pipeline,
                       soil=soil_tracker(cfg))
