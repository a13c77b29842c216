"""Subgoal module: occupancy binning, U-Net symmetry, Sinkhorn loss, NMS and the view mapping."""

import math

import numpy as np
import pytest
import torch

from avln.continuous.occupancy import DEFAULT_GRID, RadialGrid, beam_headings, occupancy_grid
from avln.continuous.sgm import SGMConfig, SubgoalUNet, load_sgm, save_sgm, sector_features
from avln.continuous.subgoals import NMSConfig, Subgoal, match_at, nms, subgoal_views
from avln.geometry import view_index

G = DEFAULT_GRID
OCC, FREE, UNK, RNG = range(4)


def wall_scan(distance: float, lo_deg: float, hi_deg: float, n: int = 1440) -> tuple[np.ndarray, np.ndarray]:
    """Beams between lo and hi degrees (clockwise from forward) hit at ``distance``; the rest miss."""
    h = beam_headings(n)
    rel = (np.degrees(h) + 180.0) % 360.0 - 180.0
    r = np.full(n, np.inf)
    r[(rel >= lo_deg) & (rel < hi_deg)] = distance
    return r, h


def test_grid_geometry():
    assert (G.range_bins, G.heading_bins, G.max_range) == (24, 48, pytest.approx(4.8))
    assert math.degrees(G.heading_res) == pytest.approx(7.5)
    # straight ahead is the centre of the heading axis, behind is at both edges
    assert G.heading_bin(0.0) == 24 and G.heading_bin(-1e-6) == 23
    assert G.heading_bin(math.pi - 1e-6) == 47 and G.heading_bin(-math.pi) == 0
    assert G.heading_bin(math.radians(90)) == 36  # right
    assert G.heading_bin(math.radians(-90)) == 12  # left


def test_wall_lands_in_expected_cells():
    # a wall 1.1 m away spanning 30..45 degrees to the right: sectors 28 and 29, ring 5
    r, h = wall_scan(1.1, 30.0, 45.0)
    g = occupancy_grid(r, h)
    assert g.shape == (4, 24, 48) and g.dtype == np.float32
    occ = np.argwhere(g[OCC] > 0)
    assert {tuple(x) for x in occ} == {(5, 28), (5, 29)}
    for s in (28, 29):
        assert g[FREE, :5, s].all()  # free before the hit
        assert g[UNK, 6:, s].all() and not g[FREE, 6:, s].any()  # unknown behind
    # sectors with no return are free all the way out
    assert g[FREE, :, 0].all() and g[FREE, :, 24].all() and not g[UNK, :, 24].any()
    # one-hot over the three state channels, range channel in (0, 1] increasing outwards
    assert np.allclose(g[:3].sum(0), 1.0)
    assert np.allclose(g[RNG, :, 7], (np.arange(24) + 0.5) / 24)


def test_partial_sector_and_close_hit():
    # within one sector, one beam hits at 0.3 m and the others at 2.05 m: occupied at rings 1 and 10,
    # free in between (other beams pass), unknown only beyond the farthest hit
    h = beam_headings(1440)
    r = np.full(1440, np.inf)
    sector = G.heading_bin(h)
    idx = np.flatnonzero(sector == 30)
    r[idx] = 2.05
    r[idx[0]] = 0.3
    g = occupancy_grid(r, h)
    assert g[OCC, 1, 30] == 1 and g[OCC, 10, 30] == 1
    assert g[FREE, 2:10, 30].all() and g[FREE, 0, 30] == 1
    assert g[UNK, 11:, 30].all()


def test_ranges_beyond_max_count_as_misses():
    h = beam_headings(1440)
    g = occupancy_grid(np.full(1440, 4.8), h)
    assert not g[OCC].any() and g[FREE].all()
    g = occupancy_grid(np.full(1440, 3.0), h, max_range=2.0)  # sensor limit below the grid's
    assert not g[OCC].any()
    with pytest.raises(ValueError):
        occupancy_grid(np.ones(10), np.zeros(9))


def test_unet_shape_and_circular_equivariance():
    torch.manual_seed(0)
    m = SubgoalUNet().eval()
    x = torch.rand(2, 4, 24, 48)
    y = m(x)
    assert y.shape == (2, 24, 48)
    for shift in (16, 32, -16):
        assert torch.allclose(m(x.roll(shift, dims=-1)), y.roll(shift, dims=-1), atol=1e-5)
    # ... but it is not invariant: the output really depends on where things are
    assert not torch.allclose(m(x.roll(16, dims=-1)), y, atol=1e-3)
    p = SubgoalUNet.distribution(y)
    assert p.shape == (2, 1152) and torch.allclose(p.sum(1), torch.ones(2))
    with pytest.raises(ValueError):
        m(torch.rand(1, 4, 12, 48))


def test_unet_checkpoint_roundtrip(tmp_path):
    m = SubgoalUNet(SGMConfig(widths=(4, 4, 4, 4, 4))).eval()
    save_sgm(m, tmp_path / "s.pt", {"val_loss": 1.0})
    m2 = load_sgm(tmp_path / "s.pt")
    x = torch.rand(1, 4, 24, 48)
    assert torch.equal(m(x), m2(x)) and m2.extra == {"val_loss": 1.0}


