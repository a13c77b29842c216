"""Token merging (ToMe-style) and the peer methods nav-only / random-k.

Matching against a slow loop over pairs, mass preservation of merges, r = 0 as an exact no-op, the
CLS-token exit check, MACs against torch's flop counter on the real patched model, timm's layout against
ours on the same weights, the encoder composing it with k-extension / exits / cache, and the harness's
peers as exact equivalents of k-extension settings on the tiny world.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

from avln.bank import BankEntry
from avln.compute import ViTCost, cost_model, scaled_tome_r
from avln.encoder import AdaptiveConfig, AdaptivePanoramaEncoder, ViewStatus
from avln.graph import DataError
from avln.mechanisms.early_exit import ExitConfig
from avln.mechanisms.kext import KExtConfig
from avln.mechanisms.lsh import LSHConfig
from avln.mechanisms.tome import ToMeConfig, bipartite_soft_matching, merge_tokens, merges_at, token_schedule
from avln.models.timm_compat import import_timm
from avln.models.tome_patch import TokenState, apply_tome, is_merging, with_tome
from avln.models.vit import VIT_B16_CONFIG, load_timm_state_dict, vit_tiny

NAV = [3, 20, 33]


def _model(img: int = 64, seed: int = 0):
    torch.manual_seed(seed)
    return vit_tiny(img_size=img).eval()  # 64 px: CLS + 16 patches


def _images(n: int, side: int = 64, seed: int = 0) -> torch.Tensor:
    return torch.randn(n, 3, side, side, generator=torch.Generator().manual_seed(seed))


# ------------------------------------------------------------------------------------------- the mechanism


def _slow_plan(metric: torch.Tensor, r: int):
    """The obvious loops: every A token (positions 1, 3, ...) against every B token (2, 4, ...), cosine
    similarity, first best B; the r best-scoring A tokens (ties: lower index first) merge."""
    out = []
    for img in metric.double():
        a_pos, b_pos = list(range(1, len(img), 2)), list(range(2, len(img), 2))
        if not b_pos:  # nothing to merge into
            out.append(([], list(range(len(a_pos))), []))
            continue
        best = []
        for i in a_pos:
            sims = [float(F.cosine_similarity(img[i], img[j], dim=0)) for j in b_pos]
            j = max(range(len(sims)), key=lambda q: (sims[q], -q))
            best.append((sims[j], j))
        order = sorted(range(len(a_pos)), key=lambda q: (-best[q][0], q))
        rr = min(r, len(a_pos))
        merged = order[:rr]
        out.append((merged, sorted(order[rr:]), [best[q][1] for q in merged]))
    return out


@pytest.mark.parametrize("tokens,r", [(11, 0), (11, 1), (11, 3), (11, 5), (10, 4), (12, 9), (2, 3)])
def test_bipartite_matching_equals_slow_reference(tokens, r):
    metric = torch.randn(3, tokens, 6, generator=torch.Generator().manual_seed(tokens * 10 + r))
    plan = bipartite_soft_matching(metric, r)
    for n, (merged, kept, dest) in enumerate(_slow_plan(metric, r)):
        assert plan.merged[n].tolist() == merged and plan.kept[n].tolist() == kept and plan.dest[n].tolist() == dest
    assert plan.r == merges_at(tokens, r)


def test_merge_is_a_size_weighted_average_and_preserves_mass():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 13, 4, generator=g)
    size = torch.randint(1, 5, (2, 13, 1), generator=g).float()
    plan = bipartite_soft_matching(torch.randn(2, 13, 3, generator=g), 4)
    y, s = merge_tokens(x, size, plan)
    assert y.shape == (2, 9, 4) and s.shape == (2, 9, 1)
    torch.testing.assert_close((y * s).sum(1), (x * size).sum(1))  # mass
    assert torch.equal(s.sum(1), size.sum(1))  # total size, exactly
    assert torch.equal(y[:, 0], x[:, 0]) and torch.equal(s[:, 0], size[:, 0])  # CLS untouched
    # by hand: B token j of image 0 = weighted mean of itself and the A tokens sent to it
    a, b = x[0, 1::2], x[0, 2::2]
    sa, sb = size[0, 1::2, 0], size[0, 2::2, 0]
    nk = plan.kept.shape[1]
    for j in range(b.shape[0]):
        senders = [int(q) for q, d in zip(plan.merged[0], plan.dest[0]) if int(d) == j]
        w = sb[j] + sum(sa[q] for q in senders)
        want = (b[j] * sb[j] + sum(a[q] * sa[q] for q in senders)) / w
        torch.testing.assert_close(y[0, 1 + nk + j], want)
        assert float(s[0, 1 + nk + j, 0]) == float(w)
    assert torch.equal(y[0, 1 : 1 + nk], a[plan.kept[0]])  # kept A tokens, bit for bit, in order


def test_token_schedule_and_config():
    assert token_schedule(50, 12, 4) == (50, 46, 42, 38, 34, 30, 26, 22, 18, 14, 10, 6, 3)
    assert token_schedule(197, 12, 16)[-2] == 21 and token_schedule(50, 12, 0) == (50,) * 13
    assert scaled_tome_r(4, 50, 197) == 16 and scaled_tome_r(0, 50, 197) == 0
    with pytest.raises(DataError):
        ToMeConfig(-1)


# ---------------------------------------------------------------------------------------------- the patch


def _old_forward_features(m, x):
    """The plain ViT's loop as it was before the state hooks."""
    h = m.embed(x)
    for blk in m.blocks:
        h = blk(h)
    return m.norm(h[:, 0])


