"""ONNX Runtime sessions, pre/post-processing, detector and external-model adapters (issue 4)."""
