"""Rewrite an int8 QDQ model without retraining or recalibrating it: narrow its weights to 7 bits,
or take the float model back out of it.

Why 7 bits: on an x86 CPU without VNNI (AVX2 only), ONNX Runtime multiplies uint8 activations by int8
weights with `vpmaddubsw`, which sums each pair of products into a saturating 16-bit lane. With 8-bit
weights two products reach 2 x 255 x 128 = 65280 and clip; with weights in [-64, 63] they reach at
most 32640 and every sum is exact, so the model computes the same on AVX2 as on VNNI (measured on an
AVX2-only AMD EPYC: `tests/test_qdq.py`, docs/perception-field.md §23). Depthwise convolutions run
another kernel, exact at 8 bits, and keep their weights. The activations' scales (the calibration)
stay as they are; each narrowed convolution's weight scale doubles and its int32 bias follows.

Why a float model from the int8 one: the fp32 export of a shipped int8 model may be gone with its
checkpoint. The weights dequantized, and each activation QuantizeLinear/DequantizeLinear pair replaced
by the Clip its range stands for (the quantizer folds the clips of HardSwish and ReLU6 into those
ranges), give the float network the int8 one approximates: the reference for "int8 within a point of
fp32" and for timing fp32 against int8.

Needs the `onnx` package (the dev and train extras); the runtime never imports this module.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

INT32_MAX = 2**31 - 1


def _load(src: Path):
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(src))
    inits = {i.name: i for i in m.graph.initializer}
    producer = {o: n for n in m.graph.node for o in n.output}
    return m, inits, producer, numpy_helper


def _axis(node, default: int = 1) -> int:
    return next((a.i for a in node.attribute if a.name == "axis"), default)


def dequantized(node, value) -> np.ndarray:
    """The float64 values of a DequantizeLinear of a constant (a weight, a bias): (q - zero point) x
    scale, per channel along its axis where the scale is a vector. `value`: initializer name -> array."""
    q = value(node.input[0]).astype(np.float64)
    s = value(node.input[1]).astype(np.float64)
    zp = value(node.input[2]).astype(np.float64) if len(node.input) > 2 and node.input[2] else np.zeros_like(s)
    if s.ndim and q.ndim > 1 and s.size > 1:
        shape = [1] * q.ndim
        shape[_axis(node)] = -1
        s, zp = s.reshape(shape), zp.reshape(shape)
    return (q - zp) * s


def conv_weights(model) -> list[tuple[object, np.ndarray, np.ndarray | None]]:
    """(node, float weight, float bias or None) of every convolution of an ONNX model, fp32 or int8 QDQ
    (weights and biases dequantized)."""
    from onnx import numpy_helper

    inits = {i.name: i for i in model.graph.initializer}
    producer = {o: n for n in model.graph.node for o in n.output}

    def value(name: str) -> np.ndarray:
        return numpy_helper.to_array(inits[name])

    def constant(name: str) -> np.ndarray | None:
        if name in inits:
            return value(name)
        n = producer.get(name)
        if n is not None and n.op_type == "DequantizeLinear" and n.input[0] in inits:
            return dequantized(n, value)
        return None

    return [(n, constant(n.input[1]), constant(n.input[2]) if len(n.input) > 2 and n.input[2] else None)
            for n in model.graph.node if n.op_type == "Conv"]


def _depthwise(conv, weight_shape) -> bool:
    """One filter per input channel: ORT's depthwise int8 kernels widen to 16 bits before multiplying
    and sum in 32 bits, exact with 8-bit weights on AVX2 too (measured: tests/test_qdq.py)."""
    group = next((a.i for a in conv.attribute if a.name == "group"), 1)
    return group > 1 and weight_shape[1] == 1


def narrow_int8_weights(src: Path, dst: Path, bits: int = 7) -> int:
    """Write `src` (int8 QDQ, per-channel or per-tensor symmetric weights) to `dst` with the weights of
    every convolution that runs as a matrix product (all but the depthwise ones, which are exact
    already) requantized into `bits` bits (7: [-64, 63]) from their dequantized values, the bias
    (int32, scale = input scale x weight scale) requantized to match. A channel whose bias would
    overflow int32 at the finer scale keeps a coarser one. Returns how many convolutions changed."""
    import onnx

    m, inits, producer, nh = _load(Path(src))
    qmax = 2 ** (bits - 1) - 1

    def value(name: str) -> np.ndarray:
        return nh.to_array(inits[name])

    def put(name: str, a: np.ndarray) -> None:
        inits[name].CopyFrom(nh.from_array(a, name))

    done = 0
    for conv in m.graph.node:
        if conv.op_type != "Conv":
            continue
        wdq = producer.get(conv.input[1])
        if wdq is None or wdq.op_type != "DequantizeLinear" or wdq.input[0] not in inits:
            raise ValueError(f"{src}: convolution {conv.name} has no quantized weight initializer")
        q = value(wdq.input[0]).astype(np.float64)
        if _depthwise(conv, q.shape):
            continue
        scale = value(wdq.input[1]).astype(np.float64)
        if len(wdq.input) > 2 and wdq.input[2] and value(wdq.input[2]).any():
            raise ValueError(f"{src}: convolution {conv.name} has asymmetric weights (a non-zero zero point)")
        per_channel = scale.ndim > 0 and scale.size > 1
        shape = [1] * q.ndim
        if per_channel:
            shape[_axis(wdq)] = -1
        w = dequantized(wdq, value)
        amax = np.abs(w).reshape(w.shape[0], -1).max(axis=1) if per_channel else np.abs(w).max()
        new_scale = np.where(amax > 0, amax / qmax, scale)
        bdq = producer.get(conv.input[2]) if len(conv.input) > 2 and conv.input[2] else None
        if bdq is not None:
            xdq = producer.get(conv.input[0])  # the bias scale is the input's scale x the weight's
            if xdq is None or xdq.op_type != "DequantizeLinear" or xdq.input[1] not in inits:
                raise ValueError(f"{src}: convolution {conv.name} has a quantized bias but no quantized input")
            x_scale = float(value(xdq.input[1]))
            bias = dequantized(bdq, value)
            # half the int32 range as headroom: the bias must still fit after rounding
            new_scale = np.maximum(new_scale, np.abs(bias) / (x_scale * INT32_MAX * 0.5))
        new_scale = new_scale.astype(np.float32)
        wq = np.clip(np.round(w / new_scale.astype(np.float64).reshape(shape)), -qmax - 1, qmax).astype(np.int8)
        put(wdq.input[0], wq)
        put(wdq.input[1], new_scale.reshape(scale.shape))
        if bdq is not None:
            bias_scale = (x_scale * new_scale.astype(np.float64)).astype(np.float32)
            put(bdq.input[0], np.round(bias / bias_scale.astype(np.float64)).astype(np.int32))
            put(bdq.input[1], bias_scale.reshape(value(bdq.input[1]).shape))
        done += 1
    onnx.checker.check_model(m)
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    onnx.save(m, str(dst))
    return done


def weight_bits(model: Path) -> int:
    """The fewest bits that hold every weight of an int8 QDQ model's matrix-product convolutions (7: all
    in [-64, 63]; depthwise ones are exact at 8 bits and not counted)."""
    m, inits, producer, nh = _load(Path(model))
    widest = 0
    for conv in m.graph.node:
        if conv.op_type == "Conv":
            wdq = producer.get(conv.input[1])
            if wdq is not None and wdq.op_type == "DequantizeLinear" and wdq.input[0] in inits:
                q = nh.to_array(inits[wdq.input[0]]).astype(np.int32)
                if _depthwise(conv, q.shape):
                    continue
                widest = max(widest, int(q.max()) + 1, -int(q.min()))  # [-2^(b-1), 2^(b-1) - 1]
    return max(int(np.ceil(np.log2(widest))) + 1, 1) if widest else 0


def float_from_qdq(src: Path, dst: Path) -> int:
    """Write the float model `src` (int8 QDQ) stands for: weights and biases dequantized, each activation
    Q/DQ pair replaced by Clip to its representable range. Returns how many pairs became clips."""
    import onnx
    from onnx import helper

    m, inits, producer, nh = _load(Path(src))
    g = m.graph

    def value(name: str) -> np.ndarray:
        return nh.to_array(inits[name])

    new_inits, keep, clips = [], [], 0
    for n in g.node:
        if n.op_type == "DequantizeLinear" and n.input[0] in inits:  # a weight, a bias or a constant
            new_inits.append(nh.from_array(dequantized(n, value).astype(np.float32), n.output[0]))
        elif n.op_type == "DequantizeLinear" and getattr(producer.get(n.input[0]), "op_type", "") == "QuantizeLinear":
            qn = producer[n.input[0]]
            s = float(nh.to_array(inits[qn.input[1]]))
            zp = nh.to_array(inits[qn.input[2]]) if len(qn.input) > 2 and qn.input[2] else np.uint8(0)
            info = np.iinfo(zp.dtype)
            lo = nh.from_array(np.array((info.min - float(zp)) * s, np.float32), n.output[0] + "_min")
            hi = nh.from_array(np.array((info.max - float(zp)) * s, np.float32), n.output[0] + "_max")
            new_inits += [lo, hi]
            keep.append(helper.make_node("Clip", [qn.input[0], lo.name, hi.name], [n.output[0]],
                                         name=f"{n.name}_range"))
            clips += 1
        elif n.op_type == "QuantizeLinear":
            continue  # its DequantizeLinear became the clip
        else:
            keep.append(n)
    used = {i for n in keep for i in n.input}
    kept_inits = [i for i in g.initializer if i.name in used] + [i for i in new_inits if i.name in used]
    del g.node[:]
    g.node.extend(keep)
    del g.initializer[:]
    g.initializer.extend(kept_inits)
    onnx.checker.check_model(m)
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    onnx.save(m, str(dst))
    return clips
