"""`ys3am-edge replay LOG`: the harvest loop again on a field log's frames, and what came out different.

The loop is the service's own (`runtime/build.py`), fed every logged frame that has its images
(`camera/fieldlog_source.py`), with the controller simulator on a private virtual bus: a replayed
scene never reaches a real arm (the interlock says so too: `mcap` is a replay source). The config
is the one the log was made with (its run metadata) unless one is given; the models likewise.

Compared per frame against the log: the number of detections, each stem's status and cut point,
and the targets handed over (their robot-frame positions). With the same models and config and a
lossless color log the targets come out exactly the same (tests/test_replay.py); with JPEG color
(the default log) the detector sees slightly different pixels, and the report says where that
changed anything. Targets are compared as chosen, not by the controller's answer: that depends on
timing, and the replay's controller is a simulator.
"""

from __future__ import annotations

import json
import time
import uuid
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import tomllib

from ys3am_edge.errors import UserError

POSITION_TOL_M = 1e-4  # logged positions are rounded to 10 um; a changed model moves them by mm
MAX_LISTED = 200  # differences listed in full (all are counted)


@dataclass
class ReplayReport:
    log: str
    frames: int = 0  # replayed
    frames_without_images: int = 0  # logged, but not replayable (no color/depth in the log)
    frames_differing: int = 0
    detections_logged: int = 0
    detections_replayed: int = 0
    stems_ok_logged: int = 0
    stems_ok_replayed: int = 0
    stems_changed: int = 0  # status changed, or the cut point moved by more than the tolerance
    max_cut_point_shift_m: float = 0.0  # among stems ok both times
    targets_logged: int = 0
    targets_replayed: int = 0
    targets_matched: int = 0  # same frame, same position within POSITION_TOL_M
    differences: list = field(default_factory=list)  # the first MAX_LISTED, per frame
    outputs: list = field(default_factory=list)  # per frame: what the replay made (`frame_outputs`), for refs
    config_from: str = ""
    models: dict = field(default_factory=dict)
    elapsed_s: float = 0.0

    @property
    def identical(self) -> bool:
        return self.frames > 0 and self.frames_differing == 0

    def to_json(self) -> dict:
        d = asdict(self)
        del d["outputs"]
        return {**d, "identical": self.identical}

    def text(self) -> str:
        lines = [f"replay of {self.log}: {self.frames} frames in {self.elapsed_s:.1f} s"
                 + (f" ({self.frames_without_images} logged without images, not replayed)"
                    if self.frames_without_images else ""),
                 f"  config: {self.config_from}; detector {self.models.get('detector')}, segmenter "
                 f"{self.models.get('segmenter')}",
                 f"  detections: logged {self.detections_logged}, replayed {self.detections_replayed}",
                 f"  stems ok: logged {self.stems_ok_logged}, replayed {self.stems_ok_replayed}; changed "
                 f"{self.stems_changed}; largest cut-point shift {self.max_cut_point_shift_m * 1e3:.2f} mm",
                 f"  targets: logged {self.targets_logged}, replayed {self.targets_replayed}, the same "
                 f"{self.targets_matched}",
                 "  identical to the log" if self.identical else
                 f"  {self.frames_differing} of {self.frames} frames differ:"]
        for d in self.differences[:20]:
            lines.append(f"    frame {d['sequence']}: " + "; ".join(d["what"]))
        if self.frames_differing > 20:
            lines.append(f"    ... ({self.frames_differing - 20} more with --json)")
        return "\n".join(lines) + "\n"


def config_of_log(path) -> tuple[object, str]:
    """The Config a log was made with (its run metadata), and where it came from."""
    from ys3am_edge.config import parse_config
    from ys3am_edge.fieldlog.reader import LogReader

    reader = LogReader(path)
    info = reader.run_info()  # run.json beside the MCAP files of a run folder
    if info is None:  # a lone .mcap file: its metadata record (read through, as an unfinished file allows)
        for _ in reader.messages(["/summary"]):
            pass
        info = reader.run_info()
    if isinstance(info, dict) and "json" in info and "config" not in info:
        info = json.loads(info["json"])
    text = (info or {}).get("config") if isinstance(info, dict) else None
    if not text:
        raise UserError(f"{path}: the log holds no config (run metadata); give one with --config")
    try:
        return parse_config(tomllib.loads(text)), "the log's own"
    except (tomllib.TOMLDecodeError, UserError) as err:
        raise UserError(f"{path}: the config in the log cannot be read ({err}); give one with --config") from None


