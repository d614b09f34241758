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
"""

from __future__ import annotations

import torch
from torch import nn
import torchvision

K = 81
N_FIELDS = 6
HEADS = ("linear", "fine")
BRANCH_PREFIXES = ("fine_",)  # the fine head's own parameters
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
    def __init__(self, head: str = "linear"):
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

    def forward(self, x):
        if self.head_kind == "linear":
            return self.head(torch.relu(self.head_dw(self.features(x))))
        f8 = self.features[:FIRE5_END](x)
        out = self.head(torch.relu(self.head_dw(self.features[FIRE5_END:](f8))))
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

    def __init__(self, fused: nn.Module, offsets):
        super().__init__()
        self.net = fused
        self.register_buffer("offsets", torch.as_tensor(offsets).unsqueeze(0))

    def forward(self, image):
        return self.net(image) + self.offsets
