"""k-extension's ``random`` ablation: the cost of ``index`` k-extension, with the extra views drawn at random."""

import subprocess
import sys

import numpy as np
import pytest

from avln.geometry import NUM_VIEWS
from avln.graph import DataError
from avln.mechanisms.kext import KExtConfig, kext_keep, random_order, view_rank


def _nav_sets(n=40, seed=0):
    rng = np.random.default_rng(seed)
    out = [[13], [0], [35], [12, 23], [0, 35]]
    while len(out) < n:
        out.append(sorted(set(rng.integers(0, NUM_VIEWS, rng.integers(1, 6)).tolist())))
    return out


@pytest.mark.parametrize("k", [0, 1, 2, 4, 6, 12, 40])
def test_random_keeps_the_navigable_views_and_as_many_views_as_index(k):
    for nav in _nav_sets():
        rnd, idx = kext_keep(nav, k, "random"), kext_keep(nav, k, "index")
        assert rnd.sum() == idx.sum()
        assert rnd[nav].all()


def test_k0_is_navigable_only():
    for nav in _nav_sets():
        keep = kext_keep(nav, 0, "random", seed=5)
        assert np.flatnonzero(keep).tolist() == nav


def test_no_navigable_view_keeps_nothing():
    assert not kext_keep([], 4, "random").any()


def test_random_is_deterministic_and_seeded():
    nav = [3, 17, 30]
    a = kext_keep(nav, 4, "random", seed=0)
    assert np.array_equal(a, kext_keep(list(reversed(nav)), 4, "random", seed=0))  # the set, not its order
    assert np.array_equal(a, KExtConfig(4, "random").keep(np.array(nav)))
    seeds = {tuple(np.flatnonzero(kext_keep(nav, 4, "random", seed=s))) for s in range(6)}
    assert len(seeds) > 1  # another seed draws other views
    assert np.array_equal(KExtConfig(4, "random", seed=3).keep(nav), kext_keep(nav, 4, "random", seed=3))


def test_random_is_stable_across_processes():
    # a stable hash (SHA-256), not Python's salted hash(): a fresh interpreter draws the same views
    code = ("from avln.mechanisms.kext import kext_keep; import numpy as np; "
            "print(np.flatnonzero(kext_keep([3, 17, 30], 4, 'random', seed=7)).tolist())")
    outs = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                           env={"PYTHONHASHSEED": str(h), "PATH": ""}).stdout for h in (1, 2)}
    assert outs == {str(np.flatnonzero(kext_keep([3, 17, 30], 4, "random", seed=7)).tolist()) + "\n"}


def test_random_differs_from_index():
    differ = sum(not np.array_equal(kext_keep(nav, 4, "random"), kext_keep(nav, 4, "index")) for nav in _nav_sets())
    assert differ >= 35  # of 40 sets: a random draw of 8-20 views almost never is the index window
    # and its extra views are not concentrated next to the navigable views
    near = far = 0
    for nav in _nav_sets(200, seed=1):
        extra = kext_keep(nav, 2, "random") & ~kext_keep(nav, 0, "random")
        window = kext_keep(nav, 2, "index")
        near += int((extra & window).sum())
        far += int((extra & ~window).sum())
    assert far > near


def test_random_is_nested_in_k_and_rank_is_the_smallest_k_that_keeps_a_view():
    for nav in _nav_sets():
        order = random_order(nav)
        assert sorted(order.tolist() + nav) == list(range(NUM_VIEWS))
        prev = kext_keep(nav, 0, "random")
        for k in range(1, 10):
            cur = kext_keep(nav, k, "random")
            assert (cur >= prev).all()
            prev = cur
        rank = view_rank(nav, "random")
        assert (rank[nav] == 0).all()
        for k in range(0, 10):
            assert np.array_equal(kext_keep(nav, k, "random"), rank <= k)
        assert np.array_equal(KExtConfig(mode="random").rank(nav), rank)


def test_random_rank_counts_match_index():
    # the ablation exits (rank-dependent thresholds) as many views at each rank as index does
    for nav in _nav_sets():
        r_rand, r_idx = view_rank(nav, "random"), view_rank(nav, "index")
        for k in range(0, 12):
            assert (r_rand <= k).sum() == (r_idx <= k).sum()


def test_unknown_mode_and_negative_k_are_refused():
    with pytest.raises(DataError, match="random"):
        kext_keep([1], 2, "bogus")
    with pytest.raises(DataError):
        kext_keep([1], -1, "random")


def test_random_through_the_harness_configs():
    from avln.evaluation import MethodParams, method_config

    cfg = method_config("kext", MethodParams(k=4, kext_mode="random")).kext
    assert cfg == KExtConfig(4, "random")
    from avln.cli import build_parser

    args = build_parser().parse_args(["eval", "--methods", "kext", "--k", "4", "--kext-mode", "random"])
    assert args.kext_mode == "random"