def replay_config(cfg, log_path, detector: str | None = None, segmenter: str | None = None):
    """`cfg` made safe and self-contained for a replay: the log as the source, the controller
    simulator on a private virtual bus, no metrics port, nothing written unless asked."""
    b = cfg.bridge
    models = replace(cfg.models, **({"detector": detector} if detector else {}),
                     **({"segmenter": segmenter} if segmenter else {}))
    return replace(cfg, models=models,
                   camera=replace(cfg.camera, source="mcap", recording_path=str(log_path)),
                   bridge=replace(b, transport="can", can_interface="virtual", simulate_controller=True,
                                  can_channel=f"replay-{uuid.uuid4().hex}"),
                   run=replace(cfg.run, metrics_port=0))


def _box(b) -> str:
    return f"({b[0]:.0f},{b[1]:.0f})"


def compare_frame(logged, res, report: ReplayReport) -> list[str]:
    """What differs between a logged frame and its replay (and the counts into `report`)."""
    import numpy as np

    from ys3am_edge.eval.detect import iou_matrix

    what = []
    rec = logged.record
    n_log = len(rec.get("detections") or [])
    report.detections_logged += n_log
    report.detections_replayed += res.detections
    if n_log != res.detections:
        what.append(f"detections {n_log} -> {res.detections}")
    # stems are paired by their detection boxes (label numbers follow the detection order, which a
    # changed score can reorder), greedily by IoU >= 0.5
    log_stems = [s for s in rec.get("stems") or [] if (s.get("instance") or {}).get("box")]
    new_inst = [i for i in res.instances if i.stem is not None and i.detection is not None]
    report.stems_ok_logged += sum(s.get("status") == "ok" for s in rec.get("stems") or [])
    report.stems_ok_replayed += sum(i.stem.ok for i in res.instances if i.stem is not None)
    iou = iou_matrix([a["instance"]["box"] for a in log_stems], [b.detection.box_xyxy for b in new_inst])
    pairs = sorted(((float(iou[ia, ib]), ia, ib) for ia in range(len(log_stems)) for ib in range(len(new_inst))),
                   reverse=True)
    used_a, used_b, changed = set(), set(), 0
    for iou, ia, ib in pairs:
        if iou < 0.5 or ia in used_a or ib in used_b:
            continue
        used_a.add(ia)
        used_b.add(ib)
        a, b = log_stems[ia], new_inst[ib].stem
        if a.get("status") != b.status:
            changed += 1
            what.append(f"stem at {_box(a['instance']['box'])}: {a.get('status')} -> {b.status}")
        elif b.ok and a.get("cut_point_m") is not None:
            shift = float(np.linalg.norm(np.subtract(a["cut_point_m"], b.cut_point_m)))
            report.max_cut_point_shift_m = max(report.max_cut_point_shift_m, shift)
            if shift > POSITION_TOL_M:
                changed += 1
                what.append(f"stem at {_box(a['instance']['box'])}: cut point moved {shift * 1e3:.2f} mm")
    lost, new = len(log_stems) - len(used_a), len(new_inst) - len(used_b)
    if lost or new:
        changed += lost + new
        what.append(f"stems: {lost} logged not found again, {new} new")
    report.stems_changed += changed
    log_t = [t["position_m"] for t in logged.targets]
    new_t = [list(t.position_m) for t, _ in res.outcomes]
    report.targets_logged += len(log_t)
    report.targets_replayed += len(new_t)
    free = list(new_t)
    for p in log_t:
        hit = next((q for q in free if float(np.max(np.abs(np.subtract(p, q)))) <= POSITION_TOL_M), None)
        if hit is not None:
            free.remove(hit)
            report.targets_matched += 1
    unmatched = len(log_t) - (len(new_t) - len(free))
    if unmatched or free:
        what.append(f"targets: {unmatched} logged not chosen again, {len(free)} new")
    return what


