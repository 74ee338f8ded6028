"""ONNX Runtime sessions: the model card's sha256 checked at load, the execution provider chosen by
name, one warm-up run before the session is handed out.

A model file `M.onnx` has its card beside it as `M.json` (see models/README). A missing, truncated
or altered file is one line naming it (UserError), never a half-loaded session.

The model file is read once: its sha256 is computed from those bytes and ONNX Runtime is given the
same bytes (`InferenceSession(bytes)`), never the path again, so a file swapped or rewritten after
the check cannot be what runs.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ys3am_edge.errors import UserError

PROVIDERS = {"cpu": "CPUExecutionProvider", "cuda": "CUDAExecutionProvider",
             "tensorrt": "TensorrtExecutionProvider", "openvino": "OpenVINOExecutionProvider"}


def int8_dot_product(cpuinfo: str | None = None) -> str:
    """How this CPU multiplies int8: "vnni" (AVX512-VNNI, AVX-VNNI or AMX: exact 32-bit sums), "avx2"
    (pairs summed into saturating 16 bits first: a model with 8-bit weights can give other outputs
    there), or "other" (not x86, or not read). The shipped int8 models have 7-bit weights, whose sums
    are exact on both kinds (train/qdq.py, docs/perception-field.md §23); `doctor` warns for a model
    without them on a CPU without VNNI."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return "other"
    flags = set()
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[-1].split())
    if flags & {"avx512_vnni", "avx_vnni", "amx_int8"}:
        return "vnni"
    return "avx2" if "avx2" in flags else "other"


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def card_path(model: Path) -> Path:
    return Path(model).with_suffix(".json")


def read_model(model: Path) -> bytes:
    """The model file's bytes (one read), or one line saying why not."""
    model = Path(model)
    if not model.exists():
        raise UserError(f"model {model}: no such file")
    if not model.is_file():
        raise UserError(f"model {model}: not a regular file")
    try:
        return model.read_bytes()
    except OSError as err:
        raise UserError(f"model {model}: cannot read ({err.strerror or err})") from None


