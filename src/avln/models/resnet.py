"""ResNets in torchvision's parameter layout, with an analytic multiply-accumulate count.

Names follow ``torchvision.models.resnet`` (``conv1``, ``bn1``, ``layer1..4.{i}.conv1/bn1/conv2/bn2
[/conv3/bn3]/downsample.0/downsample.1``, ``fc``; stride on the 3x3 conv of a bottleneck, "v1.5"), so an
ImageNet torchvision state dict loads with ``load_state_dict``. Features are the global average of the
final map, the 2048-d vector VLN-CE agents take from ResNet-152.

``ResNet.macs(h, w)`` counts per-image MACs analytically. ``conv`` and ``linear`` are the multiply-
accumulates of convolutions (Cout*Ho*Wo*Cin/groups*kh*kw, no bias in ResNets) and of ``fc``
(in*out) -- what ``torch.utils.flop_counter`` reports, halved. ``bn`` and ``pool`` are what thop adds for
BatchNorm (2 ops per element, doubled when affine: 4 per element) and adaptive average pooling
((Hi*Wi/Ho*Wo + 1) per output element); thop counts ReLU and max pooling as zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ..registry import Registry
from .vit import preprocess  # same ImageNet normalisation

__all__ = ["ResNet", "ResNetConfig", "MacCount", "resnet", "preprocess", "RESNETS"]


def _conv_out(size: int, kernel: int, stride: int, pad: int) -> int:
    return (size + 2 * pad - kernel) // stride + 1


@dataclass
class MacCount:
    conv: int = 0
    linear: int = 0
    bn: int = 0
    pool: int = 0

    @property
    def macs(self) -> int:
        """conv + linear: the convention of the paper's GMACs and of flop_counter / 2."""
        return self.conv + self.linear

    @property
    def thop(self) -> int:
        """What ``thop.profile`` reports for the model in eval mode."""
        return self.conv + self.linear + self.bn + self.pool


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, width: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, width, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: Tensor) -> Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + idt)

    def count(self, cin: int, h: int, w: int, c: MacCount) -> tuple[int, int, int]:
        width = self.conv1.out_channels
        ho, wo = _conv_out(h, 3, self.stride, 1), _conv_out(w, 3, self.stride, 1)
        c.conv += width * ho * wo * cin * 9 + width * ho * wo * width * 9
        c.bn += 4 * 2 * width * ho * wo
        if self.downsample is not None:
            c.conv += width * ho * wo * cin
            c.bn += 4 * width * ho * wo
        return width, ho, wo


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, width: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        out = width * self.expansion
        self.conv1 = nn.Conv2d(cin, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, out, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: Tensor) -> Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        return self.relu(self.bn3(self.conv3(y)) + idt)

    def count(self, cin: int, h: int, w: int, c: MacCount) -> tuple[int, int, int]:
        width = self.conv1.out_channels
        out = width * self.expansion
        ho, wo = _conv_out(h, 3, self.stride, 1), _conv_out(w, 3, self.stride, 1)
        c.conv += width * h * w * cin + width * ho * wo * width * 9 + out * ho * wo * width
        c.bn += 4 * (width * h * w + width * ho * wo + out * ho * wo)
        if self.downsample is not None:
            c.conv += out * ho * wo * cin
            c.bn += 4 * out * ho * wo
        return out, ho, wo


@dataclass(frozen=True)
class ResNetConfig:
    block: str = "bottleneck"  # or "basic"
    layers: tuple[int, int, int, int] = (3, 8, 36, 3)
    base_width: int = 64  # stem and layer1 width; layers double it
    num_classes: int = 0  # 0: no fc (features only); torchvision ImageNet models use 1000


