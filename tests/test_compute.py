"""Analytic compute against the paper's numbers and against torch's flop counter on the real module."""

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from avln.compute import ViTCost
from avln.models.vit import vit_base_patch16_224, vit_tiny


def test_vit_b16_matches_published_gmacs():
    cost = ViTCost.from_config(vit_base_patch16_224().cfg)
    assert round(cost.full_view_macs("paper") / 1e9, 2) == 16.86  # thop / the paper
    assert round(cost.full_view_macs("full") / 1e9, 2) == 17.57  # + attention matrix products
    assert cost.view_macs(0) == 0
    per_block = cost.block("paper")
    assert cost.view_macs(5) == cost.view_macs(4) + per_block
    with pytest.raises(ValueError):
        cost.view_macs(13)
    with pytest.raises(ValueError):
        cost.block("thop")


@pytest.mark.parametrize("layers", [1, 6, 12])
def test_flops_match_torch_flop_counter(layers):
    torch.manual_seed(0)
    model = vit_tiny(img_size=48).eval()
    for blk in model.blocks:
        blk.attn.fused_attn = False  # explicit matmuls, visible to the counter
    x = torch.randn(3, 3, 48, 48)
    counter = FlopCounterMode(display=False)
    with counter, torch.inference_mode():
        h = model.embed(x)
        for blk in model.blocks[:layers]:
            h = blk(h)
    assert counter.get_total_flops() == 3 * ViTCost.from_config(model.cfg).flop_counter_flops(layers)