def load_card(model: Path, require: bool = True, data: bytes | None = None) -> dict | None:
    """The model card, after checking the model against its sha256: the bytes `data` where given (the
    bytes that will be loaded), else the file."""
    model = Path(model)
    if data is None and not model.exists():
        raise UserError(f"model {model}: no such file")
    card_file = card_path(model)
    if not card_file.exists():
        if require:
            raise UserError(f"model {model}: its model card {card_file.name} is missing")
        return None
    try:
        card = json.loads(card_file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise UserError(f"model card {card_file}: not valid JSON ({err})") from None
    if not isinstance(card, dict):
        raise UserError(f"model card {card_file}: must be a JSON object, got a {type(card).__name__}")
    want = card.get("sha256")
    if not isinstance(want, str):
        raise UserError(f"model card {card_file}: no sha256")
    got = hashlib.sha256(data).hexdigest() if data is not None else sha256_of(model)
    if got != want:
        raise UserError(f"model {model}: sha256 {got[:12]}... does not match its card ({want[:12]}...); "
                        "the file is truncated or not the one the card describes")
    return card


@dataclass
class Session:
    """An ORT session with its input name and shape, ready to run."""

    path: Path
    card: dict | None
    sess: object
    input_name: str
    input_shape: tuple

    def run(self, x: np.ndarray) -> list[np.ndarray]:
        return self.sess.run(None, {self.input_name: x})


def open_session(model: Path, provider: str = "cpu", threads: int = 2, require_card: bool = True,
                 warmup: bool = True, role: str | None = None) -> Session:
    """`role` ("detector" / "segmenter"): also check the graph against what that role is fed and
    returns (`check_contract`), before the warm-up run."""
    import onnxruntime as ort

    data = read_model(model)
    card = load_card(model, require=require_card, data=data)  # hashed: these bytes, and only these, are loaded
    if provider not in PROVIDERS:
        raise UserError(f"provider {provider!r}: expected one of {', '.join(PROVIDERS)}")
    available = ort.get_available_providers()
    if PROVIDERS[provider] not in available:
        raise UserError(f"provider {provider!r} is not available in this onnxruntime "
                        f"(available: {', '.join(available)})")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    # No busy-waiting after a run: the loop runs two sessions back to back and numpy in between;
    # spinning ORT threads would steal the cores they need (measured: detector 15 -> 6 ms in the loop).
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        chain = [PROVIDERS[provider]] + (["CPUExecutionProvider"] if provider != "cpu" else [])
        sess = ort.InferenceSession(data, opts, providers=chain)
    except Exception as err:  # ORT raises its own exception types for unreadable models
        raise UserError(f"model {model}: onnxruntime cannot load it ({str(err).splitlines()[0]})") from None
    inp = sess.get_inputs()[0]
    # A free batch axis runs with 1; a free spatial axis (a detector whose height fits each frame) with
    # the other spatial size, so the warm-up is a square input; both free (an external export): the
    # card's input_size, else 640.
    spatial = [d for d in inp.shape[2:] if isinstance(d, int)]
    fallback = card.get("input_size") if card and isinstance(card.get("input_size"), int) else 640
    side = spatial[0] if spatial else fallback
    shape = tuple(d if isinstance(d, int) else (side if k >= 2 else 1) for k, d in enumerate(inp.shape))
    s = Session(Path(model), card, sess, inp.name, shape)
    if role is not None:
        check_contract(s, role)
    if warmup:
        try:
            s.run(np.zeros(shape, np.float32))
        except Exception as err:  # noqa: BLE001 - ORT's own exception types
            raise UserError(f"model {model}: its warm-up run failed ({str(err).splitlines()[0]})") from None
    return s


# What the runtime feeds each role and reads back (the model card's `contract`, as graph shapes):
# (input rank, input channels, output rank, output dim 1 or None)
# role: (input rank, allowed input channels, output rank, output dim 1). A segmenter takes 4
# channels (RGB + box prompt) or 5 (plus the frame's other boxes, perception/segmenter.py).
CONTRACTS = {"detector": (4, (3,), 3, None), "segmenter": (4, (4, 5), 4, 1)}


def check_contract(s: Session, role: str) -> None:
    """The graph (and the card's `role` / `input_size` where it states them) fits `role`; else one line."""
    if role not in CONTRACTS:
        raise ValueError(role)
    inputs, outputs = s.sess.get_inputs(), s.sess.get_outputs()
    in_shape = list(inputs[0].shape)
    out_shape = list(outputs[0].shape) if outputs else []
    in_rank, channels, out_rank, out_dim1 = CONTRACTS[role]
    card = s.card or {}
    why = None
    if card.get("role") not in (None, role):
        why = f"its card says role {card.get('role')!r}"
    elif len(inputs) != 1 or len(in_shape) != in_rank or in_shape[1] not in channels:
        why = f"input {in_shape} is not [N, {' or '.join(map(str, channels))}, H, W]"
    elif len(out_shape) != out_rank or (out_dim1 is not None and out_shape[1] != out_dim1):
        why = f"output {out_shape} is not " + ("[1, 4+C, N] or [1, N, 5+C]" if role == "detector" else "[B, 1, H, W]")
    elif isinstance(card.get("input_hw"), list) and [
            "fit" if not isinstance(d, int) else d for d in in_shape[2:]] != card["input_hw"]:
        why = f"input {in_shape} does not match the card's input_hw {card['input_hw']}"
    elif (isinstance(card.get("input_size"), int)  # the width, where the card has an input_hw
          and any(isinstance(d, int) and d != card["input_size"]
                  for d in (in_shape[3:] if "input_hw" in card else in_shape[2:]))):
        why = f"input {in_shape} does not match the card's input_size {card['input_size']}"
    if why is not None:
        raise UserError(f"model {s.path}: not usable as the {role}: {why}")
