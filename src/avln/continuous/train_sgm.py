"""``avln train sgm``: train the scan-only subgoal module on embedded-world scans (the shipped checkpoint).

Samples poses in the train houses (validation: the held-out val_unseen houses), trains the U-Net with the
Sinkhorn divergence for a fixed number of epochs, then reports the exact validation divergence and subgoal
precision / recall at 1 m after NMS, and writes the checkpoint with those numbers inside it.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..cli_common import DEFAULT_WORLD
from .loss import SinkhornConfig, SinkhornDivergence
from .sgm import SGMConfig, SubgoalUNet, num_parameters, save_sgm
from .sgm_data import SGMSamples, make_samples
from .subgoals import NMSConfig, match_at, nms, polar_to_xy

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "checkpoints" / "sgm.pt"


@dataclass(frozen=True)
class SGMTrainConfig:
    train_poses: int = 2400
    val_poses: int = 300
    epochs: int = 8
    batch_size: int = 32
    lr: float = 3e-3
    weight_decay: float = 1e-4
    self_support: int = 128
    seed: int = 0


def image_inputs(model: SubgoalUNet, data: SGMSamples) -> torch.Tensor | None:
    """(N, image_dim, H) image-branch inputs of every sample, or None for a scan-only model."""
    if not model.cfg.image_dim:
        return None
    if data.views is None:
        raise ValueError("this SGM has an image branch: its samples need view features (make_samples(view_features=...))")
    return data.image_input(range(len(data)), model.cfg.image_rows, model.grid)


def predict(model: SubgoalUNet, data: SGMSamples | np.ndarray, batch: int = 128) -> np.ndarray:
    """Samples (or bare (N, 4, R, H) grids for a scan-only model) -> (N, cells) subgoal distributions."""
    model.eval()
    grids = data.grids if isinstance(data, SGMSamples) else data
    images = image_inputs(model, data) if isinstance(data, SGMSamples) else None
    out = []
    with torch.no_grad():
        for i in range(0, len(grids), batch):
            img = None if images is None else images[i : i + batch]
            out.append(SubgoalUNet.distribution(model(torch.from_numpy(grids[i : i + batch]), img)).numpy())
    return np.concatenate(out)


def evaluate_sgm(model: SubgoalUNet, data: SGMSamples, nms_cfg: NMSConfig = NMSConfig(), radius: float = 1.0,
                 self_support: int | None = None) -> dict:
    """Sinkhorn divergence (exact by default) and precision / recall of the NMS subgoals at ``radius`` m."""
    probs = predict(model, data)
    loss = SinkhornDivergence(SinkhornConfig(self_support=self_support))
    vals = []
    for i in range(0, len(probs), 4):  # small chunks: the exact self term is a 1152x1152 kernel per sample
        with torch.no_grad():
            vals.append(loss(torch.from_numpy(probs[i : i + 4]), data.cells[i : i + 4]).numpy())
    tp_p = tp_t = n_p = n_t = 0
    for p, pol in zip(probs, data.polar):
        sg = nms(p, nms_cfg)
        pred = polar_to_xy([s.distance for s in sg], [s.rel_heading for s in sg])
        a, b = match_at(pred, polar_to_xy(pol[:, 0], pol[:, 1]), radius)
        tp_p, tp_t, n_p, n_t = tp_p + a, tp_t + b, n_p + len(sg), n_t + len(pol)
    prec, rec = tp_p / max(n_p, 1), tp_t / max(n_t, 1)
    return {"val_loss": float(np.concatenate(vals).mean()), "precision@1m": prec, "recall@1m": rec,
            "f1@1m": 2 * prec * rec / max(prec + rec, 1e-9), "subgoals_per_pose": n_p / len(probs),
            "true_subgoals_per_pose": n_t / len(probs), "poses": len(probs)}


def train(train_data: SGMSamples, cfg: SGMTrainConfig, model_cfg: SGMConfig = SGMConfig(), progress: bool = True,
          model: SubgoalUNet | None = None) -> SubgoalUNet:
    """Sinkhorn training with rotation augmentation (grid, image input and targets rolled together); from
    scratch, or continuing ``model``."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model = model if model is not None else SubgoalUNet(model_cfg)
    images = image_inputs(model, train_data)
    loss_fn = SinkhornDivergence(SinkhornConfig(self_support=cfg.self_support))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps = cfg.epochs * int(np.ceil(len(train_data) / cfg.batch_size))
    if steps == 0:
        return model.eval()
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=steps, pct_start=0.15)
    bar = tqdm(total=steps, desc="sgm", unit="step", disable=not progress)
    grids = torch.from_numpy(train_data.grids)
    for _ in range(cfg.epochs):
        model.train()
        order = rng.permutation(len(train_data))
        for i in range(0, len(order), cfg.batch_size):
            idx = order[i : i + cfg.batch_size]
            x = grids[idx]
            shift = int(rng.integers(48))  # rotation augmentation: any heading offset, targets follow
            x = x.roll(shift, dims=-1)
            img = None if images is None else images[idx].roll(shift, dims=-1)
            cells = [(c // 48) * 48 + (c % 48 + shift) % 48 for c in (train_data.cells[j] for j in idx)]
            loss = loss_fn(SubgoalUNet.distribution(model(x, img)), cells).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.3f}")
    bar.close()
    return model.eval()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = SGMTrainConfig()
    parser.add_argument("--world", default=DEFAULT_WORLD, help="embedded world directory")
    parser.add_argument("--out", default=str(DEFAULT_CHECKPOINT), help="checkpoint to write")
    parser.add_argument("--train-poses", type=int, default=d.train_poses)
    parser.add_argument("--val-poses", type=int, default=d.val_poses)
    parser.add_argument("--epochs", type=int, default=d.epochs)
    parser.add_argument("--batch-size", type=int, default=d.batch_size)
    parser.add_argument("--lr", type=float, default=d.lr)
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--image-branch", type=int, default=0, metavar="DIM",
                        help="(comparison only) add an image branch of this feature size; 0 = scan only")


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    cfg = SGMTrainConfig(args.train_poses, args.val_poses, args.epochs, args.batch_size, args.lr, seed=args.seed)
    if args.image_branch:
        raise SystemExit("the image branch needs per-sector features; train it from Python (SGMConfig(image_dim=...))")
    t0 = time.perf_counter()
    train_data = make_samples(args.world, "train", cfg.train_poses, cfg.seed)
    val_data = make_samples(args.world, "val_unseen", cfg.val_poses, cfg.seed + 1)
    t_data = time.perf_counter() - t0
    model = train(train_data, cfg)
    metrics = evaluate_sgm(model, val_data)
    metrics.update(train_poses=len(train_data), data_seconds=round(t_data, 1),
                   seconds=round(time.perf_counter() - t0, 1), parameters=num_parameters(model),
                   world=str(args.world), train_config=asdict(cfg), nms=asdict(NMSConfig()))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_sgm(model, out, metrics)
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in metrics.items()}, indent=1))
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KB)")
    return 0