def test_image_branch():
    torch.manual_seed(0)
    m = SubgoalUNet(SGMConfig(image_dim=5)).eval()
    feats = torch.randn(36, 5)
    sec = sector_features(feats, agent_heading=0.0)
    assert sec.shape == (5, 48)
    # the sector straight ahead (bin 24, centre +3.75 deg) takes horizon view 12 (heading 0)
    assert torch.equal(sec[:, 24], feats[view_index(1, 0)])
    assert torch.equal(sec[:, 36], feats[view_index(1, 3)])  # ~90 deg right
    y = m(torch.rand(1, 4, 24, 48), sec[None])
    assert y.shape == (1, 24, 48)
    with pytest.raises(ValueError):
        m(torch.rand(1, 4, 24, 48))


try:  # the Sinkhorn loss needs geomloss (optional extra 'sgm'); only the tests that use it skip without it
    import geomloss  # noqa: F401

    HAVE_GEOMLOSS = True
except ImportError:
    HAVE_GEOMLOSS = False
needs_geomloss = pytest.mark.skipif(not HAVE_GEOMLOSS, reason="geomloss not installed (pip install 'avln[sgm]')")


def _one_hot(cells_list, eps=1e-12):
    q = torch.full((len(cells_list), G.num_cells), eps)
    for i, c in enumerate(cells_list):
        q[i, list(c)] = 1.0 / len(c)
    return q / q.sum(1, keepdim=True)


@needs_geomloss
def test_sinkhorn_zero_at_target_and_positive_elsewhere():
    from avln.continuous.loss import SinkhornConfig, SinkhornDivergence

    targets = [[5 * 48 + 24], [10 * 48 + 3, 2 * 48 + 40, 20 * 48 + 12]]
    for cfg in (SinkhornConfig(), SinkhornConfig(self_support=64)):
        loss = SinkhornDivergence(cfg)
        assert loss(_one_hot(targets), targets).abs().max() < 1e-4
        uniform = torch.full((2, G.num_cells), 1.0 / G.num_cells)
        assert (loss(uniform, targets) > 0.3).all()
    # moving the mass 1 m away costs about 1 m (p=1 cost in metres)
    far = [[10 * 48 + 24]]  # 1 m farther out along the same heading
    assert SinkhornDivergence()(_one_hot(far), [[5 * 48 + 24]]).item() == pytest.approx(1.0, abs=0.1)


@needs_geomloss
def test_sinkhorn_matches_geomloss_debiased_and_pads_exactly():
    from geomloss import SamplesLoss

    from avln.continuous.loss import SinkhornConfig, SinkhornDivergence, pad_targets

    torch.manual_seed(0)
    p = torch.softmax(torch.randn(3, G.num_cells), 1)
    targets = [[1, 2, 3, 4], [700], [50, 900]]
    ours = SinkhornDivergence(SinkhornConfig())(p, targets)
    y, w = pad_targets(targets)
    assert torch.allclose(w.sum(1), torch.ones(3))
    x = torch.from_numpy(G.cell_xy().astype(np.float32)).expand(3, -1, -1).contiguous()
    ref = SamplesLoss("sinkhorn", p=1, blur=0.1, scaling=0.6, debias=True, diameter=9.6)(p, x, w, y)
    assert torch.allclose(ours, ref, atol=1e-4)
    # padding a row does not change its loss
    alone = SinkhornDivergence()(p[1:2], [[700]])
    assert alone.item() == pytest.approx(ours[1].item(), abs=1e-4)


@needs_geomloss
def test_sinkhorn_loss_decreases_when_optimised():
    from avln.continuous.loss import SinkhornConfig, SinkhornDivergence

    torch.manual_seed(0)
    targets = [[6 * 48 + 20, 15 * 48 + 40]]
    loss = SinkhornDivergence(SinkhornConfig(self_support=128))
    logits = torch.zeros(1, G.num_cells, requires_grad=True)
    opt = torch.optim.Adam([logits], lr=0.5)
    values = []
    for _ in range(30):
        opt.zero_grad()
        l = loss(torch.softmax(logits, 1), targets).sum()
        l.backward()
        opt.step()
        values.append(l.item())
    assert values[-1] < 0.25 * values[0]
    assert all(b <= a + 0.05 for a, b in zip(values, values[1:]))
    # the learned mass sits on the target cells
    p = torch.softmax(logits.detach(), 1)[0]
    assert p[targets[0]].sum() > 0.5


