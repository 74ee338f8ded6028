"""One typed, strictly validated configuration, read from a TOML file; defaults live here in code.

Every field carries its description and what is allowed. Loading rejects unknown keys, wrong types
and out-of-range values with one line naming the key path, the bad value and what is allowed
(`UserError`, exit status 2). `render_toml` writes the effective config back as commented TOML,
which is also how `systemd/ys3am-edge.toml` is produced, so the example can never drift.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

from ys3am_edge.errors import UserError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

WEATHERS = ("sunny", "cloudy", "low-light")
RESOLUTIONS = ("640x480", "848x480", "1280x720")
AUGMENTATIONS = ("gamma", "blur", "noise", "fog", "rain")


# Used when neither the config nor the detector's model card (`operating_threshold`) gives a value.
CONFIDENCE_FALLBACK = 0.3  # models.confidence
MIN_CONFIDENCE_FALLBACK = 0.4  # harvest.min_confidence


def _f(default: Any, help: str, *, range: tuple[float, float] | None = None,
       choices: tuple | None = None, factory: Any = None, unset: str | None = None) -> Any:
    """A config field. `unset`: the key is optional (default None = not set) and this says what is
    used instead; set in the file, the value given wins."""
    meta = {"help": help, "range": range, "choices": choices, "unset": unset}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class DepthSensorConfig:
    """The D435i stereo depth model used by the simulator."""

    baseline_m: float = _f(0.050, "stereo baseline of the D435i", range=(0.01, 0.2))
    subpixel: float = _f(0.08, "RMS disparity error in pixels (Intel's figure for a textured scene)",
                         range=(0.0, 1.0))
    depth_fx_px: float = _f(446.8, "focal length of the depth imager in pixels (848x480, HFOV 87 deg)",
                            range=(100.0, 2000.0))
    min_z_m: float = _f(0.195, "closer than this the D435i returns no depth (min-Z at 848x480)",
                        range=(0.05, 1.0))
    max_z_m: float = _f(6.0, "farther than this depth is dropped", range=(1.0, 65.0))
    thin_px: float = _f(3.5, "objects narrower than this many depth pixels tend to lose depth",
                        range=(0.0, 20.0))
    flying_pixel_prob: float = _f(0.35, "probability that a pixel on a depth edge becomes a flying pixel",
                                  range=(0.0, 1.0))


@dataclass
class SimConfig:
    """Synthetic D435i frames of an asparagus ridge with exact ground truth."""

    weather: str = _f("mixed", "lighting: one of the weathers, or 'mixed' to cycle through them",
                      choices=WEATHERS + ("mixed",))
    resolution: str = _f("640x480", "color (and aligned depth) resolution", choices=RESOLUTIONS)
    seed: int = _f(0, "base seed; frame i of seed s is the same bytes on every machine",
                   range=(0, 2**31 - 1))
    augment: list = _f(None, "paper augmentations applied at random to color",
                       choices=AUGMENTATIONS, factory=list)
    augment_prob: float = _f(0.5, "probability of each listed augmentation per frame", range=(0.0, 1.0))
    min_visible_fraction: float = _f(
        1 / 3, "spears less visible than this are left out of the YOLO/COCO labels (paper: > 2/3 "
        "occluded not labelled); they stay in the per-frame truth", range=(0.0, 1.0))
    min_visible_pixels: int = _f(40, "spears with fewer visible pixels are left out of YOLO/COCO labels",
                                 range=(0, 100000))
    depth: DepthSensorConfig = _f(None, "depth sensor model", factory=DepthSensorConfig)


# Harvest grades (paper: processing 14-21 cm, domestic market 25-28 cm, northern winter market
# 30-35 cm): the length window and the thinnest base diameter cut. A spear longer than the window is
# still cut (it is over-ripe, counted as such); "custom" takes min_length_m/max_length_m as set.
GRADES = {"processing": (0.14, 0.21, 0.008), "domestic": (0.25, 0.28, 0.010), "winter": (0.30, 0.35, 0.010),
          "custom": (0.14, 1.0, 0.0)}


@dataclass
class HarvestGatesConfig:
    """Plausibility gates: a modelled stem becomes a target only with a spear's shape (each failed
    gate is a reason code counted in the summary)."""

    min_radius_m: float = _f(0.004, "section radius at least this (weed blades, fern needles are thinner)",
                             range=(0.0, 0.05))
    max_radius_m: float = _f(0.013, "section radius at most this", range=(0.001, 0.1))
    max_tip_growth: float = _f(1.15, "the upper half's mean radius at most this times the lower half's, "
                               "plus radius_noise_m (two spears merged in a V grow toward the top)",
                               range=(1.0, 10.0))
    radius_noise_m: float = _f(0.0012, "radius noise allowed by the tip-growth gate", range=(0.0, 0.02))
    max_taper: float = _f(0.10, "(base radius - radius below the head) / length at most this",
                          range=(0.0, 1.0))
    max_bend: float = _f(0.08, "largest offset of the section centres from the base-top chord, per metre "
                         "of length (spears bend up to ~12 deg)", range=(0.0, 1.0))
    bend_floor_m: float = _f(0.006, "...plus this on any spear (depth noise)", range=(0.0, 0.1))
    min_mask_pixels: int = _f(120, "a mask with fewer pixels is too little to trust", range=(0, 1000000))
    min_mask_in_box: float = _f(0.9, "share of the mask inside its detection's box at least this",
                                range=(0.0, 1.0))
    max_two_ridges: float = _f(0.25, "share of the mask's bins showing two ridges at most this, else `merged`",
                               range=(0.0, 1.0))
    max_base_gap_m: float = _f(0.04, "the modelled base at most this below the lowest seen point",
                               range=(0.0, 0.5))
    max_base_height_m: float = _f(0.04, "the modelled base at most this from the frame's soil plane",
                                  range=(0.0, 0.5))
    max_tilt_deg: float = _f(35.0, "spears grow within this of vertical (IMU gravity, else the soil normal)",
                             range=(0.0, 90.0))
    max_soil_tilt_deg: float = _f(30.0, "the soil plane's normal within this of gravity, else the frame's "
                                  "stems are rejected (soil_not_level)", range=(0.0, 90.0))


@dataclass
class HarvestConfig:
    """Where and what to cut."""

    cut_height_m: float = _f(0.02, "cut point height above the soil along the stem (negative: below)",
                             range=(-0.05, 0.15))
    grade: str = _f("processing", "harvest grade: processing 14-21 cm (base >= 8 mm), domestic 25-28 cm "
                    "(>= 10 mm), winter 30-35 cm (>= 10 mm), or custom (min_length_m/max_length_m); longer "
                    "than the window is still cut and reported over-ripe", choices=tuple(GRADES))
    min_length_m: float | None = _f(None, "harvest spears at least this long", range=(0.0, 1.0),
                                    unset="the grade's lower bound")
    max_length_m: float | None = _f(None, "longer than this is over-ripe (still cut, reported)",
                                    range=(0.0, 2.0), unset="the grade's upper bound")
    min_base_diameter_m: float | None = _f(None, "thinner spears (diameter at the cut) are not cut",
                                           range=(0.0, 0.05), unset="the grade's")
    max_cut_uncertainty_m: float = _f(0.02, "skip spears whose cut point is less certain than this",
                                      range=(0.001, 0.5))
    min_confidence: float | None = _f(
        None, "skip spears the detector is less sure of", range=(0.0, 1.0),
        unset=f"the detector model card's operating_threshold.conf, else {MIN_CONFIDENCE_FALLBACK}")
    confirm_frames: int = _f(2, "a tracked spear becomes a target only after this many consistent frames "
                             "(2 measured better than 3 on the tuning sequences: docs/harvest.md)",
                             range=(1, 100))
    track_radius_m: float = _f(0.03, "a stem whose base (field frame) is within this of a track's is that "
                               "spear", range=(0.001, 0.5))
    track_sent_radius_m: float = _f(
        0.015, "...within this of a sent track's, unless its length is off by more than twice "
        "track_length_tolerance_m; farther (up to track_radius_m) only when its length agrees within it: a "
        "neighbour of a cut spear is not taken for it (docs/harvest.md)", range=(0.001, 0.5))
    track_axis_deg: float = _f(25.0, "...and whose axis is within this angle of the track's", range=(0.0, 180.0))
    track_sent_axis_deg: float = _f(
        5.0, "...and, for a sent track, within this angle: what stands where a spear was cut is a neighbour "
        "from the same crown unless it stands as the cut spear stood (docs/harvest.md)", range=(0.0, 180.0))
    inferred_base_extra_frames: int = _f(
        3, "a confirmed spear whose base the current view hides (base extrapolated to the soil) waits for a "
        "view of its base or this many more consistent frames (awaiting_base; 0: send at once; "
        "docs/harvest.md)", range=(0, 100))
    track_length_tolerance_m: float = _f(0.04, "lengths of one spear across frames agree within this, else "
                                         "inconsistent_length", range=(0.0, 1.0))
    track_forget_frames: int = _f(45, "a track not seen for this many frames ends (a sent one is kept "
                                  "for the whole run)", range=(1, 100000))
    order: str = _f("leaving_first", "target order: leaving_first (smallest robot x first: the harvester "
                    "drives along +x, those leave the workspace first) or nearest (to the workspace centre)",
                    choices=("leaving_first", "nearest"))
    gates: HarvestGatesConfig = _f(None, "plausibility gates", factory=HarvestGatesConfig)


@dataclass
class GeometryConfig:
    """The section model (paper section 2.6) and depth completion."""

    epsilon_m: float = _f(0.005, "adaptive sections: add sections until MAX(RMSE_i) is below this",
                          range=(0.0005, 0.05))
    min_sections: int = _f(4, "first section count tried", range=(1, 20))
    max_sections: int = _f(10, "most sections", range=(1, 40))
    min_depth_pixels: int = _f(15, "a spear with fewer valid depth pixels in its eroded mask is rejected",
                               range=(1, 100000))
    max_distance_m: float = _f(2.0, "depth beyond this is ignored (paper: 2 m)", range=(0.3, 10.0))
    completion_iterations: int = _f(8, "most 9x9 dilation rounds of the depth completion", range=(1, 100))
    soil_reuse: bool = _f(True, "reuse the last soil plane while a check on a few hundred soil pixels still "
                          "fits it (refit when it fails): the soil plane is the largest per-frame geometry cost")
    tip_out_of_view: bool = _f(True, "model a spear whose tip runs out of the image from its visible part (its "
                               "length a lower bound: a tall spear under a low camera); false: reject any mask on "
                               "the image border. A mask on the border near its base is always rejected")
    border_margin: float = _f(0.025, "a mask within this fraction of its longer side (at least 2 px) of an image "
                              "edge counts as on the border: the segmenter draws each mask on its box's crop resampled "
                              "to 64 px, so the mask's edge is uncertain by about 1.5 crop pixels; masks of mother "
                              "stalks that run out of the image stopped 3-7 px short of the edge and were sent as "
                              "spears (0: only pixels on the edge count)", range=(0.0, 0.2))


@dataclass
class RunConfig:
    """The main job (`ys3am-edge run`)."""

    output_dir: str = _f("ys3am-output", "where the main job writes its outputs")
    workers: int = _f(0, "worker processes for rendering (0: one per core)", range=(0, 64))
    duration_s: float = _f(0.0, "stop after this many seconds (0: run until stopped)", range=(0.0, 1e7))
    status_interval_s: float = _f(1.0, "live status line / systemd STATUS= every this many seconds",
                                  range=(0.1, 3600.0))
    log_dir: str = _f("", "field log folder ('' = OUTPUT_DIR/fieldlog)")
    log_images: str = _f("all", "which processed frames get their color, depth and masks in the field log: all, "
                         "every_n (one every log_images_every frames) or none", choices=("all", "every_n", "none"))
    log_color: str = _f("jpeg", "color images in the field log: jpeg (quality 90, ~95 KB a frame) or png (lossless, "
                        "~4x larger: a replay then sees exactly the pixels the loop saw)", choices=("jpeg", "png"))
    log_images_every: int = _f(30, "with log_images = every_n: images of a processed frame at least this many "
                               "frames after the last one that had them (0: never)", range=(0, 100000))
    log_max_mb: float = _f(0.0, "stop writing images to this run's field log when it holds this many MB (0: only "
                           "log_keep_gb limits it)", range=(0.0, 1e7))
    log_keep_gb: float = _f(50.0, "all runs' field logs together are kept under this many GB, the oldest runs "
                            "removed first, never the current one (0: keep everything)", range=(0.0, 1e6))
    metrics_port: int = _f(0, "serve Prometheus metrics on 127.0.0.1:PORT (0: off)", range=(0, 65535))
    pipeline: bool = _f(False, "detect and segment the next frame on a second thread while this one is modelled "
                        "(both cores); chosen by `ys3am-edge bench loop`, see docs/loop-speed.md")


@dataclass
class CameraConfig:
    """Where frames come from."""

    source: str = _f("sim", "sim (the simulator, embedded default), realsense (a live D435i), recording "
                     "(a .bag/.db3 file) or mcap (a field log, played like a recording)",
                     choices=("sim", "realsense", "recording", "mcap"))
    resolution: str = _f("640x480", "color and depth stream size (depth is aligned to color)", choices=RESOLUTIONS)
    fps: int = _f(30, "frame rate of both streams", choices=(6, 15, 30, 60, 90))
    serial: str = _f("", "serial number of the D435i to use ('' = the first one found)")
    recording_path: str = _f("", "the .bag or .db3 file the recording source plays (source = mcap: the field "
                             "log, a .mcap file or a run folder)")
    filters: list = _f(None, "librealsense post-processing on depth before alignment", factory=list,
                       choices=("spatial", "temporal", "hole_filling"))
    use_imu: bool = _f(True, "read the D435i accelerometer for the gravity direction")
    frame_timeout_s: float = _f(1.0, "a read waits this long for a frame before it counts a timeout",
                                range=(0.05, 30.0))
    reconnect_backoff_s: float = _f(0.25, "first wait before reopening a failed camera (doubles each time)",
                                    range=(0.0, 60.0))
    reconnect_backoff_max_s: float = _f(8.0, "longest wait between reopen attempts", range=(0.0, 600.0))
    hardware_reset_after: int = _f(3, "hardware-reset the camera after this many failures in a row (0: never)",
                                   range=(0, 1000))
    sim_pool_frames: int = _f(32, "frames the simulated camera renders at start and then serves in a loop",
                              range=(1, 10000))
    sim_mode: str = _f("pool", "the simulated camera's frames: pool (independent random scenes) or sequence (one "
                       "driving sequence along the ridge, with the odometry the harvester would report)",
                       choices=("pool", "sequence"))
    sim_speed_mps: float = _f(0.2, "sim_mode = sequence: driving speed along the ridge", range=(0.0, 0.5))


@dataclass
class ModelsConfig:
    """The ONNX models (each with its model card beside it).

    `confidence` here and `harvest.min_confidence` are optional: left out, both take the detector
    card's `operating_threshold.conf` (chosen on labelled images by `ys3am-edge models threshold
    --write`), or the fallbacks 0.3 / 0.4 when the card has none; set in the file, the file wins.
    `config show` prints the value in use and where it came from (ys3am_edge/perception/operating.py)."""

    detector: str = _f("models/ys3am-lite0-320-int8.onnx", "detector model (relative paths: from the "
                       "package's install folder first, then the working directory)")
    segmenter: str = _f("models/ys3am-seg5-lite0-64-int8.onnx", "box-prompted segmenter model")
    provider: str = _f("cpu", "ONNX Runtime execution provider", choices=("cpu", "cuda", "tensorrt", "openvino"))
    detector_threads: int = _f(2, "intra-op threads of the detector session (EfficientNet-Lite0 int8 at 320 px on "
                               "2 cores: 8.3 ms with 2 threads, 11.5 ms with 1; docs/loop-speed.md)", range=(1, 64))
    segmenter_threads: int = _f(2, "intra-op threads of the segmenter session (one batch of crops; 10 crops on 2 "
                                "cores: 6.9 ms with 2 threads, 8.5 ms with 1)", range=(1, 64))
    confidence: float | None = _f(
        None, "detections below this score are dropped", range=(0.01, 0.99),
        unset=f"the detector model card's operating_threshold.conf, else {CONFIDENCE_FALLBACK}")
    iou: float = _f(0.5, "non-maximum suppression IoU", range=(0.05, 0.95))
    detector_view_width_px: int | None = _f(
        None, "the frame is scaled to this width for the detector; above the model's input width (320) it is "
        "covered by overlapping tiles of the model's size (480: two tiles, spears 1.5x larger on the input, "
        "about 3x the detector time; docs/perception-field.md sections 28 and 30); a free-width model "
        "(export detector --free-width) runs it in one pass (section 33)", range=(32, 4096),
        unset="the detector model card's view_width_px (the view it was trained for), else the model's input "
        "width (one letterboxed pass)")
    max_spears: int = _f(20, "at most this many detections (highest scores) go on to segmentation",
                         range=(1, 200))


@dataclass
class HandEyeConfig:
    """camera_color_optical_frame -> robot base frame (hand-eye calibration): p_robot = R p_cam + t.
    R from roll, pitch, yaw about the robot's x, y, z axes (applied in that order, extrinsic)."""

    tx_m: float = _f(0.0, "camera origin in the robot frame, x", range=(-5.0, 5.0))
    ty_m: float = _f(0.0, "camera origin in the robot frame, y", range=(-5.0, 5.0))
    tz_m: float = _f(0.0, "camera origin in the robot frame, z", range=(-5.0, 5.0))
    roll_deg: float = _f(180.0, "rotation about robot x (180: camera looking down, robot z up)",
                         range=(-360.0, 360.0))
    pitch_deg: float = _f(0.0, "rotation about robot y", range=(-360.0, 360.0))
    yaw_deg: float = _f(0.0, "rotation about robot z", range=(-360.0, 360.0))


@dataclass
class WorkspaceConfig:
    """Reachable box of the end-effector in the robot base frame; targets outside are never sent."""

    x_min_m: float = _f(-0.35, "reachable x from", range=(-3.2, 3.2))
    x_max_m: float = _f(0.35, "reachable x to", range=(-3.2, 3.2))
    y_min_m: float = _f(-0.35, "reachable y from", range=(-3.2, 3.2))
    y_max_m: float = _f(0.35, "reachable y to", range=(-3.2, 3.2))
    z_min_m: float = _f(-0.75, "reachable z from", range=(-3.2, 3.2))
    z_max_m: float = _f(-0.25, "reachable z to", range=(-3.2, 3.2))


@dataclass
class ControllerSimConfig:
    """The controller simulator used by the embedded default and `bridge sim-controller`."""

    cycle_time_s: float = _f(3.44, "time per cut (a delta-arm asparagus harvester reports 3.44 s)",
                             range=(0.001, 60.0))
    queue_size: int = _f(4, "targets the controller holds before it answers busy", range=(1, 255))


@dataclass
class BridgeConfig:
    """The link to the end-effector controller (firmware_bridge)."""

    transport: str = _f("can", "how the controller is reached", choices=("can", "serial"))
    can_interface: str = _f("virtual", "python-can interface: socketcan, pcan, slcan, virtual, udp_multicast ...")
    can_channel: str = _f("ys3am", "python-can channel (can0, PCAN_USBBUS1, a virtual bus name ...)")
    can_bitrate: int = _f(500000, "CAN bitrate, bit/s (ignored by virtual and udp_multicast)",
                          range=(10000, 1000000))
    can_fd: bool = _f(False, "send CAN FD frames (the messages are classic 8-byte frames either way)")
    serial_url: str = _f("/dev/ys3am-controller", "pyserial URL of the controller (the udev rule's stable name)")
    serial_baudrate: int = _f(1000000, "serial baud rate", range=(9600, 12000000))
    max_target_age_s: float = _f(0.25, "never send a target older than this, from frame capture",
                                 range=(0.01, 5.0))
    ack_timeout_s: float = _f(0.05, "wait this long for the controller's answer to one try", range=(0.001, 5.0))
    retries: int = _f(2, "tries after the first before giving up on a target", range=(0, 10))
    heartbeat_hz: float = _f(10.0, "host heartbeat rate", range=(1.0, 100.0))
    link_timeout_s: float = _f(0.35, "link is down after this long without controller status", range=(0.05, 10.0))
    simulate_controller: bool = _f(True, "run the controller simulator in this process on the configured bus "
                                   "(the embedded default; false on the harvester)")
    dry_run: bool = _f(False, "bench test: every target carries the dry-run flag, which a controller must never act "
                       "on (no motion, no cut); only with it may a real controller take targets from a sim, "
                       "recording or replay source")
    workspace: WorkspaceConfig = _f(None, "reachable workspace", factory=WorkspaceConfig)
    simulator: ControllerSimConfig = _f(None, "controller simulator", factory=ControllerSimConfig)


@dataclass
class Config:
    sim: SimConfig = _f(None, "simulator", factory=SimConfig)
    harvest: HarvestConfig = _f(None, "harvest", factory=HarvestConfig)
    geometry: GeometryConfig = _f(None, "stem geometry", factory=GeometryConfig)
    run: RunConfig = _f(None, "main job", factory=RunConfig)
    camera: CameraConfig = _f(None, "camera", factory=CameraConfig)
    models: ModelsConfig = _f(None, "models", factory=ModelsConfig)
    hand_eye: HandEyeConfig = _f(None, "camera to robot transform", factory=HandEyeConfig)
    bridge: BridgeConfig = _f(None, "end-effector link", factory=BridgeConfig)


# ---------------------------------------------------------------------------------------------
def _describe_allowed(tp: Any, meta: dict) -> str:
    if meta.get("choices"):
        names = ", ".join(repr(c) for c in meta["choices"])
        return f"a list of values from {names}" if tp is list else f"one of {names}"
    kind = {int: "an integer", float: "a number", str: "a string", bool: "true or false",
            list: "a list"}.get(tp, str(tp))
    if meta.get("range"):
        lo, hi = meta["range"]
        kind += f" in [{lo}, {hi}]" if tp is int else f" in [{lo:g}, {hi:g}]"
    return kind


def _check_value(path: str, value: Any, tp: Any, meta: dict) -> Any:
    allowed = _describe_allowed(tp, meta)
    bad = UserError(f"config: {path} = {value!r} is not allowed; expected {allowed}")
    if tp is bool:
        if not isinstance(value, bool):
            raise bad
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise bad
        value = float(value)
    elif tp is str:
        if not isinstance(value, str):
            raise bad
    elif tp is list:
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise bad
        if meta.get("choices") and any(v not in meta["choices"] for v in value):
            raise bad
        return list(value)
    if meta.get("choices") and value not in meta["choices"]:
        raise bad
    if meta.get("range"):
        lo, hi = meta["range"]
        if not (lo <= value <= hi):
            raise bad
    return value


def _build(cls: type, data: dict, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise UserError(f"config: {prefix or 'top level'} must be a table, got {data!r}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        path = f"{prefix}{key}"
        if key not in fields:
            raise UserError(f"config: unknown key {path!r}; allowed here: {', '.join(fields)}")
        tp = _plain(hints[key])
        if dataclasses.is_dataclass(tp):
            kwargs[key] = _build(tp, value, path + ".")
        else:
            kwargs[key] = _check_value(path, value, tp, dict(fields[key].metadata))
    return cls(**kwargs)


def parse_config(data: dict) -> Config:
    """Validate a TOML-like dict into a Config (defaults for what is absent), then the rules that
    span several keys (`config_rules`: ordered ranges, source <-> path, the safety interlock)."""
    from ys3am_edge.config_rules import check

    cfg = _build(Config, data, "")
    check(cfg)
    return cfg


def load_config(path: str | Path | None) -> Config:
    """Load and validate `path`; None gives the embedded defaults."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise UserError(f"config: {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise UserError(f"config: {path}: cannot read ({err})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise UserError(f"config: {path}: not valid TOML ({err})") from None
    return parse_config(data)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(v)


HEADER = """\
# ys3am-edge configuration (TOML). Every key is optional: what is left out takes the default shown.
# Unknown keys, wrong types and out-of-range values are rejected at start-up, naming the key.
# Check a file with `ys3am-edge config check FILE`; print the effective config with `config show FILE`.
# This file is generated by `ys3am-edge config show` and is tested to match it (`config show` also
# says, for a key left unset, the value in use and where it comes from).

"""


def _plain(tp: Any) -> Any:
    """`float | None` (an optional key) -> float; other types unchanged."""
    args = [a for a in getattr(tp, "__args__", ()) if a is not type(None)]
    return args[0] if len(args) == 1 and type(None) in getattr(tp, "__args__", ()) else tp


def render_toml(cfg: Any, comments: bool = True, effective: dict[str, dict] | None = None) -> str:
    """The config as TOML; with `comments`, each key is preceded by its help and allowed values.
    A key that is not set is left out, or with `comments` written as a comment saying what is used
    instead; `effective` ({"models.confidence": {"value", "source"}, ...}) adds the value in use and
    where it came from."""
    return (HEADER if comments else "") + _render_table(cfg, comments, "", effective or {})


def _render_table(cfg: Any, comments: bool, _prefix: str, effective: dict | None = None) -> str:
    hints = get_type_hints(type(cfg))
    scalars, tables = [], []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        tp = _plain(hints[f.name])
        if dataclasses.is_dataclass(tp):
            tables.append((f, value))
            continue
        unset, eff = f.metadata.get("unset"), (effective or {}).get(f"{_prefix}{f.name}")
        if comments:
            opt = f"; optional, not set: {unset}" if unset else ""
            scalars.append(f"# {f.metadata['help']} ({_describe_allowed(tp, dict(f.metadata))}{opt})")
        if value is None:
            if comments:
                scalars.append(f"# {f.name} is not set" + (f": {_toml_value(eff['value'])} from the {eff['source']}"
                                                           if eff else ""))
            continue
        scalars.append(f"{f.name} = {_toml_value(value)}")
        if comments and eff and unset:
            scalars.append("# (set here: the model card's value is not used)")
    out = []
    if scalars:
        if _prefix:
            out.append(f"[{_prefix.rstrip('.')}]")
        out.extend(scalars)
        out.append("")
    for f, value in tables:
        if comments:
            out.append(f"# --- {_prefix}{f.name}: {f.metadata['help']}")
        out.append(_render_table(value, comments, f"{_prefix}{f.name}.", effective))
    return "\n".join(out).rstrip("\n") + "\n"
