"""Low-rank output convs: a plain 1x1 conv (C_in -> C_out) replaced by two (C_in -> r -> C_out).

The coarse head's 1x1 (512 -> 486, ~100 M MACs) and the fine level's (128 -> 216, ~42 M) are linear maps
into anchor fields that move together: on training images 99.1 % of the head's output variance lies in
96 directions and 99.6 % of the fine output's in 48. Factorized at those ranks they cost 39 % and 60 %
of the full convs (~79 M MACs less, ~10 % of the frame). Only plain convs (no BatchNorm after them)
qualify, so export and fusing see two ordinary convs and the ONNX contract does not change.

The factors start from the data (Zhang et al. 2015, "Accelerating Very Deep Convolutional Networks"):
y = W x + b is approximated by mu + P P^T (y - mu), with P the r leading eigenvectors of y's covariance
over calibration images and mu its mean, so the first conv is (P^T W, P^T (b - mu)) and the second
(P, mu). Fine-tuning from there recovers what the projection loses.
"""

from __future__ import annotations

import torch
from torch import nn

FACTORIZABLE = ("head", "p8_out")  # the plain 1x1 output convs of model.RotationSqueezeDet


def parse_ranks(text: str) -> dict[str, int]:
    """'head=96,p8_out=48' -> {'head': 96, 'p8_out': 48}; names and ranks checked."""
    ranks = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, sep, value = part.partition("=")
        if not sep or name not in FACTORIZABLE:
            raise ValueError(f"low-rank entry {part!r}: want NAME=RANK with NAME one of {FACTORIZABLE}")
        try:
            rank = int(value)
        except ValueError:
            raise ValueError(f"low-rank entry {part!r}: rank {value!r} is not an integer") from None
        if rank < 1:
            raise ValueError(f"low-rank entry {part!r}: rank must be at least 1")
        ranks[name] = rank
    return ranks


def _check(model: nn.Module, name: str, rank: int) -> nn.Conv2d:
    conv = getattr(model, name, None)
    if conv is None:
        raise ValueError(f"this model has no {name}")
    if not isinstance(conv, nn.Conv2d) or conv.kernel_size != (1, 1) or conv.groups != 1:
        raise ValueError(f"{name} is not a plain 1x1 conv in this model (a {type(conv).__name__})")
    if not 1 <= rank < min(conv.in_channels, conv.out_channels):
        raise ValueError(f"{name}: rank {rank} saves nothing for a {conv.in_channels} -> {conv.out_channels} conv")
    return conv


def pair(c_in: int, rank: int, c_out: int) -> nn.Sequential:
    """The two convs that stand for one; a checkpoint's state fills them."""
    return nn.Sequential(nn.Conv2d(c_in, rank, 1), nn.Conv2d(rank, c_out, 1))


def apply_shapes(model: nn.Module, ranks: dict[str, int]) -> None:
    """Give `model` the factorized layers of a checkpoint saved with these ranks (weights come from it)."""
    for name, rank in ranks.items():
        conv = _check(model, name, rank)
        setattr(model, name, pair(conv.in_channels, rank, conv.out_channels))


@torch.no_grad()
def factorize(model: nn.Module, ranks: dict[str, int], images) -> dict[str, float]:
    """Replace each named conv by its data-initialized pair, from the outputs it gives on `images` (an
    iterable of 1x3xHxW tensors, run through `model` in eval mode). Returns, per layer, the share of its
    output variance the projection drops."""
    convs = {name: _check(model, name, rank) for name, rank in ranks.items()}
    sums = {name: [0, 0.0, 0.0] for name in convs}

    def hook(name):
        def record(_mod, _inp, out):
            y = out.detach().permute(0, 2, 3, 1).reshape(-1, out.shape[1]).double()
            s = sums[name]
            s[0] += y.shape[0]
            s[1] = s[1] + y.sum(0)
            s[2] = s[2] + y.T @ y
        return record

    handles = [conv.register_forward_hook(hook(name)) for name, conv in convs.items()]
    was_training = model.training
    model.eval()
    try:
        for x in images:
            model(x)
    finally:
        for h in handles:
            h.remove()
        model.train(was_training)
    dropped = {}
    for name, conv in convs.items():
        n, s1, s2 = sums[name]
        if n == 0:
            raise ValueError("factorize needs at least one calibration image")
        mu = s1 / n
        cov = s2 / n - torch.outer(mu, mu)
        eigval, eigvec = torch.linalg.eigh(cov)  # ascending
        p = eigvec[:, -ranks[name]:].flip(1)
        total = float(eigval.clamp(min=0).sum())
        dropped[name] = 1.0 - float(eigval[-ranks[name]:].clamp(min=0).sum()) / total if total > 0 else 0.0
        w = conv.weight[:, :, 0, 0].double()
        b = conv.bias.double() if conv.bias is not None else torch.zeros(w.shape[0], dtype=torch.float64)
        new = pair(conv.in_channels, ranks[name], conv.out_channels).to(conv.weight.device)
        new[0].weight.copy_((p.T @ w)[:, :, None, None])
        new[0].bias.copy_(p.T @ (b - mu))
        new[1].weight.copy_(p[:, :, None, None])
        new[1].bias.copy_(mu)
        setattr(model, name, new)
    return dropped
