"""The early-exit ViT: timm layout, exit criterion against a slow reference, state-dict loading."""

import importlib.util

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from avln.models.vit import (
    ViTConfig, VisionTransformer, config_from_state_dict, load_timm_state_dict, preprocess, vit_base_patch16_224, vit_tiny,
)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return vit_tiny(img_size=32).eval()


def reference_exit(model, x, thresholds):
    """Obvious per-view loop: run blocks one at a time, stop at the first similarity above threshold."""
    feats, layers = [], []
    for i in range(len(x)):
        h = model.embed(x[i : i + 1])
        for li, blk in enumerate(model.blocks, start=1):
            nh = blk(h)
            sim = F.cosine_similarity(nh.flatten(), h.flatten(), dim=0)
            h = nh
            if li < model.depth and thresholds[i] < 1.0 and sim > thresholds[i]:
                break
        feats.append(model.norm(h[:, 0]))
        layers.append(li)
    return torch.cat(feats), torch.tensor(layers)


def test_timm_parameter_names():
    keys = set(vit_base_patch16_224(num_classes=1000).state_dict())
    expected = {"cls_token", "pos_embed", "patch_embed.proj.weight", "patch_embed.proj.bias", "norm.weight",
                "norm.bias", "head.weight", "head.bias"}
    for i in range(12):
        for part in ("norm1", "attn.qkv", "attn.proj", "norm2", "mlp.fc1", "mlp.fc2"):
            expected |= {f"blocks.{i}.{part}.weight", f"blocks.{i}.{part}.bias"}
    assert keys == expected


def test_thresholds_one_equal_full_forward(tiny):
    x = torch.randn(7, 3, 32, 32)
    with torch.inference_mode():
        full = tiny.forward_features(x)
        res = tiny.forward_early_exit(x, torch.ones(7))
    assert torch.equal(full, res.features)
    assert res.exit_layer.tolist() == [12] * 7
    assert res.block_rows == [7] * 12


@pytest.mark.parametrize("thr", [0.9, 0.99, 0.995, 0.999])
def test_budgeted_batch_matches_per_view_reference(tiny, thr):
    torch.manual_seed(1)
    x = torch.randn(9, 3, 32, 32)
    thresholds = torch.full((9,), thr)
    thresholds[::3] = 1.0  # some views never exit
    with torch.inference_mode():
        res = tiny.forward_early_exit(x, thresholds)
        ref_f, ref_l = reference_exit(tiny, x, thresholds)
    assert torch.equal(res.exit_layer, ref_l)
    torch.testing.assert_close(res.features, ref_f, atol=1e-5, rtol=1e-5)
    # budgeted batch: block b runs exactly on the views with exit layer >= b
    assert res.block_rows == [int((ref_l >= b).sum()) for b in range(1, 13) if (ref_l >= b).any()]


def test_forward_layers_bank_matches_exit(tiny):
    x = torch.randn(5, 3, 32, 32)
    with torch.inference_mode():
        feats, sims = tiny.forward_layers(x)
        res = tiny.forward_early_exit(x, torch.full((5,), 0.99))
    for i in range(5):
        above = [l for l in range(1, 12) if sims[i, l - 1] > 0.99]
        layer = above[0] if above else 12
        assert res.exit_layer[i] == layer
        torch.testing.assert_close(res.features[i], feats[i, layer - 1], atol=1e-5, rtol=1e-5)


def test_state_dict_roundtrip_and_config_inference(tiny):
    state = tiny.state_dict()
    cfg = config_from_state_dict(state, num_heads=3)
    assert (cfg.img_size, cfg.embed_dim, cfg.depth, cfg.mlp_ratio) == (32, 192, 12, 4.0)
    clone = load_timm_state_dict(state, num_heads=3).eval()
    x = torch.randn(2, 3, 32, 32)
    with torch.inference_mode():
        assert torch.equal(clone.forward_features(x), tiny.forward_features(x))


def test_wrong_image_size_is_a_clear_error(tiny):
    with pytest.raises(ValueError, match="32x32"):
        tiny.forward_features(torch.randn(1, 3, 48, 48))
    with pytest.raises(ValueError, match="uint8"):
        preprocess(np.zeros((2, 32, 32, 3), np.float32))
    with pytest.raises(ValueError, match="thresholds"):
        tiny.forward_early_exit(torch.randn(2, 3, 32, 32), torch.ones(3))


@pytest.mark.skipif(importlib.util.find_spec("timm") is None, reason="timm not installed (scripts/setup.sh installs it)")
def test_loads_timm_vit_and_matches_its_features():
    from avln.models.timm_compat import import_timm

    timm = import_timm()
    ref = timm.create_model("vit_tiny_patch16_224", pretrained=False, num_classes=0).eval()
    ours = load_timm_state_dict(ref.state_dict(), num_heads=3).eval()
    x = torch.randn(2, 3, 224, 224)
    with torch.inference_mode():
        expected = ref.forward_features(x)[:, 0]
        torch.testing.assert_close(ours.forward_features(x), expected, atol=1e-5, rtol=1e-5)
