"""Small helpers for tests of the torch models (imported only by tests that have torch)."""

from __future__ import annotations


def trained_looking_batchnorms(model) -> None:
    """Non-trivial BatchNorm statistics and affine terms (a fresh model has mean 0, var 1, gamma 1,
    beta 0), so folding them into the convolutions is really exercised."""
    import torch

    for mod in model.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
            mod.bias.data.uniform_(-0.2, 0.2)
