"""Which panorama views the continuous agent encodes, composed from the lead's adaptive encoder.

* ``base``: all 36 views (what an agent whose subgoal predictor reads images pays);
* ``sgm``: only the views holding an SGM subgoal (k-extension with k = 0 around them), others zero;
* ``sgm+lsh``: the same views, each first looked up in the episode's LSH cache (threshold 0.95; the design
  is ``honest`` by default -- SimHash of a mean-centred colour thumbnail, verified by normalised
  cross-correlation -- or the paper's raw-RGB cosine with ``lsh_cache="paper"``; see
  :mod:`avln.mechanisms.lsh`).

In discrete VLN navigable views are never served from the cache (they must be fresh). Here the SGM views
are the *only* views, so ``sgm+lsh`` sets ``AdaptiveConfig(cache_navigable=True)``. Views that are not
encoded are never rendered.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from ..encoder import AdaptiveConfig, AdaptivePanoramaEncoder, PanoramaResult
from ..geometry import NUM_VIEWS
from ..mechanisms.kext import KExtConfig
from ..mechanisms.lsh import DEFAULT_PRESET, LSHConfig
from ..models.resnet import ResNet, resnet
from ..registry import Registry

METHODS = Registry.of_names("continuous method", ("base", "sgm", "sgm+lsh"))
CE_LSH_THRESHOLD = 0.95
#: the continuous cache's design (``paper``: the paper's raw-RGB cosine)
CE_LSH_CACHE = DEFAULT_PRESET


@dataclass(frozen=True)
class CNNCost:
    """Per-view cost of a CNN for the encoder's accounting (a CNN has no early exit: depth 1)."""

    macs_per_view: int
    depth: int = 1

    def view_macs(self, layers: int, convention: str = "paper", with_head: bool = False) -> int:
        return self.macs_per_view if layers > 0 else 0

    def full_view_macs(self, convention: str = "paper", with_head: bool = False) -> int:
        return self.macs_per_view

    def first_layer_macs(self) -> int:
        """A CNN has no first-block probe (the ``vit1`` cache metric is ViT-only)."""
        raise ValueError("the vit1 LSH metric needs a ViT; use lsh metric 'cosine' with a CNN backbone")

    def exit_check_macs(self) -> int:
        return 0  # a CNN view never exits early

    def flop_counter_flops(self, layers: int) -> int:
        """2 FLOPs per multiply-accumulate of the convolutions and linear layers."""
        return 2 * self.view_macs(layers)


class CNNBackbone(torch.nn.Module):
    """A ResNet seen through the encoder's ``Backbone`` protocol, with MACs at the input size used."""

    depth = 1

    def __init__(self, cnn: ResNet, image_size: tuple[int, int]):
        super().__init__()
        self.cnn = cnn
        self.image_size = tuple(image_size)

    @property
    def embed_dim(self) -> int:
        return self.cnn.feature_dim

    def forward_features(self, x: Tensor) -> Tensor:
        return self.cnn.forward_features(x)

    def cost_model(self) -> CNNCost:
        return CNNCost(self.cnn.macs(*self.image_size))


@lru_cache(maxsize=1)
def r152_view_macs() -> int:
    """MACs of one 480x640 view through ResNet-152 (conv + linear, no fc): the paper's continuous backbone."""
    with torch.device("meta"):
        return resnet("resnet152").macs(480, 640)


def make_encoder(method: str, backbone, lsh_threshold: float = CE_LSH_THRESHOLD,
                 lsh_cache: str = CE_LSH_CACHE, preprocess=None) -> AdaptivePanoramaEncoder:
    """The encoder of a method over any backbone (our CNN, the shipped ViT); ``preprocess``: the backbone's
    own input transform (default ImageNet normalisation); ``encoder.method`` tells the agent which views to
    render."""
    if method == "base":
        enc = AdaptivePanoramaEncoder(backbone, AdaptiveConfig(), preprocess)
    elif method == "sgm":
        enc = AdaptivePanoramaEncoder(backbone, AdaptiveConfig(kext=KExtConfig(k=0)), preprocess)
    elif method == "sgm+lsh":
        # the subgoal views are the only views encoded, so every one of them may come from the cache
        lsh = LSHConfig.preset(lsh_cache, threshold=lsh_threshold)
        enc = AdaptivePanoramaEncoder(backbone, AdaptiveConfig(kext=KExtConfig(k=0), lsh=lsh, cache_navigable=True),
                                      preprocess)
    else:
        raise METHODS.unknown(method)
    enc.method = method  # type: ignore[attr-defined]
    return enc


def views_to_render(method: str, subgoal_views: Sequence[int]) -> list[int]:
    return list(range(NUM_VIEWS)) if method == "base" else sorted(set(int(v) for v in subgoal_views))


def panorama_array(images: dict[int, np.ndarray], view_size: tuple[int, int]) -> np.ndarray:
    """(36, H, W, 3) panorama of which only ``images`` were rendered (the rest are black, unused)."""
    pano = np.zeros((NUM_VIEWS, *view_size, 3), np.uint8)
    for v, im in images.items():
        pano[v] = im
    return pano


def encode_panorama(encoder: AdaptivePanoramaEncoder, images: dict[int, np.ndarray], subgoal_views: Sequence[int],
                    view_size: tuple[int, int]) -> PanoramaResult:
    """Run the encoder on a panorama of which only ``images`` were rendered (the rest are black, unused)."""
    return encoder.encode(panorama_array(images, view_size), list(subgoal_views))