class ResNet(nn.Module):
    def __init__(self, cfg: ResNetConfig = ResNetConfig()):
        super().__init__()
        self.cfg = cfg
        block = {"basic": BasicBlock, "bottleneck": Bottleneck}[cfg.block]
        self.block = block
        w0 = cfg.base_width
        self.conv1 = nn.Conv2d(3, w0, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w0)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = w0
        for i, n in enumerate(cfg.layers):
            width, stride = w0 * 2**i, (1 if i == 0 else 2)
            blocks = []
            for j in range(n):
                s = stride if j == 0 else 1
                ds = None
                if j == 0 and (s != 1 or cin != width * block.expansion):
                    ds = nn.Sequential(nn.Conv2d(cin, width * block.expansion, 1, s, bias=False),
                                       nn.BatchNorm2d(width * block.expansion))
                blocks.append(block(cin, width, s, ds))
                cin = width * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
        self.feature_dim = cin
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(cin, cfg.num_classes) if cfg.num_classes else None
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        for m in self.modules():  # zero-init the last BN of each residual branch: blocks start as identity
            if isinstance(m, Bottleneck):
                nn.init.zeros_(m.bn3.weight)
            elif isinstance(m, BasicBlock):
                nn.init.zeros_(m.bn2.weight)

    def layers(self) -> list[nn.Sequential]:
        return [self.layer1, self.layer2, self.layer3, self.layer4]

    def forward_features(self, x: Tensor) -> Tensor:
        """(N, 3, H, W) -> (N, feature_dim): global average of the final feature map."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        for layer in self.layers():
            x = layer(x)
        return torch.flatten(self.avgpool(x), 1)

    def forward(self, x: Tensor) -> Tensor:
        f = self.forward_features(x)
        return f if self.fc is None else self.fc(f)

    def mac_count(self, height: int, width: int) -> MacCount:
        """Analytic per-image counts at ``height`` x ``width`` input (see the module docstring)."""
        c = MacCount()
        w0 = self.cfg.base_width
        h, w = _conv_out(height, 7, 2, 3), _conv_out(width, 7, 2, 3)
        c.conv += w0 * h * w * 3 * 49
        c.bn += 4 * w0 * h * w
        h, w = _conv_out(h, 3, 2, 1), _conv_out(w, 3, 2, 1)
        ch = w0
        for layer in self.layers():
            for blk in layer:
                ch, h, w = blk.count(ch, h, w, c)
        c.pool += (h * w + 1) * ch
        if self.fc is not None:
            c.linear += self.fc.in_features * self.fc.out_features
        return c

    def macs(self, height: int, width: int) -> int:
        return self.mac_count(height, width).macs


RESNETS: Registry[ResNetConfig] = Registry("ResNet", {
    "resnet10-narrow": ResNetConfig("basic", (1, 1, 1, 1), 16),
    "resnet18-narrow": ResNetConfig("basic", (2, 2, 2, 2), 16),
    "resnet18": ResNetConfig("basic", (2, 2, 2, 2)),
    "resnet34": ResNetConfig("basic", (3, 4, 6, 3)),
    "resnet50": ResNetConfig("bottleneck", (3, 4, 6, 3)),
    "resnet101": ResNetConfig("bottleneck", (3, 4, 23, 3)),
    "resnet152": ResNetConfig("bottleneck", (3, 8, 36, 3)),
})


def resnet(name: str, num_classes: int = 0) -> ResNet:
    """A ResNet by name (``RESNETS``); ``num_classes=1000`` gives the torchvision ImageNet layout with fc."""
    cfg = RESNETS.get(name)
    return ResNet(ResNetConfig(cfg.block, cfg.layers, cfg.base_width, num_classes))


def config_from_state_dict(state: dict[str, Tensor]) -> ResNetConfig:
    """Infer block type, depth per stage, width and classes from a torchvision-layout state dict."""
    block = "bottleneck" if any(k.endswith("conv3.weight") for k in state) else "basic"
    layers = tuple(1 + max(int(k.split(".")[1]) for k in state if k.startswith(f"layer{i}.")) for i in range(1, 5))
    classes = int(state["fc.weight"].shape[0]) if "fc.weight" in state else 0
    return ResNetConfig(block, layers, int(state["conv1.weight"].shape[0]), classes)  # type: ignore[arg-type]


def load_torchvision_state_dict(state: dict[str, Tensor], strict: bool = True) -> ResNet:
    model = ResNet(config_from_state_dict(state))
    model.load_state_dict(state, strict=strict)
    return model