def test_nms_keeps_at_most_five_and_suppresses_neighbours():
    p = np.full(G.num_cells, 1e-6)
    peaks = [(5, 24), (5, 25), (10, 0), (10, 47), (3, 12), (20, 36), (15, 6), (8, 30), (12, 40)]
    for i, (ring, sec) in enumerate(peaks):
        p[ring * 48 + sec] = 1.0 - 0.05 * i
    p /= p.sum()
    out = nms(p, NMSConfig(max_subgoals=5, radius=1.0, min_mass=0.0))
    assert len(out) == 5
    cells = [s.cell for s in out]
    assert cells[0] == 5 * 48 + 24  # strongest first
    assert 5 * 48 + 25 not in cells  # neighbour of the first, suppressed
    assert not ({10 * 48 + 0, 10 * 48 + 47} <= set(cells))  # neighbours across the heading seam
    xy = G.cell_xy()[cells]
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    assert (d[~np.eye(5, dtype=bool)] > 1.0).all()
    assert [s.cell for s in out][:3] == [5 * 48 + 24, 10 * 48 + 0, 3 * 48 + 12]  # by probability
    # min_mass cuts weak peaks
    assert len(nms(p, NMSConfig(min_mass=0.3))) < 5
    assert nms(np.full(G.num_cells, 1.0 / G.num_cells)) == []  # no peak in a flat map


def test_subgoal_to_view_mapping():
    ahead = Subgoal(2.0, 0.0, 1.0, 0)
    right = Subgoal(2.0, math.radians(95), 1.0, 0)
    behind_left = Subgoal(2.0, math.radians(-160), 1.0, 0)
    assert subgoal_views([ahead], agent_heading=0.0) == [12]
    assert subgoal_views([ahead, right], agent_heading=0.0) == [12, 15]
    # absolute heading = agent heading + relative: 200 deg + (-160) = 40 -> nearest 30 -> step 1
    assert subgoal_views([behind_left], agent_heading=math.radians(200)) == [13]
    assert subgoal_views([ahead, ahead], agent_heading=math.radians(350)) == [12]  # 350 rounds to 0
    assert subgoal_views([], 0.0) == []
    pos = right.position([1.0, 1.0], 0.0)
    assert pos[0] == pytest.approx(1.0 + 2.0 * math.sin(math.radians(95)))


def test_match_at_one_metre():
    pred = np.array([[0.0, 1.0], [3.0, 3.0]])
    true = np.array([[0.5, 1.2], [-3.0, 0.0], [0.0, 0.8]])
    tp_pred, tp_true = match_at(pred, true, 1.0)
    assert (tp_pred, tp_true) == (1, 2)
    assert match_at(np.zeros((0, 2)), true) == (0, 0)


def test_grid_custom_resolution():
    g = RadialGrid(range_bins=12, range_res=0.4, heading_bins=24)
    assert g.max_range == pytest.approx(4.8) and g.cell_xy().shape == (288, 2)


@needs_geomloss
def test_training_lowers_the_loss_on_a_fixed_toy_task():
    """Subgoals sit 1 m beyond the free gap of a ring of walls: the SGM must learn to read the scan."""
    from avln.continuous.sgm_data import SGMSamples
    from avln.continuous.train_sgm import SGMTrainConfig, evaluate_sgm, train

    rng = np.random.default_rng(0)
    h = beam_headings(1440)
    grids, cells, polar = [], [], []
    for _ in range(24):
        gap = rng.uniform(-math.pi, math.pi)
        rel = (h - gap + math.pi) % (2 * math.pi) - math.pi
        r = np.where(np.abs(rel) < 0.3, np.inf, 1.5)
        grids.append(occupancy_grid(r, h))
        pol = np.array([[2.5, (gap + math.pi) % (2 * math.pi) - math.pi]])
        polar.append(pol)
        cells.append(G.cell_of(pol[:, 0], pol[:, 1]))
    data = SGMSamples(np.stack(grids), cells, polar)
    small = SGMConfig(widths=(8, 8, 8, 8, 8))
    before = evaluate_sgm(train(data, SGMTrainConfig(epochs=0), small, progress=False), data, self_support=64)
    cfg = SGMTrainConfig(epochs=12, batch_size=8, lr=1e-2, self_support=32)
    after = evaluate_sgm(train(data, cfg, small, progress=False), data, self_support=64)
    assert after["val_loss"] < 0.6 * before["val_loss"]
    assert after["recall@1m"] > 0.5


def test_shipped_checkpoint_loads_with_its_metrics():
    from pathlib import Path

    import avln

    path = Path(avln.__file__).parent / "checkpoints" / "sgm.pt"
    if not path.is_file():
        pytest.skip("no shipped SGM checkpoint")
    assert path.stat().st_size < 1_000_000
    m = load_sgm(path)
    assert m.cfg.image_dim == 0  # scan only
    for k in ("val_loss", "precision@1m", "recall@1m"):
        assert k in m.extra
    assert m(torch.zeros(1, 4, 24, 48)).shape == (1, 24, 48)


def test_cli_wiring():
    from avln.cli import build_parser

    args = build_parser().parse_args(["train", "sgm", "--world", "w", "--epochs", "1", "--train-poses", "10"])
    assert args.epochs == 1 and args.train_poses == 10 and callable(args.func)
    from avln.continuous import evaluate

    assert evaluate._methods("base,mue,kext") == ["base", "sgm", "sgm+lsh"]  # the discrete default list
    assert evaluate._methods("sgm,random") == ["sgm", "random"]
