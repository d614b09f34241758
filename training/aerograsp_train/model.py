"""Rotation-SqueezeDet network: torchvision SqueezeNet v1.1 features (from scratch) + a light ConvDet.

Backbone: `torchvision.models.squeezenet1_1(weights=None).features`, with BatchNorm added after every
conv for training from scratch in few steps (folded into the convs at export), and each ceil-mode
max-pool replaced by a right/bottom zero pad + floor-mode pool. The two are identical here because
every pooled tensor comes out of a ReLU (>= 0), and the explicit form avoids relying on ceil_mode
support in tract.

Head (ours): 3x3 depthwise conv + BN + ReLU, then a 1x1 conv to 81*6 = 486 channels. The reference's
3x3x567 head is 0.95 of 1.50 GMAC (63 %); this one is about 0.09 GMAC, keeping the 3x3 spatial context
of ConvDet for ~2 % of that head's cost. Output channel c = k*6 + f, f = (v_x, v_y, v_w, v_h, v_theta,
conf_logit), anchor k = size*9 + angle (docs/CONTRACTS.md).

head="fine" (ours, an option) adds YOLOv2's passthrough: fire5's stride-8 output (256 channels)
through a 2x2 stride-2 conv to 64 channels (+BN, ReLU), i.e. each stride-16 cell sees its 2x2 stride-8
sub-cells, then a 1x1 to 486 summed with the head's. 63 % of the bottles are under 40 px long, a few
stride-16 cells, and what tells them from look-alike cans and sticks is finer than fire9 keeps. Its
last conv starts at zero, so a model grown from a linear-head checkpoint starts out identical to it.
It costs ~35 M MACs (+5 %). (A nonlinear branch on fire9 alone, 1x1 512-128-486, changed nothing:
training/README.md.)

head="p8" (ours, an option) keeps the linear head and adds a second output at stride 8: fire7's
output (256 channels) through its own 3x3 depthwise + BN + ReLU and a 1x1 to 36*6 = 216 channels, the
anchors of the 4 smallest sizes x 9 angles on the 29x52 grid (anchors.py "fine level"). The passthrough
above gave small bottles finer features but left them one anchor centre per 16 px; this gives them
anchors twice as dense. About 87 M MACs (+13 %). forward returns (coarse, fine).

head="p8td" (ours, an option) is p8 with FPN's top-down path: fire9's output (the coarse head's input,
512 channels) through a 1x1 to 128, upsampled 2x (nearest) and zero-padded to the fine grid, added to a
1x1 128-channel lateral of fire7's output, then the depthwise 3x3 + 1x1 to 216. p8 alone localized small
bottles better (box loss 0.72 vs 1.09) but told them from background worse (confidence terms up a
quarter): fire7 has seen too little of the image to know a bottle from a stick. About 115 M MACs (+17 %).
head="p8td64" is the same with 64 channels instead of 128 (about 58 M MACs, +9 %), for tract's latency.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
import torchvision

from .anchors import N_FINE_SIZES
from .lowrank import apply_shapes

K = 81
N_FIELDS = 6
HEADS = ("linear", "fine", "p8", "p8td", "p8td64")
FINE_LEVEL_HEADS = ("p8", "p8td", "p8td64")  # the heads with a second, stride-8 output
TOP_DOWN_CHANNELS = {"p8td": 128, "p8td64": 64}  # width of the p8td heads' fine branch
BRANCH_PREFIXES = ("fine_", "p8_")  # the fine and p8 heads' own parameters
FINE_CHANNELS = 64
FIRE5_END = 8  # features[:8] ends with fire5 (stride 8, 256 channels); features[8] is the last max-pool


class ConvBN(nn.Module):
    def __init__(self, conv: nn.Conv2d):
        super().__init__()
        self.conv = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride,
                              conv.padding, groups=conv.groups, bias=False)
        nn.init.kaiming_uniform_(self.conv.weight, nonlinearity="relu")
        self.bn = nn.BatchNorm2d(conv.out_channels)

    def forward(self, x):
        return self.bn(self.conv(x))


def _replace(module: nn.Module):
    for name, child in list(module.named_children()):
        if isinstance(child, nn.Conv2d):
            setattr(module, name, ConvBN(child))
        elif isinstance(child, nn.MaxPool2d):
            setattr(module, name, nn.Sequential(nn.ZeroPad2d((0, 1, 0, 1)), nn.MaxPool2d(3, 2, ceil_mode=False)))
        else:
            _replace(child)


class RotationSqueezeDet(nn.Module):
    """`ranks` gives the output convs a checkpoint saved factorized (lowrank.py) their two-conv shape."""

    def __init__(self, head: str = "linear", ranks: dict[str, int] | None = None):
        super().__init__()
        if head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, not {head!r}")
        self.head_kind = head
        self.features = torchvision.models.squeezenet1_1(weights=None).features
        _replace(self.features)
        self.head_dw = ConvBN(nn.Conv2d(512, 512, 3, padding=1, groups=512))
        self.head = nn.Conv2d(512, K * N_FIELDS, 1)
        nn.init.normal_(self.head.weight, std=1e-3)
        with torch.no_grad():
            b = self.head.bias.view(K, N_FIELDS)
            b.zero_()
            b[:, 5] = -4.0  # start with confidence ~0.02 so 29k negatives do not swamp the first steps
        # registered last, so a linear checkpoint's parameters keep their order (and optimizer slots)
        if head == "fine":
            self.fine_reduce = ConvBN(nn.Conv2d(256, FINE_CHANNELS, 2, stride=2))
            self.fine_head = nn.Conv2d(FINE_CHANNELS, K * N_FIELDS, 1, bias=False)
            nn.init.zeros_(self.fine_head.weight)
        if head in FINE_LEVEL_HEADS:
            c8 = TOP_DOWN_CHANNELS.get(head, 256)
            if head in TOP_DOWN_CHANNELS:
                self.p8_lat = ConvBN(nn.Conv2d(256, c8, 1))
                self.p8_top = ConvBN(nn.Conv2d(512, c8, 1))
            self.p8_dw = ConvBN(nn.Conv2d(c8, c8, 3, padding=1, groups=c8))
            self.p8_out = nn.Conv2d(c8, N_FINE_SIZES * 9 * N_FIELDS, 1)
            nn.init.normal_(self.p8_out.weight, std=1e-3)
            with torch.no_grad():
                b = self.p8_out.bias.view(-1, N_FIELDS)
                b.zero_()
                b[:, 5] = -4.0
        apply_shapes(self, ranks or {})

    def forward(self, x):
        if self.head_kind == "linear":
            return self.head(torch.relu(self.head_dw(self.features(x))))
        f8 = self.features[:FIRE5_END](x)
        f16 = self.features[FIRE5_END:](f8)
        out = self.head(torch.relu(self.head_dw(f16)))
        if self.head_kind == "p8":
            return out, self.p8_out(torch.relu(self.p8_dw(f8)))
        if self.head_kind in TOP_DOWN_CHANNELS:
            top = F.interpolate(self.p8_top(f16), scale_factor=2.0, mode="nearest")
            # 2*14 = 28 rows against fire7's 29 (ceil pools): the extra last row/column sees no top-down
            top = F.pad(top, (0, f8.shape[3] - top.shape[3], 0, f8.shape[2] - top.shape[2]))
            return out, self.p8_out(torch.relu(self.p8_dw(torch.relu(self.p8_lat(f8) + top))))
        return out + self.fine_head(torch.relu(self.fine_reduce(f8)))


def param_groups(model: RotationSqueezeDet, branch_lr_mult: float) -> list[dict]:
    """SGD groups: everything at the base lr, the fine branch (if any) at branch_lr_mult times it.
    A branch grown beside a trained network starts from zero late in the schedule, where the base lr is
    small; at 0.00075 a branch's weights reached a norm of 0.1 in 375 steps against the linear head's 7.9."""
    named = list(model.named_parameters())
    groups = [dict(params=[p for n, p in named if not n.startswith(BRANCH_PREFIXES)], lr_mult=1.0)]
    branch = [p for n, p in named if n.startswith(BRANCH_PREFIXES)]
    if branch:
        groups.append(dict(params=branch, lr_mult=branch_lr_mult))
    return groups


def grow(model: RotationSqueezeDet, ck: dict, opt) -> None:
    """Load a checkpoint of a linear-head model into `model` (any head) and `opt` (an optimizer over its
    parameters): the shared parameters and their momentum come from the checkpoint, the new branch keeps
    its init (its output conv is zero, so the outputs are unchanged)."""
    missing, unexpected = model.load_state_dict(ck["model"], strict=False)
    if unexpected or any(not k.startswith(BRANCH_PREFIXES) for k in missing):
        raise ValueError(f"checkpoint does not fit: missing {missing}, unexpected {unexpected}")
    old = param_groups(model, 1.0)[0]["params"]  # the linear model's parameters, in its order
    saved = ck["opt"]["state"]
    for i, p in enumerate(old):
        if i in saved:
            opt.state[p] = {k: v.clone() for k, v in saved[i].items()}


def fuse(model: RotationSqueezeDet) -> nn.Module:
    """Copy of the model with every ConvBN folded into one conv (eval-mode BN statistics)."""
    import copy

    m = copy.deepcopy(model).eval()

    def fold(cb: ConvBN) -> nn.Conv2d:
        c, bn = cb.conv, cb.bn
        out = nn.Conv2d(c.in_channels, c.out_channels, c.kernel_size, c.stride, c.padding, groups=c.groups, bias=True)
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        out.weight.data = c.weight.data * scale.view(-1, 1, 1, 1)
        out.bias.data = bn.bias.data - bn.running_mean * scale
        return out

    def walk(mod: nn.Module):
        for name, child in list(mod.named_children()):
            if isinstance(child, ConvBN):
                setattr(mod, name, fold(child))
            else:
                walk(child)

    walk(m)
    return m


class ExportWrapper(nn.Module):
    """Fused network + the constant that moves v_x, v_y onto the contract's anchor centres."""

    def __init__(self, fused: nn.Module, offsets, fine_offsets=None):
        super().__init__()
        self.net = fused
        self.register_buffer("offsets", torch.as_tensor(offsets).unsqueeze(0))
        if fine_offsets is not None:
            self.register_buffer("fine_offsets", torch.as_tensor(fine_offsets).unsqueeze(0))

    def forward(self, image):
        out = self.net(image)
        if isinstance(out, tuple):
            return out[0] + self.offsets, out[1] + self.fine_offsets
        return out + self.offsets
