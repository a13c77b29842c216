"""The subgoal module: a small U-Net over the radial occupancy grid.

Heading wraps around, so every convolution pads circularly along heading; range does not, so it pads by
replicating the first / last ring. Pooling halves both axes three times (24x48 -> 3x6) and then takes
(3, 2) to reach 1x3, upsampling mirrors it. Because every operation is translation-equivariant along
heading with a total stride of 16, rolling the input by a multiple of 16 sectors rolls the logits by the
same amount. The output is one logit per cell; a softmax over all cells is the predicted subgoal
distribution.

The scan-only model (``image_dim=0``) is what lets subgoals be predicted before any view is encoded. An
optional image branch takes per-sector visual features (e.g. the horizon view covering each sector,
``sector_features``) and concatenates a projection of them to the input, for comparison.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..geometry import view_index_for_heading
from .occupancy import CHANNELS, DEFAULT_GRID, RadialGrid


@dataclass(frozen=True)
class SGMConfig:
    in_channels: int = len(CHANNELS)
    widths: tuple[int, ...] = (12, 16, 24, 32, 40)  # per level, finest first (24x48 ... 1x3)
    image_dim: int = 0  # 0: scan only; else the width of each sector's image input
    image_channels: int = 8
    #: panorama rows whose view features each sector's image input concatenates (1: the horizon row;
    #: (0, 1, 2): all 36 views, Sim2Sim's base)
    image_rows: tuple[int, ...] = (1,)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["widths"] = list(self.widths)
        d["image_rows"] = list(self.image_rows)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SGMConfig":
        d = dict(d)
        d["widths"] = tuple(d["widths"])
        d["image_rows"] = tuple(d.get("image_rows", (1,)))
        return cls(**d)


#: Pooling factor (range, heading) between consecutive levels of the U-Net.
POOLS = ((2, 2), (2, 2), (2, 2), (3, 2))


class PolarConv(nn.Module):
    """3x3 convolution, circular padding along heading (width), replicate padding along range (height)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, padding=0, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        x = F.pad(x, (1, 1, 0, 0), mode="circular")
        x = F.pad(x, (0, 0, 1, 1), mode="replicate")
        return self.conv(x)


class DoubleConv(nn.Sequential):
    def __init__(self, cin: int, cout: int):
        super().__init__(
            PolarConv(cin, cout), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
            PolarConv(cout, cout), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
        )


class SubgoalUNet(nn.Module):
    def __init__(self, cfg: SGMConfig = SGMConfig(), grid: RadialGrid = DEFAULT_GRID):
        super().__init__()
        if len(cfg.widths) != len(POOLS) + 1:
            raise ValueError(f"need {len(POOLS) + 1} widths, got {len(cfg.widths)}")
        self.cfg, self.grid = cfg, grid
        cin = cfg.in_channels + (cfg.image_channels if cfg.image_dim else 0)
        self.image_proj = nn.Conv1d(cfg.image_dim, cfg.image_channels, 1) if cfg.image_dim else None
        w = cfg.widths
        self.down = nn.ModuleList([DoubleConv(cin, w[0])] + [DoubleConv(w[i], w[i + 1]) for i in range(len(POOLS))])
        self.up = nn.ModuleList([DoubleConv(w[i + 1] + w[i], w[i]) for i in range(len(POOLS))])
        self.head = nn.Conv2d(w[0], 1, 1)

    def forward(self, grid: Tensor, image: Tensor | None = None) -> Tensor:
        """(B, C, R, H) occupancy grids [+ (B, image_dim, H) sector features] -> (B, R, H) logits."""
        if grid.shape[-2:] != (self.grid.range_bins, self.grid.heading_bins):
            raise ValueError(f"expected grids of {self.grid.range_bins}x{self.grid.heading_bins}, got {tuple(grid.shape[-2:])}")
        x = grid
        if self.image_proj is not None:
            if image is None:
                raise ValueError("this SGM has an image branch: pass per-sector image features")
            img = self.image_proj(image)[:, :, None, :].expand(-1, -1, grid.shape[-2], -1)
            x = torch.cat([x, img], dim=1)
        skips = []
        for i, block in enumerate(self.down):
            x = block(x)
            if i < len(POOLS):
                skips.append(x)
                x = F.max_pool2d(x, POOLS[i])
        for i in reversed(range(len(POOLS))):
            x = F.interpolate(x, scale_factor=POOLS[i], mode="nearest")
            x = self.up[i](torch.cat([x, skips[i]], dim=1))
        return self.head(x)[:, 0]

    @staticmethod
    def distribution(logits: Tensor) -> Tensor:
        """Softmax over all cells: (B, R, H) -> (B, R*H)."""
        return torch.softmax(logits.flatten(1), dim=1)


def sector_views(agent_heading: float, grid: RadialGrid = DEFAULT_GRID) -> np.ndarray:
    """(heading_bins,) heading step (0..11) of the view nearest each sector's absolute heading."""
    return np.array([view_index_for_heading(agent_heading + float(h)) % 12 for h in grid.heading_centres()])


def sector_features(view_features: np.ndarray | Tensor, agent_heading: float, grid: RadialGrid = DEFAULT_GRID,
                    rows: tuple[int, ...] = (1,)) -> Tensor:
    """(36, D) panorama features -> (len(rows) * D, heading_bins): each sector gets the views nearest its
    absolute heading in each of ``rows`` (row-major: row ``rows[0]``'s D channels first), the image-branch
    input."""
    feats = torch.as_tensor(view_features, dtype=torch.float32)
    steps = sector_views(agent_heading, grid)
    return torch.cat([feats[[r * 12 + int(s) for s in steps]].T for r in rows]).contiguous()


def save_sgm(model: SubgoalUNet, path, extra: dict | None = None) -> None:
    """Checkpoint = config + grid + state dict (+ metrics), loadable without the training code."""
    torch.save({"config": model.cfg.to_dict(), "grid": asdict(model.grid), "state_dict": model.state_dict(),
                "extra": extra or {}}, path)


def load_sgm(path) -> SubgoalUNet:
    from ..weights_io import load_torch_file

    ckpt = load_torch_file(path, what="SGM checkpoint")
    model = SubgoalUNet(SGMConfig.from_dict(ckpt["config"]), RadialGrid(**ckpt["grid"]))
    model.load_state_dict(ckpt["state_dict"])
    model.eval()
    model.extra = ckpt.get("extra", {})  # type: ignore[attr-defined]
    return model


def num_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