def frame_outputs(res) -> dict:
    """What one replayed frame produced, rounded as the reference file keeps it."""
    def r(v, nd):
        return None if v is None else [round(float(x), nd) for x in v]

    return {"sequence": res.sequence, "error": res.error,
            "detections": [{"box": r(i.detection.box_xyxy, 2), "score": round(float(i.detection.score), 4)}
                           for i in res.instances if i.detection is not None],
            "stems": [{"label": i.label, "status": i.stem.status, "cut_point_m": r(i.stem.cut_point_m, 6)
                       if i.stem.ok else None} for i in res.instances if i.stem is not None],
            "targets": [r(t.position_m, 6) for t, _ in res.outcomes]}


# How far a replay may drift from its reference (ONNX Runtime's int8 kernels differ a little between
# CPUs: AVX2, AVX-512, VNNI); anything beyond is a difference a change must explain (--update-refs).
REF_TOL = {"box_px": 1.5, "score": 0.01, "cut_point_m": 0.001, "target_m": 0.001}


def compare_refs(outputs: list[dict], refs: list[dict]) -> list[str]:
    """Differences between a replay's outputs and its reference, beyond REF_TOL; [] when none."""
    import numpy as np

    out = []
    if [o["sequence"] for o in outputs] != [f["sequence"] for f in refs]:
        return [f"frames {[o['sequence'] for o in outputs]} replayed, the reference has "
                f"{[f['sequence'] for f in refs]}"]

    def far(a, b, tol):
        return a is None or b is None or float(np.max(np.abs(np.subtract(a, b)))) > tol

    for o, f in zip(outputs, refs):
        seq = o["sequence"]
        if o["error"] != f["error"]:
            out.append(f"frame {seq}: error {f['error']} -> {o['error']}")
        if len(o["detections"]) != len(f["detections"]):
            out.append(f"frame {seq}: {len(f['detections'])} detections -> {len(o['detections'])}")
        else:
            for k, (a, b) in enumerate(zip(f["detections"], o["detections"])):
                if far(a["box"], b["box"], REF_TOL["box_px"]) or abs(a["score"] - b["score"]) > REF_TOL["score"]:
                    out.append(f"frame {seq}: detection {k + 1}: box {a['box']} score {a['score']} -> box {b['box']} "
                               f"score {b['score']}")
        fs, os_ = {s["label"]: s for s in f["stems"]}, {s["label"]: s for s in o["stems"]}
        for k in sorted(set(fs) | set(os_)):
            a, b = fs.get(k), os_.get(k)
            if a is None or b is None or a["status"] != b["status"]:
                out.append(f"frame {seq}: stem {k}: {a and a['status']} -> {b and b['status']}")
            elif a["cut_point_m"] is not None and far(a["cut_point_m"], b["cut_point_m"], REF_TOL["cut_point_m"]):
                out.append(f"frame {seq}: stem {k}: cut point {a['cut_point_m']} -> {b['cut_point_m']}")
        if len(o["targets"]) != len(f["targets"]) or any(far(a, b, REF_TOL["target_m"])
                                                         for a, b in zip(f["targets"], o["targets"])):
            out.append(f"frame {seq}: targets {f['targets']} -> {o['targets']}")
    return out


