"""The encoder benchmark runs end to end and reports what it measured: compute against a hand count of the
ViT's MACs and the views k-extension keeps, wall-clock ratios against a controlled clock (real timings
themselves are not tested), navigable-view sets from the real R2R graphs when they are given."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from avln.bench import BenchConfig, run_bench, sample_navigable_sets
from avln.cli import main
from avln.encoder import AdaptivePanoramaEncoder
from avln.mechanisms.kext import kext_keep

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

#: ViT-Ti/16 as ``vit-tiny`` builds it: 112 px views, width 192, MLP 768, 12 blocks
IMG, PATCH, WIDTH, MLP, DEPTH = 112, 16, 192, 768, 12


def vit_tiny_view_macs() -> int:
    """One full view in the paper's (thop) convention, counted by hand: the patch convolution, per block
    the qkv, projection and two MLP linears plus 2 MACs per element for each of its two LayerNorms, and
    the final LayerNorm over all tokens (no attention products, no classifier head)."""
    patches = (IMG // PATCH) ** 2
    tokens = patches + 1  # + CLS
    patch_embed = patches * WIDTH * 3 * PATCH * PATCH
    linears = tokens * (WIDTH * 3 * WIDTH + WIDTH * WIDTH + WIDTH * MLP + MLP * WIDTH)
    norms = 2 * (2 * tokens * WIDTH)
    return patch_embed + DEPTH * (linears + norms) + 2 * tokens * WIDTH


def test_bench_compute_matches_a_hand_count(monkeypatch):
    """GMACs per panorama: 36 full views for base, the views k-extension keeps for kext; wall ratios: with
    a clock that charges 10 ms per encoded view (and 1000 s per untimed warm-up pass, which must not count),
    the speedup is exactly the view ratio."""
    real_encode = AdaptivePanoramaEncoder.encode
    calls = []

    def clocked(self, images, navigable, bank=None):
        res = real_encode(self, images, navigable, bank)
        calls.append(1)
        warmup = len(calls) <= 2 * 3  # the first pass: 2 panoramas x 3 methods
        return dataclasses.replace(res, seconds=1000.0 if warmup else 0.01 * int((res.layers > 0).sum()))

    monkeypatch.setattr(AdaptivePanoramaEncoder, "encode", clocked)
    res = run_bench(BenchConfig(model="vit-tiny", k=1, panoramas=2, warmup=1, repeats=1, bf16=False, seed=1),
                    progress=False)
    assert len(calls) == 2 * 2 * 3
    by_name = {m.name: m for m in res.methods}
    base, kext = by_name["base"], by_name["kext(k=1)"]
    navsets = sample_navigable_sets(2, 1, None, "val_unseen")
    kept = float(np.mean([kext_keep(n, 1).sum() for n in navsets]))
    assert 2 <= kept < 36  # k-extension masks views here
    view = vit_tiny_view_macs()
    assert base.gmacs_per_panorama == pytest.approx(36 * view / 1e9, rel=1e-12)
    assert base.views_encoded_per_panorama == 36 and base.macs_reduction == 1.0
    assert kext.views_encoded_per_panorama == kept
    assert kext.gmacs_per_panorama == pytest.approx(kept * view / 1e9, rel=1e-12)
    assert kext.macs_reduction == pytest.approx(36 / kept, rel=1e-12)
    assert kext.macs_reduction > 1.5
    assert base.seconds_per_panorama == pytest.approx(0.36) and kext.seconds_per_panorama == pytest.approx(0.01 * kept)
    assert kext.wall_speedup == pytest.approx(36 / kept) and kext.speedup_over_reduction == pytest.approx(1.0)


def _real_navigable_sets(sets: list[list[int]]) -> bool:
    """Is every set the navigable views of some viewpoint on an R2R val_unseen path (not the fallback)?"""
    from avln.graph import load_graph

    items = json.loads((DATA / "r2r" / "R2R_val_unseen.json").read_text())
    real = set()
    for scan in sorted({it["scan"] for it in items}):
        g = load_graph(DATA / "connectivity", scan)
        for it in items:
            if it["scan"] == scan:
                real.update(tuple(g.navigable_views(vp)) for vp in it["path"])
    return all(tuple(s) in real for s in sets)


@pytest.mark.skipif(not (DATA / "r2r").is_dir(), reason="shared R2R data absent")
def test_bench_cli_json_with_real_navigable_sets(capsys):
    assert main(["bench", "encoder", "--model", "vit-tiny", "--k", "2", "--panoramas", "2", "--warmup", "0",
                 "--no-bf16", "--data-dir", str(DATA), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["macs_reduction"]) == {"base", "kext(k=2)", "kext(k=2)+thresholds"}
    real = sample_navigable_sets(2, 0, str(DATA), "val_unseen")
    fallback = sample_navigable_sets(2, 0, None, "val_unseen")
    assert _real_navigable_sets(real) and not _real_navigable_sets(fallback)
    assert np.mean([len(s) for s in real]) != np.mean([len(s) for s in fallback])  # the check below can tell
    assert out["navigable_views_mean"] == pytest.approx(np.mean([len(s) for s in real]))
    kept = np.mean([kext_keep(s, 2).sum() for s in real])
    assert out["macs_reduction"]["kext(k=2)"] == pytest.approx(36 / kept)
    assert out["macs_reduction"]["kext(k=2)"] > 1.0


def test_bench_tome_variants_price_the_shrinking_token_count():
    """``tome_r``: each r adds tome(r) (all 36 views, merged) and kext(k)+tome(r); their GMACs follow the
    token schedule by hand (50 tokens, 4 merged per block until 3 are left: attention on a block's input
    tokens, MLP on its merged ones, the A x B key similarity of each merge, the final norm on what is left)."""
    res = run_bench(BenchConfig(model="vit-tiny", k=1, panoramas=1, warmup=0, repeats=1, bf16=False, seed=1,
                                tome_r=(4,)), progress=False)
    by_name = {m.name: m for m in res.methods}
    assert set(by_name) == {"base", "kext(k=1)", "kext(k=1)+thresholds", "tome(r=4)", "kext(k=1)+tome(r=4)"}
    schedule = [50 - 4 * i for i in range(12)] + [3]
    assert schedule[-2] == 6
    patches = (IMG // PATCH) ** 2
    view = patches * WIDTH * 3 * PATCH * PATCH + 2 * schedule[-1] * WIDTH
    for t, after in zip(schedule, schedule[1:]):
        a, b = (t - 1 + 1) // 2, (t - 1) // 2
        view += t * 4 * WIDTH * WIDTH + after * 2 * WIDTH * MLP + 2 * (t + after) * WIDTH + a * b * (WIDTH // 3)
    tome, both = by_name["tome(r=4)"], by_name["kext(k=1)+tome(r=4)"]
    assert tome.views_encoded_per_panorama == 36
    assert tome.gmacs_per_panorama == pytest.approx(36 * view / 1e9, rel=1e-12)
    assert both.gmacs_per_panorama == pytest.approx(both.views_encoded_per_panorama * view / 1e9, rel=1e-12)
    assert by_name["base"].gmacs_per_panorama == pytest.approx(36 * vit_tiny_view_macs() / 1e9, rel=1e-12)
    assert 1.8 < tome.macs_reduction < 2.0


def test_bf16_runs_only_where_the_cpu_has_it(monkeypatch):
    """bf16 autocast is emulated (and measured 6x slower) without AMX-BF16 / AVX512-BF16: by default the bench
    runs it only where the CPU has the hardware, and reports what it found and why."""
    import avln.backends as backends
    from avln.bench import BenchConfig, run_bench

    real = backends.cpu_features
    for hardware in (False, True):
        monkeypatch.setattr(backends, "cpu_features", lambda hw=hardware: {**real(), "bf16_hardware": hw})
        res = run_bench(BenchConfig(model="vit-tiny", k=1, panoramas=1, warmup=0, repeats=1, seed=1), progress=False)
        assert {m.autocast for m in res.methods} == ({"fp32", "bf16"} if hardware else {"fp32"})
        assert res.config["bf16_run"] is hardware and res.config["cpu"]["bf16_hardware"] is hardware
        assert ("auto: no bf16 hardware" in res.config["bf16_reason"]) is not hardware
        assert "bf16 variants" in res.table()
    forced = run_bench(BenchConfig(model="vit-tiny", k=1, panoramas=1, warmup=0, repeats=1, seed=1, bf16=False),
                       progress=False)
    assert {m.autocast for m in forced.methods} == {"fp32"} and forced.config["bf16_reason"] == "asked"