def _old_early_exit(m, x, thr):
    """The pre-hook exit loop (flattened-state MuE similarity, budgeted batch)."""
    n = len(x)
    feats, layers = x.new_zeros(n, m.embed_dim), torch.full((n,), m.depth)
    h, active, thr = m.embed(x), torch.arange(n), thr.clone()
    for li, blk in enumerate(m.blocks, start=1):
        nh = blk(h)
        if li < m.depth:
            done = (F.cosine_similarity(nh.flatten(1), h.flatten(1), dim=1) > thr) & (thr < 1.0)
            feats[active[done]], layers[active[done]] = m.norm(nh[done][:, 0]), li
            nh, active, thr = nh[~done], active[~done], thr[~done]
        h = nh
    feats[active] = m.norm(h[:, 0])
    return feats, layers


@torch.inference_mode()
def test_tome_off_and_r0_are_bit_identical_to_the_plain_vit():
    m, x = _model(), _images(5)
    thr = torch.tensor([0.2, 1.0, 0.5, 0.9, 0.0])
    plain = _old_forward_features(m, x)
    assert torch.equal(m.forward_features(x), plain)  # the hooks changed nothing
    f_old, l_old = _old_early_exit(m, x, thr)
    res = m.forward_early_exit(x, thr)
    assert torch.equal(res.features, f_old) and torch.equal(res.exit_layer, l_old) and bool((l_old < 12).any())
    assert with_tome(m, 0) is m
    m0 = apply_tome(_model(), 0)
    assert not is_merging(m0) and torch.equal(m0.forward_features(x), plain)
    r0 = m0.forward_early_exit(x, thr)
    assert torch.equal(r0.features, res.features) and torch.equal(r0.exit_layer, res.exit_layer)
    assert cost_model(m0) == ViTCost.from_config(m.cfg)
    images = np.random.default_rng(0).integers(0, 255, (36, 64, 64, 3), dtype=np.uint8)
    for cfg in (AdaptiveConfig(kext=KExtConfig(2), exit=ExitConfig(aggressiveness=0.05)), AdaptiveConfig()):
        a = AdaptivePanoramaEncoder(m, cfg).encode(images, NAV)
        b = AdaptivePanoramaEncoder(m, dataclasses.replace(cfg, tome=ToMeConfig(0))).encode(images, NAV)
        assert torch.equal(a.features, b.features) and np.array_equal(a.layers, b.layers)


