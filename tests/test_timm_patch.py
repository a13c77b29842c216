"""apply_early_exit: a stock timm ViT, patched in place, behaves exactly like our ViT with its weights.

Two kinds of test: against real timm (skipped only where timm is not installed), and against a
small timm-layout module built here from our own blocks, so that the patch and its refusals are tested
even without timm.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from avln.compute import cost_model
from avln.encoder import AdaptiveConfig, AdaptivePanoramaEncoder, ViewStatus
from avln.mechanisms.early_exit import ExitConfig
from avln.mechanisms.kext import KExtConfig
from avln.mechanisms.lsh import LSHConfig
from avln.models import apply_early_exit
from avln.models.timm_compat import import_timm
from avln.models.timm_patch import TimmEarlyExit
from avln.models.vit import Block, PatchEmbed, ViTConfig, VisionTransformer, load_timm_state_dict, preprocess

NAV = [3, 20, 33]
ATOL = 1e-6


def _timm():
    """timm, or skip where it is not installed (scripts/setup.sh installs it, so CI runs these). Imported
    through avln.models.timm_compat, which lets PyPI's CUDA torchvision import beside the CPU torch; an
    installed timm that still cannot be imported fails the test rather than skipping it."""
    timm = import_timm()
    if timm is None:
        pytest.skip("timm not installed (scripts/setup.sh installs it)")
    return timm


def _timm_vit(**kw) -> nn.Module:
    timm = _timm()
    torch.manual_seed(0)
    args = dict(pretrained=False, img_size=32, num_classes=0)
    args.update(kw)
    return timm.create_model("vit_tiny_patch16_224", **args).eval()


class TimmLayoutViT(nn.Module):
    """timm's VisionTransformer attribute layout and forward semantics (tokens out of forward_features,
    class-token pooling in forward_head), built from our own blocks: a stand-in when timm is absent."""

    def __init__(self, cfg: ViTConfig):
        super().__init__()
        self.global_pool, self.num_prefix_tokens, self.num_reg_tokens = "token", 1, 0
        self.no_embed_class, self.dynamic_img_size, self.embed_dim = False, False, cfg.embed_dim
        self.patch_embed = PatchEmbed(cfg)
        self.cls_token = nn.Parameter(torch.randn(1, 1, cfg.embed_dim) * 0.02)
        self.reg_token = None
        self.pos_embed = nn.Parameter(torch.randn(1, cfg.num_tokens, cfg.embed_dim) * 0.02)
        self.pos_drop, self.patch_drop, self.norm_pre = nn.Dropout(0.1), nn.Identity(), nn.Identity()
        self.blocks = nn.Sequential(*[Block(cfg) for _ in range(cfg.depth)])
        self.norm = nn.LayerNorm(cfg.embed_dim, eps=cfg.eps)
        self.attn_pool, self.fc_norm, self.head_drop = None, nn.Identity(), nn.Dropout(0.0)
        self.head = nn.Linear(cfg.embed_dim, 5)

    def forward_features(self, x: Tensor) -> Tensor:
        x = self.patch_embed(x)
        x = self.pos_drop(torch.cat([self.cls_token.expand(len(x), -1, -1), x], 1) + self.pos_embed)
        return self.norm(self.blocks(self.norm_pre(self.patch_drop(x))))

    def forward_head(self, x: Tensor) -> Tensor:
        return self.head(self.head_drop(self.fc_norm(x[:, 0])))

    def forward(self, x: Tensor) -> Tensor:
        return self.forward_head(self.forward_features(x))


TINY = ViTConfig(img_size=32, embed_dim=48, depth=6, num_heads=3)


def _fake() -> TimmLayoutViT:
    torch.manual_seed(0)
    return TimmLayoutViT(TINY).eval()


def _ours(model: nn.Module) -> VisionTransformer:
    """Our ViT with the same weights (what load_timm_state_dict makes of the patched model's state dict)."""
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("head.")}
    return load_timm_state_dict(state, num_heads=model.blocks[0].attn.num_heads).eval()


def _spread_thresholds(model: nn.Module, x: Tensor) -> Tensor:
    """Per-view thresholds spread across the model's own similarities, so views exit at many layers."""
    with torch.inference_mode():
        sims = model.forward_layers(x)[1][:, :-1]
    q = torch.linspace(0.05, 0.999, len(x))
    thr = torch.quantile(sims.flatten(), q)
    thr[::5] = 1.0  # some views never exit
    return thr


