"""Pretrain the agent's small CNN on the embedded world's view labels (train houses only).

Without ImageNet weights (nothing may be downloaded), the CNN learns what the instructions talk about
from the panorama store's per-view labels: room type (cross-entropy), visible object categories
(multi-label) and mean depth (regression). Views are resized from the store's size to the agent's.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from ..models.resnet import ResNet
from ..models.vit import preprocess
from .env import world_json


@dataclass(frozen=True)
class CNNPretrainConfig:
    epochs: int = 2
    batch_size: int = 64
    lr: float = 2e-3
    seed: int = 0


def load_views(world_dir: str | Path, scans: list[str], size: tuple[int, int]):
    """All views of the given scans: uint8 (N, H, W, 3) at ``size`` and labels."""
    from ..world.store import PanoramaStore

    ims, rooms, objs, depth = [], [], [], []
    with PanoramaStore(world_dir) as store:
        for scan in scans:
            for vp in store.viewpoints(scan):
                pano = torch.from_numpy(store.panorama(scan, vp)).permute(0, 3, 1, 2).float()
                small = F.interpolate(pano, size=size, mode="bilinear", antialias=True, align_corners=False)
                ims.append(small.round().clamp(0, 255).byte().permute(0, 2, 3, 1).numpy())
                lab = store.labels(scan, vp)
                rooms.append(lab["room"])
                objs.append(lab["objects"])
                depth.append(lab["depth"])
    return np.concatenate(ims), np.concatenate(rooms), np.concatenate(objs), np.concatenate(depth)


def pretrain_cnn(cnn: ResNet, world_dir: str | Path, size: tuple[int, int], cfg: CNNPretrainConfig = CNNPretrainConfig(),
                 progress: bool = True) -> dict:
    meta = json.loads(world_json(world_dir).read_text())
    ims, rooms, objs, depth = load_views(world_dir, list(meta["splits"]["train"]), size)
    n_rooms, n_objs = len(meta["room_types"]), objs.shape[1]
    heads = nn.Linear(cnn.feature_dim, n_rooms + n_objs + 1)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    params = list(cnn.parameters()) + list(heads.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=1e-4)
    steps = cfg.epochs * int(np.ceil(len(ims) / cfg.batch_size))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=steps, pct_start=0.1)
    bar = tqdm(total=steps, desc="cnn", unit="step", disable=not progress)
    cnn.train()
    correct = seen = 0
    for epoch in range(cfg.epochs):
        for i, idx in enumerate(np.array_split(rng.permutation(len(ims)), int(np.ceil(len(ims) / cfg.batch_size)))):
            x = preprocess(ims[idx])
            if rng.random() < 0.5:
                x = x.flip(-1)  # mirror: labels are per view, unchanged
            out = heads(cnn.forward_features(x))
            r = torch.from_numpy(rooms[idx])
            loss = F.cross_entropy(out[:, :n_rooms], r, ignore_index=-1)
            loss = loss + F.binary_cross_entropy_with_logits(out[:, n_rooms:-1], torch.from_numpy(objs[idx]).float())
            loss = loss + 0.1 * F.smooth_l1_loss(out[:, -1], torch.from_numpy(depth[idx]))
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            if epoch == cfg.epochs - 1:
                ok = r >= 0
                correct += int((out[:, :n_rooms].argmax(1)[ok] == r[ok]).sum())
                seen += int(ok.sum())
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.3f}")
    bar.close()
    cnn.eval()
    return {"views": len(ims), "last_epoch_room_accuracy": correct / max(seen, 1), "epochs": cfg.epochs}
