"""Training, export and quantization (extra `train`: needs torch; the runtime never imports this)."""