def _check_same_backbone(patched: nn.Module, ours: VisionTransformer, x: Tensor) -> None:
    with torch.inference_mode():
        torch.testing.assert_close(patched.forward_features(x), ours.forward_features(x), atol=ATOL, rtol=0)
        a, b = patched.forward_layers(x, with_probe=True), ours.forward_layers(x, with_probe=True)
        for got, want in zip(a, b):
            torch.testing.assert_close(got, want, atol=ATOL, rtol=0)
        assert len(patched.forward_layers(x)) == 2
        for got, want in zip(patched.first_layer_states(x), ours.first_layer_states(x)):
            torch.testing.assert_close(got, want, atol=ATOL, rtol=0)
        torch.testing.assert_close(patched.first_layer_probe(x), ours.first_layer_probe(x), atol=ATOL, rtol=0)
        thr = _spread_thresholds(ours, x)
        for min_layers in (1, 3):
            got, want = patched.forward_early_exit(x, thr, min_layers), ours.forward_early_exit(x, thr, min_layers)
            assert torch.equal(got.exit_layer, want.exit_layer)
            assert got.block_rows == want.block_rows
            torch.testing.assert_close(got.features, want.features, atol=ATOL, rtol=0)
            exited = got.exit_layer[got.exit_layer < patched.depth]
            assert len(set(exited.tolist())) >= 3, f"views should exit at several layers: {got.exit_layer.tolist()}"
            assert (got.exit_layer == patched.depth).any()
        # resuming from precomputed (tokens, block-1 output), as the vit1 cache probe does
        start = patched.first_layer_states(x)
        got, want = patched.forward_early_exit(x, thr, 1, start), ours.forward_early_exit(x, thr, 1)
        assert torch.equal(got.exit_layer, want.exit_layer)
        torch.testing.assert_close(got.features, want.features, atol=ATOL, rtol=0)
    assert patched.embed_dim == ours.embed_dim and patched.depth == ours.depth
    assert patched.cfg == ours.cfg
    assert patched.cost_model() == cost_model(ours) == cost_model(patched)


ENCODER_CONFIGS = {
    "kext+exit+lsh": AdaptiveConfig(kext=KExtConfig(4), exit=ExitConfig(aggressiveness=0.0023), lsh=LSHConfig()),
    "kext+exit+lsh-vit1": AdaptiveConfig(kext=KExtConfig(4), exit=ExitConfig(aggressiveness=0.0023),
                                         lsh=LSHConfig(metric="vit1", threshold=0.99)),
}


def _check_same_encoder(patched: nn.Module, ours: VisionTransformer, img: int, require_exits: bool) -> None:
    """Same PanoramaResults from both backbones; ``require_exits``: the rank-threshold configs must exit
    views at several layers too (the plain-MuE config, tuned to the model's similarities, always must)."""
    rng = np.random.default_rng(0)
    pano = rng.integers(0, 256, (36, img, img, 3), dtype=np.uint8)
    noisy = np.clip(pano.astype(np.int16) + rng.integers(-3, 4, pano.shape), 0, 255).astype(np.uint8)
    with torch.inference_mode():
        median = float(ours.forward_layers(preprocess(pano))[1][:, :-1].median())
    mue = AdaptiveConfig(kext=KExtConfig(4), exit=ExitConfig(mode="uniform", threshold=median), lsh=LSHConfig())
    for name, config in {**ENCODER_CONFIGS, "kext+mue+lsh": mue}.items():
        encoders = [AdaptivePanoramaEncoder(m, config) for m in (patched, ours)]
        assert encoders[0].cost == encoders[1].cost
        seen, exit_layers = set(), set()
        for step, images in enumerate((pano, noisy)):  # the noisy copy hits the cache
            got, want = (e.encode(images, NAV) for e in encoders)
            torch.testing.assert_close(got.features, want.features, atol=ATOL, rtol=0, msg=f"{name} step {step}")
            assert np.array_equal(got.layers, want.layers), name
            assert np.array_equal(got.status, want.status), name
            assert got.block_rows == want.block_rows and got.overhead_macs == want.overhead_macs
            seen |= set(got.status.tolist())
            exit_layers |= set(got.layers[got.status == ViewStatus.EXITED].tolist())
        if require_exits or config is mue:
            assert len(exit_layers) >= 2, f"{name}: views should exit at several layers, got {exit_layers}"
        if config.lsh is not None:
            assert ViewStatus.CACHED in seen, name
        if config.kext is not None:
            assert ViewStatus.MASKED in seen, name


# --- real timm ----------------------------------------------------------------------------------------


def test_timm_vit_matches_our_vit_with_its_weights():
    model = _timm_vit()
    ours = _ours(model)
    x = torch.randn(12, 3, 32, 32)
    with torch.inference_mode():
        tokens = model.forward_features(x)
    patched = apply_early_exit(model)
    assert patched is model and isinstance(model, TimmEarlyExit)
    with torch.inference_mode():
        assert torch.equal(model.forward_tokens(x), tokens)  # timm's original, kept
        torch.testing.assert_close(model.forward_features(x), tokens[:, 0], atol=ATOL, rtol=0)
    _check_same_backbone(model, ours, x)


def test_timm_vit_in_the_adaptive_encoder_equals_our_vit():
    model = apply_early_exit(_timm_vit())
    _check_same_encoder(model, _ours(model), 32, require_exits=True)