@torch.inference_mode()
def test_merging_view_shares_weights_and_leaves_the_model_alone():
    m, x = _model(), _images(3)
    before = m.forward_features(x)
    t = with_tome(m, 3)
    assert is_merging(t) and not is_merging(m) and type(m).__name__ == "VisionTransformer"
    assert t.blocks[0].attn.qkv.weight is m.blocks[0].attn.qkv.weight
    out = t.forward_features(x)
    assert out.shape == before.shape and not torch.allclose(out, before)
    assert torch.equal(m.forward_features(x), before)
    assert t.forward_tokens(x).shape == (3, token_schedule(17, 12, 3)[-1], 192)


@torch.inference_mode()
def test_exit_check_compares_the_cls_token_of_consecutive_layers():
    """With merging the states before and after a block differ in length; the exit similarity is the
    cosine of their CLS tokens, and a view exits at the first block where that cosine reaches its threshold."""
    t, x = with_tome(_model(), 2), _images(4, seed=3)
    h = t._begin(t.embed(x))
    by_hand = []
    for blk in t.blocks:
        nh = t._step(blk, h)
        assert nh.x.shape[1] < h.x.shape[1] or h.x.shape[1] <= 2
        by_hand.append(F.cosine_similarity(nh.x[:, 0], h.x[:, 0], dim=1))
        h = nh
    by_hand = torch.stack(by_hand, 1)
    feats, sims = t.forward_layers(x)
    torch.testing.assert_close(sims, by_hand, atol=1e-6, rtol=0)  # one fused dot product: rounding only
    # thresholds just under each view's CLS similarity at a target layer (the last view never exits)
    target = torch.tensor([3, 5, 8, 12])
    thr = torch.tensor([float(by_hand[i, target[i] - 1]) - 1e-4 if target[i] < 12 else 1.0 for i in range(4)])
    res = t.forward_early_exit(x, thr)
    first = [int(next((l + 1 for l in range(11) if by_hand[i, l] > thr[i] and thr[i] < 1), 12)) for i in range(4)]
    assert res.exit_layer.tolist() == first and first[-1] == 12 and min(first) < 12
    # budgeted batch rows and a bank of the merged net replay the same exits (rows are independent)
    entry = BankEntry(feats, sims)
    bf, bl, rows = entry.run(np.arange(4), thr.numpy(), 1)
    assert bl.tolist() == first and rows == res.block_rows
    torch.testing.assert_close(bf, res.features, atol=1e-5, rtol=1e-5)
    assert cost_model(t).exit_check_macs() == 3 * 192


@pytest.mark.parametrize("r,layers", [(2, 1), (2, 7), (3, 12), (8, 12)])
def test_macs_match_flop_counter_on_the_patched_model(r, layers):
    t = with_tome(_model(), r)
    for blk in t.blocks:
        blk.attn.fused_attn = False  # explicit matmuls, visible to the counter
    x = _images(2)
    counter = FlopCounterMode(display=False)
    with counter, torch.inference_mode():
        h = t._begin(t.embed(x))
        for blk in t.blocks[:layers]:
            h = t._step(blk, h)
    cost = cost_model(t)
    assert h.x.shape[1] == cost.schedule[layers]
    assert counter.get_total_flops() == 2 * cost.flop_counter_flops(layers)
    plain = ViTCost.from_config(t.cfg)
    assert cost.view_macs(layers, "full") < plain.view_macs(layers, "full") or layers == 1
    assert cost.view_macs(layers) == cost.patch_embed + sum(cost.block_macs(i) for i in range(layers)) \
        + 2 * cost.schedule[layers] * 192


def test_b16_and_tiny_reductions():
    tiny = ViTCost.from_config(vit_tiny().cfg, tome_r=4)
    b16 = ViTCost.from_config(VIT_B16_CONFIG, tome_r=16)
    full_tiny = ViTCost.from_config(vit_tiny().cfg).full_view_macs()
    assert 1.6 < full_tiny / tiny.full_view_macs() < 2.4
    assert round(b16.full_view_macs() / 1e9, 1) < 16.86 / 1.6