def replay(log_path, cfg=None, detector: str | None = None, segmenter: str | None = None,
           sequences: range | None = None, progress: bool = False) -> ReplayReport:
    """Replay one field log (a .mcap file or a run folder); see the module docstring."""
    from ys3am_edge.camera.base import EndOfStream
    from ys3am_edge.camera.fieldlog_source import FieldLogSource
    from ys3am_edge.runtime import build, interlock
    from ys3am_edge.runtime.perception import Perception

    log_path = Path(log_path)
    if cfg is None:
        cfg, config_from = config_of_log(log_path)
    else:
        config_from = "given"
    cfg = replay_config(cfg, log_path, detector, segmenter)
    decision = interlock.decide(cfg)  # a replay source with a simulated controller on a private bus
    report = ReplayReport(str(log_path), config_from=config_from,
                          models={"detector": cfg.models.detector, "segmenter": cfg.models.segmenter})
    perception = Perception.from_config(cfg.models)
    source = FieldLogSource(log_path, sequences)
    sim, client = build.simulated_controller(cfg)
    loop = None
    t0 = time.monotonic()
    try:
        loop = build.harvest_loop(cfg, source, perception, client, source=(decision.source, decision.source_kind))
        while True:
            try:
                res = loop.step(timeout=1.0)
            except EndOfStream:
                break
            if res is None:
                continue
            report.frames += 1
            report.outputs.append(frame_outputs(res))
            what = compare_frame(source.logged[res.sequence], res, report)
            if res.error:
                what.insert(0, f"error {res.error}")
            if what:
                report.frames_differing += 1
                if len(report.differences) < MAX_LISTED:
                    report.differences.append({"sequence": res.sequence, "what": what})
            if progress and report.frames % 50 == 0:
                import sys

                sys.stderr.write(f"replay: {report.frames} frames\n")
        loop.drain(1.0)
    finally:
        if loop is not None:
            loop.close()
        client.close()
        sim.close()
        source.close()
    report.frames_without_images = source.frames_without_images
    report.elapsed_s = round(time.monotonic() - t0, 3)
    return report


def write_refs(path: Path, r: ReplayReport) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps({"log": Path(r.log).name, "models": r.models, "tolerances": REF_TOL,
                                      "frames": r.outputs}, indent=1) + "\n")


def read_refs(path: Path) -> list[dict]:
    try:
        return json.loads(Path(path).read_text())["frames"]
    except (OSError, ValueError, KeyError) as err:
        raise UserError(f"--refs {path}: cannot read it ({err})") from None


def register(sub) -> None:
    """`ys3am-edge replay` (the CLI registers each package's own subcommands)."""
    p = sub.add_parser("replay", help="run the harvest loop again on a field log and report what differs")
    p.add_argument("log", type=Path, help="a .mcap field log or a run folder")
    p.add_argument("--config", type=Path, help="a config file (default: the one the log was made with)")
    p.add_argument("--detector", help="another detector model")
    p.add_argument("--segmenter", help="another segmenter model")
    p.add_argument("--frames", help="only frames A:B (sequence numbers)")
    p.add_argument("--json", action="store_true", help="the whole report as JSON")
    p.add_argument("--refs", type=Path, help="compare with this reference file instead of the log's own records "
                   "(process-replay regression); exit status 1 on a difference beyond the tolerances")
    p.add_argument("--update-refs", action="store_true", help="write the replay's outputs as the new --refs "
                   "(when a change is meant to change them)")
    p.set_defaults(func=_cmd)


def frame_range(text: str | None) -> range | None:
    if not text:
        return None
    try:
        a, b = text.split(":")
        return range(int(a or 0), int(b) if b else 2**62)
    except ValueError:
        raise UserError(f"--frames {text!r}: expected A:B (sequence numbers, either may be left out)") from None


def _cmd(args) -> int:
    from ys3am_edge.config import load_config

    cfg = load_config(args.config) if args.config else None
    r = replay(args.log, cfg, args.detector, args.segmenter, frame_range(args.frames), progress=not args.json)
    if args.update_refs:
        if not args.refs:
            raise UserError("--update-refs needs --refs FILE")
        write_refs(args.refs, r)
        print(f"wrote {args.refs}: {len(r.outputs)} frames")
        return 0
    if args.refs:
        diffs = compare_refs(r.outputs, read_refs(args.refs))
        if args.json:
            print(json.dumps({"refs": str(args.refs), "differences": diffs, "tolerances": REF_TOL}))
        else:
            print(f"replay of {args.log} against {args.refs}: " + ("the same within the tolerances" if not diffs else
                  f"{len(diffs)} differences:\n  " + "\n  ".join(diffs[:40])))
        return 1 if diffs else 0
    if args.json:
        print(json.dumps(r.to_json()))
    else:
        print(r.text(), end="")
    return 0