def test_timm_logits_and_state_dict_unchanged_and_patch_is_idempotent():
    model = _timm_vit(num_classes=10, depth=2)
    x = torch.randn(3, 3, 32, 32)
    with torch.inference_mode():
        logits = model(x)
    keys = list(model.state_dict())
    apply_early_exit(model)
    assert apply_early_exit(model) is model
    with torch.inference_mode():
        assert torch.equal(model(x), logits)
    assert list(model.state_dict()) == keys
    other = apply_early_exit(_timm_vit(depth=1))
    assert type(other) is type(model)  # one patched class per timm class


def test_timm_dropouts_are_identity_in_eval():
    model = _timm_vit(depth=2, pos_drop_rate=0.3, patch_drop_rate=0.5, drop_rate=0.2)
    x = torch.randn(4, 3, 32, 32)
    with torch.inference_mode():
        tokens = model.forward_features(x)
        apply_early_exit(model)
        torch.testing.assert_close(model.forward_features(x), tokens[:, 0], atol=ATOL, rtol=0)
        res = model.forward_early_exit(x, torch.ones(4))
    torch.testing.assert_close(res.features, tokens[:, 0], atol=ATOL, rtol=0)


@pytest.mark.parametrize("kw, reason", [
    (dict(global_pool="avg"), "global_pool='avg'"),
    (dict(global_pool=""), "global_pool=''"),
    (dict(global_pool="map"), "global_pool='map'"),
    (dict(reg_tokens=4), "register tokens"),
    (dict(no_embed_class=True), "no_embed_class"),
    (dict(class_token=False, global_pool="avg"), "no class token"),
    (dict(dynamic_img_size=True), "dynamic_img_size"),
    (dict(fc_norm=True), "fc_norm"),
    (dict(pre_norm=True), "norm_pre"),
])
def test_timm_variants_that_cannot_exit_exactly_are_refused(kw, reason):
    model = _timm_vit(depth=1, **kw)
    with pytest.raises(ValueError, match=reason.replace("(", r"\(")):
        apply_early_exit(model)
    assert not isinstance(model, TimmEarlyExit)  # left as it was


# --- timm layout without timm ------------------------------------------------------------------------


def test_timm_layout_module_matches_our_vit():
    model = _fake()
    ours = _ours(model)
    x = torch.randn(12, 3, 32, 32)
    with torch.inference_mode():
        tokens, logits = model.forward_features(x), model(x)
        apply_early_exit(model)
        assert torch.equal(model.forward_tokens(x), tokens)
        assert torch.equal(model(x), logits)
    _check_same_backbone(model, ours, x)


def test_timm_layout_module_in_the_adaptive_encoder_equals_our_vit():
    model = apply_early_exit(_fake())
    _check_same_encoder(model, _ours(model), 32, require_exits=False)


def _set(**attrs):
    def change(m: nn.Module) -> None:
        for k, v in attrs.items():
            setattr(m, k, v)
    return change


@pytest.mark.parametrize("change, reason", [
    (_set(global_pool="avg"), "global_pool='avg'"),
    (_set(attn_pool=nn.Linear(48, 48)), "attention pooling"),
    (_set(num_reg_tokens=2), "register tokens"),
    (_set(no_embed_class=True), "no_embed_class"),
    (_set(cls_token=None), "no class token"),
    (_set(dynamic_img_size=True), "dynamic_img_size"),
    (_set(fc_norm=nn.LayerNorm(48)), "fc_norm is LayerNorm"),
    (_set(norm_pre=nn.LayerNorm(48)), "norm_pre is LayerNorm"),
    (_set(pos_drop=nn.ReLU()), "pos_drop is ReLU"),
    (_set(pos_embed=nn.Parameter(torch.zeros(1, 6, 48))), "pos_embed of shape"),
    (lambda m: delattr(m, "norm"), "missing norm"),
])
def test_unsupported_layouts_are_refused(change, reason):
    model = _fake()
    change(model)
    with pytest.raises(ValueError, match=reason):
        apply_early_exit(model)
    assert not isinstance(model, TimmEarlyExit)


def test_not_a_module_is_refused():
    with pytest.raises(ValueError, match="nn.Module"):
        apply_early_exit(object())


def test_import_timm_is_none_only_where_timm_is_absent(monkeypatch):
    import importlib.util
    import sys

    real_find_spec = importlib.util.find_spec
    monkeypatch.delitem(sys.modules, "timm", raising=False)
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "timm" else real_find_spec(name, *a))
    assert import_timm() is None


def test_torchvision_stub_schemas_only_where_its_extension_cannot_load():
    from avln.models import timm_compat

    if _timm() is None:  # skips
        return
    import torchvision

    assert not timm_compat.ensure_torchvision_importable()  # torchvision imported: never touched again
    stubbed = timm_compat._stub_library is not None
    assert stubbed == (not torchvision.extension._has_ops())
    assert hasattr(torch.ops.torchvision, "nms") and hasattr(torch.ops.torchvision, "qnms")