@torch.inference_mode()
def test_timm_patch_equals_our_patch_on_the_same_weights():
    timm = import_timm()
    if timm is None:
        pytest.skip("timm not installed (scripts/setup.sh installs it)")
    torch.manual_seed(0)
    tm = timm.create_model("vit_tiny_patch16_224", pretrained=False, img_size=64, num_classes=0).eval()
    ours = apply_tome(load_timm_state_dict(tm.state_dict(), num_heads=3), 3)
    tview = with_tome(tm, 3)
    assert type(tm).__name__ == "VisionTransformer"  # the view leaves timm's model unpatched
    x = _images(3, seed=5)
    torch.testing.assert_close(tview.forward_features(x), ours.forward_features(x), atol=1e-5, rtol=1e-5)
    thr = torch.tensor([0.95, 1.0, 0.9])
    a, b = tview.forward_early_exit(x, thr), ours.forward_early_exit(x, thr)
    assert torch.equal(a.exit_layer, b.exit_layer) and a.block_rows == b.block_rows
    torch.testing.assert_close(a.features, b.features, atol=1e-5, rtol=1e-5)
    assert cost_model(tview) == cost_model(ours)
    apply_tome(tm, 3)  # in place, one line
    assert is_merging(tm) and tm.forward(x).shape == (3, 192)
    torch.testing.assert_close(tm.forward_features(x), ours.forward_features(x), atol=1e-5, rtol=1e-5)


@torch.inference_mode()
def test_encoder_composes_tome_with_kext_exits_and_cache():
    m = _model()
    images = np.random.default_rng(1).integers(0, 255, (36, 64, 64, 3), dtype=np.uint8)
    cfg = AdaptiveConfig(kext=KExtConfig(2), exit=ExitConfig(aggressiveness=0.2, min_layers=2),
                         lsh=LSHConfig.preset("honest"), tome=ToMeConfig(3))
    enc = AdaptivePanoramaEncoder(m, cfg)
    assert cfg.name == "kext+exit+lsh+tome" and enc.cost.merging and not is_merging(m)
    res = enc.encode(images, NAV)
    keep = KExtConfig(2).keep(NAV)
    assert np.array_equal(res.layers > 0, keep) and (res.status == ViewStatus.MASKED).sum() == (~keep).sum()
    assert res.macs(enc.cost) == sum(enc.cost.view_macs(int(l)) for l in res.layers) + res.overhead_macs
    again = enc.encode(images, NAV)  # the same panorama: its non-navigable views come from the cache
    assert (again.status == ViewStatus.CACHED).sum() == (keep & ~np.isin(np.arange(36), NAV)).sum()
    plain = AdaptivePanoramaEncoder(m, dataclasses.replace(cfg, tome=None, lsh=None)).encode(images, NAV)
    assert res.macs(enc.cost) < plain.macs(cost_model(m))
    with pytest.raises(ValueError, match="bank"):
        enc.encode(images, NAV, bank=BankEntry(torch.zeros(36, 12, 192), torch.zeros(36, 12)))
    with pytest.raises(ValueError, match="vit1"):
        AdaptivePanoramaEncoder(m, dataclasses.replace(cfg, lsh=LSHConfig(metric="vit1")))


# ------------------------------------------------------------------------------------------- the harness


def test_method_names():
    from avln.evaluation import MethodParams, expand_runs, method_config, method_mechanisms, run_label

    p = MethodParams(k=3, tome_r=2)
    assert method_config("nav-only", p).kext == KExtConfig(0, "index")
    assert method_config("random-k", p).kext == KExtConfig(3, "random")
    assert method_config("all+tome", p).tome == ToMeConfig(2) and method_mechanisms("all+tome") >= {"lsh", "tome"}
    assert method_config("nav-only+tome", p).name == "kext+tome"
    for bad in ("nav-only+thresholds", "nav-only+lsh", "kext+nav-only", "random-k+all", "tome+fast"):
        with pytest.raises(DataError):
            method_mechanisms(bad)
    runs = expand_runs(["nav-only", "random-k", "kext+tome"], p, {"k": (1, 2), "tome_r": (2, 8)})
    labels = [run_label(m, q, ("k", "tome_r")) for m, q in runs]
    assert labels == ["nav-only", "random-k[k=1]", "random-k[k=2]", "kext+tome[k=1,tome_r=2]",
                      "kext+tome[k=1,tome_r=8]", "kext+tome[k=2,tome_r=2]", "kext+tome[k=2,tome_r=8]"]


pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def evaluator(tiny_world, tiny_checkpoint):
    from avln.evaluation import EvalConfig, Evaluator

    return Evaluator(EvalConfig(str(tiny_world), split="val_unseen", limit=3, checkpoint=str(tiny_checkpoint)),
                     progress=False)


def _same_run(a, b):
    (sa, la), (sb, lb) = a, b
    assert [l.trajectory for l in la] == [l.trajectory for l in lb]
    assert [l.view_status for l in la] == [l.view_status for l in lb]
    assert [l.macs_paper for l in la] == [l.macs_paper for l in lb] and sa["SR"] == sb["SR"]


def test_peers_are_exact_kext_settings_in_the_harness(evaluator):
    from avln.evaluation import MethodParams

    p = MethodParams(k=2)
    _same_run(evaluator.evaluate("nav-only", p, online=False), evaluator.evaluate("kext", dataclasses.replace(p, k=0), online=False))
    _same_run(evaluator.evaluate("random-k", p, online=False),
              evaluator.evaluate("kext", dataclasses.replace(p, kext_mode="random"), online=False))
    _same_run(evaluator.evaluate("random-k+thresholds", p, online=False),
              evaluator.evaluate("kext+thresholds", dataclasses.replace(p, kext_mode="random"), online=False))
    s, _ = evaluator.evaluate("nav-only", p, online=False)
    assert s["views_per_step"]["masked"] > 0 and s["views_per_step"]["exited"] == 0


def test_tome_methods_run_online_and_price_merged_compute(evaluator):
    from avln.evaluation import MethodParams

    p = MethodParams(k=2, tome_r=2)
    _, obs = evaluator.observer("kext+tome", p, online=False)
    assert obs.bank is None and obs.encoder.cost.merging and obs.b16.schedule[:2] == (197, 197 - scaled_tome_r(2, 5, 197))
    _, obs0 = evaluator.observer("kext+tome", dataclasses.replace(p, tome_r=0), online=False)
    assert obs0.bank is evaluator.bank  # r = 0 merges nothing: the bank replays it
    merged, _ = evaluator.evaluate("kext+tome", p, online=False)
    plain, _ = evaluator.evaluate("kext", p, online=False)
    assert merged["GMACs"] < plain["GMACs"] and merged["GMACs_vit_b16_equiv"] < plain["GMACs_vit_b16_equiv"]
    _same_run(evaluator.evaluate("kext+tome", dataclasses.replace(p, tome_r=0), online=False),
              evaluator.evaluate("kext", p, online=False))


def test_eval_cli_peers_and_tome_sweep(evaluator, tmp_path):
    from avln.cli import main

    out = tmp_path / "r.json"
    rc = main(["eval", "--world", evaluator.cfg.world_dir, "--methods", "base,nav-only,random-k,kext+tome",
               "--tome-r", "1,2", "--limit", "2", "--checkpoint", evaluator.cfg.checkpoint, "--json", str(out)])
    assert rc == 0
    rows = json.loads(out.read_text())["results"]
    assert [r["label"] for r in rows] == ["base", "nav-only", "random-k", "kext+tome[tome_r=1]", "kext+tome[tome_r=2]"]
    assert rows[1]["config"] == "kext" and rows[3]["params"]["tome_r"] == 1
    assert main(["eval", "--world", evaluator.cfg.world_dir, "--methods", "nav-only+thresholds",
                 "--checkpoint", evaluator.cfg.checkpoint]) == 2
