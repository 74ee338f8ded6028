"""ONNX Runtime sessions: the model card's sha256 checked at load, the execution provider chosen by
name, one warm-up run before the session is handed out.

A model file `M.onnx` has its card beside it as `M.json` (see models/README). A missing, truncated
or altered file is one line naming it (UserError), never a half-loaded session.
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


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def card_path(model: Path) -> Path:
    return Path(model).with_suffix(".json")


def load_card(model: Path, require: bool = True) -> dict | None:
    """The model card, after checking the model file against its sha256."""
    model = Path(model)
    if not model.exists():
        raise UserError(f"model {model}: no such file")
    card_file = card_path(model)
    if not card_file.exists():
        if require:
            raise UserError(f"model {model}: its model card {card_file.name} is missing")
        return None
    try:
        card = json.loads(card_file.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise UserError(f"model card {card_file}: not valid JSON ({err})") from None
    want = card.get("sha256")
    if not isinstance(want, str):
        raise UserError(f"model card {card_file}: no sha256")
    got = sha256_of(model)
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
                 warmup: bool = True) -> Session:
    import onnxruntime as ort

    card = load_card(model, require=require_card)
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
        sess = ort.InferenceSession(str(model), opts, providers=chain)
    except Exception as err:  # ORT raises its own exception types for unreadable models
        raise UserError(f"model {model}: onnxruntime cannot load it ({str(err).splitlines()[0]})") from None
    inp = sess.get_inputs()[0]
    shape = tuple(d if isinstance(d, int) else 1 for d in inp.shape)
    s = Session(Path(model), card, sess, inp.name, shape)
    if warmup:
        s.run(np.zeros(shape, np.float32))
    return s
