"""avln.paired against slow, obvious references: hand-rolled bootstrap loops, direct binomial sums and
textbook McNemar values."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from avln import paired
from avln.paired import compare_methods, mcnemar, paired_difference, paired_se, unpaired_se

N_BOOT = 2000


def _percentile(sorted_values: list[float], q: float) -> float:
    """Linear-interpolation quantile written out by hand (numpy's default method)."""
    pos = (len(sorted_values) - 1) * q
    lo = math.floor(pos)
    hi = min(lo + 1, len(sorted_values) - 1)
    return sorted_values[lo] + (pos - lo) * (sorted_values[hi] - sorted_values[lo])


def _reference_bootstrap(a: list[float], b: list[float], n_boot: int, seed: int, confidence: float):
    """One replicate at a time: resample episode indices, apply them to both methods, difference the means."""
    n = len(a)
    draws = np.random.default_rng(seed).integers(0, n, size=(n_boot, n))
    reps = []
    for row in draws:
        mean_a = sum(a[i] for i in row) / n
        mean_b = sum(b[i] for i in row) / n
        reps.append(mean_b - mean_a)
    reps.sort()
    tail = (1 - confidence) / 2
    return _percentile(reps, tail), _percentile(reps, 1 - tail)


def _binom_two_sided(k: int, m: int) -> float:
    """Exact two-sided p at 1/2: sum of every outcome's probability no larger than the observed one's."""
    probs = [math.comb(m, j) * 0.5**m for j in range(m + 1)]
    return min(1.0, sum(p for p in probs if p <= probs[k] * (1 + 1e-12)))


def test_module_imports_no_other_avln_module():
    tree = ast.parse(Path(paired.__file__).read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            assert node.level == 0 and not (node.module or "").startswith("avln")
        elif isinstance(node, ast.Import):
            assert not any(alias.name.startswith("avln") for alias in node.names)


@pytest.mark.parametrize("n, seed, confidence", [(7, 0, 0.95), (13, 3, 0.9), (25, 11, 0.8)])
def test_bootstrap_matches_hand_rolled_loop(n, seed, confidence):
    rng = np.random.default_rng(100 + n)
    a = rng.random(n).round(3).tolist()
    b = (np.asarray(a) + rng.normal(0.1, 0.2, n)).round(3).tolist()
    res = paired_difference(a, b, n_boot=N_BOOT, seed=seed, confidence=confidence)
    low, high = _reference_bootstrap(a, b, N_BOOT, seed, confidence)
    assert res["ci_low"] == pytest.approx(low, abs=1e-12)
    assert res["ci_high"] == pytest.approx(high, abs=1e-12)
    d = [y - x for x, y in zip(a, b)]
    mean_d = sum(d) / n
    assert res["diff"] == pytest.approx(mean_d, abs=1e-12)
    assert res["mean_a"] == pytest.approx(sum(a) / n) and res["mean_b"] == pytest.approx(sum(b) / n)
    sd = math.sqrt(sum((x - mean_d) ** 2 for x in d) / (n - 1))
    assert res["se"] == pytest.approx(sd / math.sqrt(n), rel=1e-12)
    assert res["n"] == n and res["n_boot"] == N_BOOT and res["confidence"] == confidence


def test_bootstrap_independent_of_block_size(monkeypatch):
    a = np.random.default_rng(1).random(31)
    b = a + np.random.default_rng(2).normal(0, 0.3, 31)
    whole = paired_difference(a, b, n_boot=N_BOOT, seed=5)
    monkeypatch.setattr(paired, "_BLOCK_ELEMENTS", 31 * 7)  # seven replicates per block, last one partial
    blocked = paired_difference(a, b, n_boot=N_BOOT, seed=5)
    assert blocked == whole


def test_bootstrap_is_seeded():
    a = np.random.default_rng(4).random(50)
    b = a + 0.05
    assert paired_difference(a, b, n_boot=N_BOOT, seed=9) == paired_difference(a, b, n_boot=N_BOOT, seed=9)
    a_rand = np.random.default_rng(5).random(50)
    b_rand = np.random.default_rng(6).random(50)
    r1 = paired_difference(a_rand, b_rand, n_boot=N_BOOT, seed=1)
    r2 = paired_difference(a_rand, b_rand, n_boot=N_BOOT, seed=2)
    assert (r1["ci_low"], r1["ci_high"]) != (r2["ci_low"], r2["ci_high"])
    assert r1["diff"] == r2["diff"]


def test_identical_methods_give_zero():
    a = np.random.default_rng(7).integers(0, 2, 40).astype(float)
    res = paired_difference(a, a.copy(), n_boot=N_BOOT)
    assert (res["diff"], res["ci_low"], res["ci_high"], res["se"]) == (0.0, 0.0, 0.0, 0.0)
    mc = mcnemar(a, a.copy())
    assert mc["discordant"] == 0 and mc["p_exact"] == 1.0 and mc["p_chi2"] == 1.0


def test_clearly_different_pair_excludes_zero():
    rng = np.random.default_rng(8)
    a = rng.random(200)
    b = a + 0.2 + rng.normal(0, 0.1, 200)
    res = paired_difference(a, b, n_boot=N_BOOT)
    assert 0.0 < res["ci_low"] < res["diff"] < res["ci_high"]
    assert res["ci_low"] > 0.15 and res["ci_high"] < 0.25


def test_pairing_narrows_interval_versus_independent_resampling():
    """A shared per-episode difficulty cancels in the paired interval; resampling the methods independently
    (the slow, wrong way) gives a much wider one."""
    rng = np.random.default_rng(9)
    difficulty = rng.random(100)
    a, b = difficulty, difficulty + 0.02 + rng.normal(0, 0.01, 100)
    res = paired_difference(a, b, n_boot=N_BOOT)
    g = np.random.default_rng(0)
    indep = [b[g.integers(0, 100, 100)].mean() - a[g.integers(0, 100, 100)].mean() for _ in range(N_BOOT)]
    lo, hi = np.quantile(indep, [0.025, 0.975])
    assert res["ci_high"] - res["ci_low"] < 0.2 * (hi - lo)
    assert res["ci_low"] > 0.0 > lo


def test_paired_difference_refuses_bad_input():
    with pytest.raises(ValueError, match="same episodes"):
        paired_difference([1, 0, 1], [1, 0])
    with pytest.raises(ValueError, match="empty"):
        paired_difference([], [])
    with pytest.raises(ValueError, match="one-dimensional"):
        paired_difference([[1, 0]], [[1, 0]])
    with pytest.raises(ValueError, match="non-finite"):
        paired_difference([1.0, float("nan")], [1.0, 0.0])
    with pytest.raises(ValueError, match="n_boot"):
        paired_difference([1, 0], [1, 0], n_boot=0)
    with pytest.raises(ValueError, match="confidence"):
        paired_difference([1, 0], [1, 0], confidence=1.0)


def test_single_episode():
    res = paired_difference([0.0], [1.0], n_boot=50)
    assert res["diff"] == res["ci_low"] == res["ci_high"] == 1.0 and math.isnan(res["se"])


def _table(both: int, a_only: int, b_only: int, neither: int) -> tuple[list[int], list[int]]:
    """Outcome vectors realising a 2x2 table, shuffled so the order is not block-structured."""
    sa = [1] * both + [1] * a_only + [0] * b_only + [0] * neither
    sb = [1] * both + [0] * a_only + [1] * b_only + [0] * neither
    order = np.random.default_rng(both + 7 * a_only + 13 * b_only).permutation(len(sa))
    return [sa[i] for i in order], [sb[i] for i in order]


@pytest.mark.parametrize("both, a_only, b_only, neither",
                         [(5, 0, 10, 5), (20, 3, 9, 8), (0, 1, 1, 0), (10, 7, 2, 30), (3, 0, 1, 2),
                          (50, 12, 25, 13), (4, 6, 6, 4), (0, 40, 21, 0)])
def test_mcnemar_exact_against_binomial_sum(both, a_only, b_only, neither):
    sa, sb = _table(both, a_only, b_only, neither)
    res = mcnemar(sa, sb)
    assert (res["both"], res["a_only"], res["b_only"], res["neither"]) == (both, a_only, b_only, neither)
    m = a_only + b_only
    assert res["discordant"] == m and res["n"] == both + a_only + b_only + neither
    assert res["p_exact"] == pytest.approx(_binom_two_sided(b_only, m), rel=1e-9)
    # Symmetric at 1/2: the two-sided p is twice the smaller tail, capped at 1.
    k = min(a_only, b_only)
    assert res["p_exact"] == pytest.approx(min(1.0, 2 * sum(math.comb(m, j) for j in range(k + 1)) / 2**m))
    # Swapping the methods changes nothing but which side is which.
    swapped = mcnemar(sb, sa)
    assert (swapped["a_only"], swapped["b_only"]) == (b_only, a_only)
    assert swapped["p_exact"] == pytest.approx(res["p_exact"]) and swapped["p_chi2"] == pytest.approx(res["p_chi2"])


def test_mcnemar_textbook_values():
    sa, sb = _table(5, 0, 10, 5)
    assert mcnemar(sa, sb)["p_exact"] == pytest.approx(2 * 0.5**10)
    # 1 vs 9 discordant: 2 * (C(10, 0) + C(10, 1)) / 2**10 = 22 / 1024.
    sa, sb = _table(0, 1, 9, 0)
    assert mcnemar(sa, sb)["p_exact"] == pytest.approx(22 / 1024)
    # Equal discordant counts: p = 1 both ways.
    sa, sb = _table(2, 6, 6, 2)
    res = mcnemar(sa, sb)
    assert res["p_exact"] == pytest.approx(1.0) and res["chi2"] == 0.0 and res["p_chi2"] == 1.0


def test_mcnemar_chi2_with_continuity_correction():
    # 10 vs 25 discordant: (|10 - 25| - 1)^2 / 35 = 5.6; chi-square(1) survival = erfc(sqrt(x / 2)).
    sa, sb = _table(30, 10, 25, 35)
    res = mcnemar(sa, sb)
    assert res["chi2"] == pytest.approx(14**2 / 35)
    assert res["p_chi2"] == pytest.approx(math.erfc(math.sqrt(res["chi2"] / 2)), rel=1e-9)
    assert res["p_chi2"] == pytest.approx(0.01796, abs=5e-5)


def test_mcnemar_accepts_bools_and_refuses_bad_input():
    res = mcnemar([True, False, True], np.array([1.0, 1.0, 1.0]))
    assert (res["a_only"], res["b_only"], res["both"]) == (0, 1, 2)
    with pytest.raises(ValueError, match="0/1"):
        mcnemar([0.5, 1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="same episodes"):
        mcnemar([1, 0], [1, 0, 1])


def _records(ids, sr, spl):
    return [{"episode_id": i, "SR": s, "SPL": p} for i, s, p in zip(ids, sr, spl)]


def test_compare_methods_matches_by_episode_id_and_scales():
    rng = np.random.default_rng(10)
    n = 120
    ids = [f"{k}_0" for k in range(n)]
    base_sr = (rng.random(n) < 0.5).astype(float)
    better_sr = np.maximum(base_sr, (rng.random(n) < 0.4).astype(float))  # only ever gains successes
    base_spl, better_spl = base_sr * 0.8, better_sr * 0.8
    same = _records(ids, base_sr, base_spl)
    perm = rng.permutation(n)  # the method lists its episodes in another order
    better = [_records(ids, better_sr, better_spl)[i] for i in perm]
    out = compare_methods({"base": _records(ids, base_sr, base_spl), "same": same, "better": better},
                          n_boot=N_BOOT, seed=3)
    assert set(out) == {"same", "better"}

    for metric in ("SR", "SPL"):
        s = out["same"][metric]
        assert (s["diff"], s["ci_low"], s["ci_high"], s["resolved"]) == (0.0, 0.0, 0.0, False)
    assert out["same"]["SR"]["mcnemar"]["p_exact"] == 1.0 and "mcnemar" not in out["same"]["SPL"]

    sr = out["better"]["SR"]
    assert sr["scale"] == 100.0 and sr["diff"] == pytest.approx(100 * (better_sr - base_sr).mean())
    assert sr["resolved"] and sr["ci_low"] > 0
    mc = sr["mcnemar"]
    assert mc["a_only"] == 0 and mc["b_only"] == int((better_sr > base_sr).sum())
    assert mc["p_exact"] == pytest.approx(2 * 0.5 ** mc["b_only"])
    # Matching by id: identical to the direct call on aligned arrays in sorted-id order.
    order = sorted(range(n), key=lambda i: ids[i])
    direct = paired_difference(100 * base_spl[order], 100 * better_spl[order], n_boot=N_BOOT, seed=3)
    assert {k: out["better"]["SPL"][k] for k in direct} == direct


def test_compare_methods_custom_scale_and_metric():
    ids = ["a", "b", "c", "d"]
    base = [{"episode_id": i, "SR": 0.0, "NE": ne} for i, ne in zip(ids, [4.0, 5.0, 6.0, 7.0])]
    meth = [{"episode_id": i, "SR": 0.0, "NE": ne} for i, ne in zip(ids, [3.0, 4.0, 5.0, 6.0])]
    out = compare_methods({"base": base, "m": meth}, metrics=("NE",), scale={}, n_boot=200)
    ne = out["m"]["NE"]
    assert ne["scale"] == 1.0 and ne["diff"] == pytest.approx(-1.0) and ne["resolved"]
    assert ne["ci_high"] == pytest.approx(-1.0) and "mcnemar" not in ne


def test_compare_methods_refuses_mismatch():
    base = _records(["a", "b", "c"], [1, 0, 1], [0.5, 0, 0.9])
    with pytest.raises(ValueError, match="different episodes"):
        compare_methods({"base": base, "m": _records(["a", "b", "x"], [1, 0, 1], [1, 0, 1])}, n_boot=10)
    with pytest.raises(ValueError, match="different episodes"):
        compare_methods({"base": base, "m": _records(["a", "b"], [1, 0], [1, 0])}, n_boot=10)
    with pytest.raises(ValueError, match="more than once"):
        compare_methods({"base": base, "m": _records(["a", "a", "b", "c"], [1] * 4, [1] * 4)}, n_boot=10)
    with pytest.raises(ValueError, match="baseline"):
        compare_methods({"m": base}, n_boot=10)
    with pytest.raises(ValueError, match="no 'SPL'"):
        compare_methods({"base": base, "m": [{"episode_id": i, "SR": 1} for i in "abc"]}, n_boot=10)
    with pytest.raises(ValueError, match="0/1"):
        compare_methods({"base": base, "m": _records(["a", "b", "c"], [0.5, 0, 1], [0, 0, 0])}, n_boot=10)


def test_se_helpers():
    assert unpaired_se(0.5, 1000) == pytest.approx(math.sqrt(2 * 0.25 / 1000))
    assert unpaired_se(0.0, 10) == 0.0
    assert paired_se(0.2, 1000) == pytest.approx(math.sqrt(0.2 / 1000))
    assert paired_se(0.2, 1000, difference=0.1) == pytest.approx(math.sqrt((0.2 - 0.01) / 1000))
    # Mostly-agreeing methods: pairing resolves far smaller differences than two independent samples.
    assert paired_se(0.1, 1000) < 0.5 * unpaired_se(0.5, 1000)
    with pytest.raises(ValueError):
        unpaired_se(1.5, 10)
    with pytest.raises(ValueError):
        paired_se(0.1, 10, difference=0.2)
    with pytest.raises(ValueError):
        paired_se(0.1, 0)


def test_paired_se_matches_simulation():
    """The formula against the empirical spread of the mean difference over many simulated splits."""
    rng = np.random.default_rng(12)
    n, p10, p01 = 400, 0.12, 0.06
    u = rng.random((3000, n))
    d = (u < p10).astype(float) - ((u >= p10) & (u < p10 + p01)).astype(float)
    empirical = d.mean(axis=1).std()
    assert empirical == pytest.approx(paired_se(p10 + p01, n, difference=p10 - p01), rel=0.05)
