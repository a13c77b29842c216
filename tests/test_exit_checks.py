"""The exit loop's checks (only views that may exit, fused dot products, reused norms) decide as the
earlier loop did: every block's cosine computed over every active row with ``F.cosine_similarity``."""

import pytest
import torch
import torch.nn.functional as F

from avln.mechanisms.early_exit import exit_allowed, exit_mask
from avln.models.tome_patch import TokenState, with_tome
from avln.models.vit import vit_tiny


def previous_exit_loop(model, x, thresholds, min_layers=1, start=None):
    """The exit loop as it was before the cheaper checks (the reference): the similarity over every active
    row after every block (CLS tokens for a merging model), rows in their given order."""
    n = x.shape[0]
    thr = torch.as_tensor(thresholds, dtype=torch.float32).reshape(-1).clone()
    features = x.new_zeros(n, model.embed_dim)
    exit_layer = torch.full((n,), model.depth, dtype=torch.int64)
    block_rows = []
    h = model._begin(model.embed(x)) if start is None else start[0]
    active = torch.arange(n)
    never = bool((thr >= 1.0).all())
    for li, blk in enumerate(model.blocks, start=1):
        if active.numel() == 0:
            break
        block_rows.append(int(active.numel()))
        nh = start[1] if li == 1 and start is not None else model._step(blk, h)
        if never or not exit_allowed(li, min_layers, model.depth):
            h = nh
            continue
        if isinstance(nh, TokenState):
            sim = F.cosine_similarity(nh.x[:, 0], h.x[:, 0], dim=1)
        else:
            sim = F.cosine_similarity(nh.flatten(1), h.flatten(1), dim=1)
        done = exit_mask(sim, thr, li, min_layers, model.depth)
        if bool(done.any()):
            idx = active[done]
            features[idx] = model.cls_feature(model._tokens(model._rows(nh, done)))
            exit_layer[idx] = li
            keep = ~done
            nh, active, thr = model._rows(nh, keep), active[keep], thr[keep]
        h = nh
    if active.numel():
        features[active] = model.cls_feature(model._tokens(h))
    return features, exit_layer, block_rows


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return vit_tiny(img_size=32).eval()


def mixed_thresholds(model, x, seed):
    """Per-view thresholds drawn from the views' own similarities (so exits fall on many blocks), a third
    of them 1.0 (never exit) at random positions."""
    g = torch.Generator().manual_seed(seed)
    with torch.inference_mode():
        sims = model.forward_layers(x)[1][:, :-1]
    pick = torch.randint(0, sims.shape[1], (len(x),), generator=g)
    thr = sims[torch.arange(len(x)), pick] - 1e-4 * torch.rand(len(x), generator=g)
    thr[torch.randperm(len(x), generator=g)[: len(x) // 3]] = 1.0
    return thr


@pytest.mark.parametrize("merge_r", [0, 2])
@pytest.mark.parametrize("min_layers", [1, 3])
def test_exit_layers_and_features_match_the_previous_loop(tiny, merge_r, min_layers):
    model = with_tome(tiny, merge_r)
    layers_seen = set()
    for seed in range(3):
        torch.manual_seed(seed)
        x = torch.randn(11, 3, 32, 32)
        thr = mixed_thresholds(model, x, seed)
        with torch.inference_mode():
            res = model.forward_early_exit(x, thr, min_layers)
            feats, layers, rows = previous_exit_loop(model, x, thr, min_layers)
        assert torch.equal(res.exit_layer, layers)
        assert res.block_rows == rows
        torch.testing.assert_close(res.features, feats, atol=1e-6, rtol=1e-6)
        layers_seen |= set(layers.tolist())
    assert len(layers_seen) >= 4  # the thresholds exercised exits on several blocks, and full-depth views


def test_resumed_start_and_uniform_thresholds_match_the_previous_loop(tiny):
    torch.manual_seed(3)
    x = torch.randn(8, 3, 32, 32)
    thr = mixed_thresholds(tiny, x, 3)
    with torch.inference_mode():
        start = tiny.first_layer_states(x)
        res = tiny.forward_early_exit(x, thr, 1, start)
        feats, layers, rows = previous_exit_loop(tiny, x, thr, 1, start)
        assert torch.equal(res.exit_layer, layers) and res.block_rows == rows
        torch.testing.assert_close(res.features, feats, atol=1e-6, rtol=1e-6)
        uniform = torch.full((8,), float(thr[thr < 1].median()))  # every view may exit: no reordering
        res = tiny.forward_early_exit(x, uniform)
        feats, layers, rows = previous_exit_loop(tiny, x, uniform)
    assert torch.equal(res.exit_layer, layers) and res.block_rows == rows
    torch.testing.assert_close(res.features, feats, atol=1e-6, rtol=1e-6)


def test_bank_similarities_match_cosine_similarity(tiny):
    torch.manual_seed(4)
    x = torch.randn(5, 3, 32, 32)
    with torch.inference_mode():
        sims = tiny.forward_layers(x)[1]
        h = tiny.embed(x)
        for li, blk in enumerate(tiny.blocks):
            nh = blk(h)
            torch.testing.assert_close(sims[:, li], F.cosine_similarity(nh.flatten(1), h.flatten(1), dim=1),
                                       atol=1e-6, rtol=0)
            h = nh
