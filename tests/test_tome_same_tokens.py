"""Token merging with merged A tokens picked before they are weighted (r rows, not |A|) gives the very
tokens and sizes the earlier block did, bit for bit: the reference below is that block, kept here."""

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from avln.mechanisms.tome import bipartite_soft_matching
from avln.models.tome_patch import TokenState, merging_block, with_tome
from avln.models.vit import vit_tiny


def _identity(module):
    return nn.Identity() if module is None else module


def previous_merge_tokens(x, size, plan):
    if plan.r == 0:
        return x, size
    d = x.shape[-1]
    xf = x.float()
    s_a, s_b = size[:, 1::2], size[:, 2::2]
    pick, into, keep = plan.merged.unsqueeze(-1), plan.dest.unsqueeze(-1), plan.kept.unsqueeze(-1)
    mass_b = (xf[:, 2::2] * s_b).scatter_add(1, into.expand(-1, -1, d), (xf[:, 1::2] * s_a).gather(1, pick.expand(-1, -1, d)))
    s_b = s_b.scatter_add(1, into, s_a.gather(1, pick))
    kept_a = x[:, 1::2].gather(1, keep.expand(-1, -1, d))
    new_x = torch.cat([x[:, :1], kept_a, (mass_b / s_b).to(x.dtype)], dim=1)
    return new_x, torch.cat([size[:, :1], s_a.gather(1, keep), s_b], dim=1)


def previous_merging_block(blk, state, r):
    x, size = state
    attn = blk.attn
    y = blk.norm1(x)
    b, n, c = y.shape
    heads = int(attn.num_heads)
    head_dim = int(getattr(attn, "head_dim", attn.qkv.out_features // (3 * heads)))
    q, k, v = attn.qkv(y).reshape(b, n, 3, heads, head_dim).permute(2, 0, 3, 1, 4).unbind(0)
    q, k = _identity(getattr(attn, "q_norm", None))(q), _identity(getattr(attn, "k_norm", None))(k)
    bias = size.log().to(q.dtype).transpose(1, 2).unsqueeze(1)
    o = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
    o = o.transpose(1, 2).reshape(b, n, heads * head_dim)
    o = attn.proj(o)
    x = x + o
    if r > 0:
        x, size = previous_merge_tokens(x, size, bipartite_soft_matching(k.mean(dim=1), r))
    return TokenState(x + blk.mlp(blk.norm2(x)), size)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return vit_tiny(img_size=64).eval()


@pytest.mark.parametrize("n", [1, 4, 10])
@pytest.mark.parametrize("r", [1, 4, 8])
def test_every_block_merges_the_same_tokens_as_before(model, n, r):
    torch.manual_seed(n * 10 + r)
    x = torch.randn(n, 3, 64, 64)
    with torch.inference_mode():
        new = old = TokenState(model.embed(x), torch.ones(n, 17, 1))
        for blk in model.blocks:
            new, old = merging_block(blk, new, r), previous_merging_block(blk, old, r)
            assert torch.equal(new.x, old.x) and torch.equal(new.size, old.size)
        assert new.x.shape[1] < 17


def test_a_key_norm_is_applied_before_matching_as_before(model):
    """timm's qk-norm blocks: the metric is the normed keys."""
    torch.manual_seed(5)
    blk = model.blocks[0]
    saved = blk.attn.__dict__.get("k_norm")
    blk.attn.k_norm = nn.LayerNorm(64)
    try:
        nn.init.normal_(blk.attn.k_norm.weight, 1.0, 0.5)
        state = TokenState(model.embed(torch.randn(3, 3, 64, 64)), torch.ones(3, 17, 1))
        with torch.inference_mode():
            new, old = merging_block(blk, state, 4), previous_merging_block(blk, state, 4)
        assert torch.equal(new.x, old.x) and torch.equal(new.size, old.size)
    finally:
        del blk.attn.k_norm
        if saved is not None:
            blk.attn.k_norm = saved


def test_features_and_exits_of_a_merging_model_are_unchanged(model):
    t = with_tome(model, 2)
    torch.manual_seed(6)
    x = torch.randn(6, 3, 64, 64)
    with torch.inference_mode():
        state = TokenState(t.embed(x), torch.ones(6, 17, 1))
        for blk in t.blocks:
            state = previous_merging_block(blk, state, 2)
        assert torch.equal(t.forward_features(x), t.norm(state.x[:, 0]))
