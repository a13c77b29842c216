"""The base subgoal module with images (Sim2Sim's): the scan U-Net plus CNN features of all 36 views.

Each of the grid's 48 heading sectors gets the features of the three views (rows -30 / 0 / +30 degrees) at
the heading step nearest it, from the continuous agent's CNN (``ce_agent.pt``, frozen) on the views
rendered at 112 px and resized to the CNN's 64 px (:meth:`ImageSGM.view_features`); a 1x1 convolution
projects them into extra input channels of the U-Net. This is what makes Sim2Sim's ``base`` expensive:
every decision encodes all 36 views before any subgoal is known. The scan-only module
(:mod:`avln.continuous.sgm`, ``sgm.pt``) needs no image, so ``sgm`` encodes only the subgoal views.

Training (:func:`train_image_sgm`) uses the scan-only recipe (Sinkhorn divergence, rotation augmentation,
:mod:`avln.continuous.train_sgm`) on poses of the train houses and starts from the shipped scan-only
module: its weights are copied and the image channels' first-layer weights start at zero, so the image
branch starts as a no-op and training only has to learn what the images add. Both modules are then
measured on the same held-out poses (Sinkhorn divergence, precision / recall at 1 m), and the checkpoint
keeps a few validation poses' inputs and per-pose numbers so a test can check it reproduces them.

``python -m avln.continuous.image_sgm --world worlds/default --out src/avln/checkpoints/sgm_image.pt``
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..cli_common import DEFAULT_WORLD
from ..models.resnet import ResNet, ResNetConfig
from ..models.vit import preprocess as imagenet_preprocess
from .agent import scan_subgoals, unet_macs
from .encoding import r152_view_macs
from .sgm import SGMConfig, SubgoalUNet, load_sgm, num_parameters, sector_features
from .subgoals import NMSConfig, Subgoal

DEFAULT_IMAGE_SGM = Path(__file__).resolve().parent.parent / "checkpoints" / "sgm_image.pt"
ALL_ROWS = (0, 1, 2)


class ImageSGM:
    """A subgoal U-Net with an image branch and the frozen CNN that feeds it."""

    def __init__(self, unet: SubgoalUNet, cnn: ResNet, cnn_size: tuple[int, int] = (64, 64), extra: dict | None = None):
        if not unet.cfg.image_dim:
            raise ValueError("an ImageSGM needs a U-Net with an image branch (SGMConfig(image_dim=...))")
        if unet.cfg.image_dim != len(unet.cfg.image_rows) * cnn.feature_dim:
            raise ValueError(f"image_dim {unet.cfg.image_dim} != {len(unet.cfg.image_rows)} rows x {cnn.feature_dim}")
        self.unet, self.cnn, self.cnn_size = unet.eval(), cnn.eval(), tuple(cnn_size)
        self.extra = extra or {}
        self._macs = unet_macs(self.unet) + 36 * self.cnn.macs(*self.cnn_size)

    @torch.no_grad()
    def view_features(self, images: np.ndarray) -> np.ndarray:
        """uint8 (36, H, W, 3) -> (36, D) CNN features (ImageNet normalisation, resized to the CNN's size)."""
        x = imagenet_preprocess(np.ascontiguousarray(images))
        if tuple(x.shape[-2:]) != self.cnn_size:
            x = F.interpolate(x, size=self.cnn_size, mode="bilinear", antialias=True, align_corners=False)
        return self.cnn.forward_features(x).float().numpy()

    def image_input(self, view_feats: np.ndarray, agent_heading: float) -> torch.Tensor:
        return sector_features(view_feats, agent_heading, self.unet.grid, self.unet.cfg.image_rows)

    def predict(self, env, images: np.ndarray, nms_cfg: NMSConfig = NMSConfig()) -> list[Subgoal]:
        """Subgoals at the agent's pose from its scan and its 36 views (uint8 (36, H, W, 3))."""
        return scan_subgoals(self.unet, env, nms_cfg, self.image_input(self.view_features(images), env.heading))

    def macs_per_decision(self) -> int:
        """The U-Net plus the CNN on all 36 views."""
        return self._macs

    def r152_macs_per_decision(self) -> int:
        """The 36 views priced as ResNet-152 at 480x640 (the paper's continuous backbone)."""
        return 36 * r152_view_macs()

    def describe(self) -> dict:
        return {"cnn": asdict(self.cnn.cfg), "cnn_size": list(self.cnn_size), "unet": self.unet.cfg.to_dict(),
                "macs_per_decision": self.macs_per_decision(), "r152_macs_per_decision": self.r152_macs_per_decision(),
                "validation": {k: v for k, v in self.extra.items() if k != "probe"}}


def init_from_scan(scan: SubgoalUNet, cfg: SGMConfig) -> SubgoalUNet:
    """An image U-Net whose scan part is ``scan``'s weights and whose image channels start at zero (so it
    predicts exactly what ``scan`` predicts until trained)."""
    model = SubgoalUNet(cfg, scan.grid)
    own, src = model.state_dict(), scan.state_dict()
    for k, v in src.items():
        if k not in own:
            continue
        if own[k].shape == v.shape:
            own[k] = v.clone()
        elif k == "down.0.0.conv.weight":  # first conv: scan channels first, then the image channels
            w = torch.zeros_like(own[k])
            w[:, : v.shape[1]] = v
            own[k] = w
        else:
            raise ValueError(f"{k}: {tuple(v.shape)} vs {tuple(own[k].shape)}")
    model.load_state_dict(own)
    return model


def save_image_sgm(path: str | Path, m: ImageSGM) -> None:
    torch.save({"format": "avln-image-sgm", "unet_config": m.unet.cfg.to_dict(), "grid": asdict(m.unet.grid),
                "unet": m.unet.state_dict(), "cnn_config": asdict(m.cnn.cfg), "cnn": m.cnn.state_dict(),
                "cnn_size": list(m.cnn_size), "extra": m.extra}, path)


def load_image_sgm(path: str | Path = DEFAULT_IMAGE_SGM) -> ImageSGM:
    from ..errors import MissingDataError
    from .occupancy import RadialGrid

    if not Path(path).is_file():
        raise MissingDataError(f"no image SGM checkpoint {path} (python -m avln.continuous.image_sgm trains one)")
    from ..weights_io import load_torch_file

    ck = load_torch_file(path, what="image SGM checkpoint")
    unet = SubgoalUNet(SGMConfig.from_dict(ck["unet_config"]), RadialGrid(**ck["grid"]))
    unet.load_state_dict(ck["unet"])
    c = ck["cnn_config"]
    cnn = ResNet(ResNetConfig(c["block"], tuple(c["layers"]), c["base_width"], c["num_classes"]))
    cnn.load_state_dict(ck["cnn"])
    return ImageSGM(unet, cnn, tuple(ck["cnn_size"]), ck.get("extra", {}))


# ------------------------------------------------------------------ training


@dataclass(frozen=True)
class ImageSGMTrainConfig:
    train_poses: int = 1500
    val_poses: int = 300
    epochs: int = 6
    lr: float = 1e-3
    image_channels: int = 8
    probe_poses: int = 6  # validation poses kept in the checkpoint (inputs + per-pose numbers)
    view_size: tuple[int, int] = (112, 112)  # rendered as the transferred agent renders them
    seed: int = 0


def per_pose_numbers(model: SubgoalUNet, data, nms_cfg: NMSConfig = NMSConfig()) -> dict:
    """Per pose: exact Sinkhorn divergence and (matched predictions, predictions, matched truths, truths)
    at 1 m: what a checkpoint's probe poses must reproduce."""
    from .loss import SinkhornConfig, SinkhornDivergence
    from .subgoals import match_at, nms, polar_to_xy
    from .train_sgm import predict

    probs = predict(model, data)
    loss = SinkhornDivergence(SinkhornConfig(self_support=None))
    with torch.no_grad():
        div = loss(torch.from_numpy(probs), data.cells).numpy().tolist()
    counts = []
    for p, pol in zip(probs, data.polar):
        sg = nms(p, nms_cfg)
        a, b = match_at(polar_to_xy([s.distance for s in sg], [s.rel_heading for s in sg]), polar_to_xy(pol[:, 0], pol[:, 1]))
        counts.append([a, len(sg), b, len(pol)])
    return {"sinkhorn": div, "counts": counts}


def probe_record(data, n: int) -> dict:
    """The first ``n`` samples' inputs (grids, view features, headings, targets) as plain lists."""
    from .sgm_data import SGMSamples

    sub = SGMSamples(data.grids[:n], data.cells[:n], data.polar[:n], data.views[:n], data.headings[:n])
    return {"grids": sub.grids.tolist(), "cells": [c.tolist() for c in sub.cells], "polar": [p.tolist() for p in sub.polar],
            "views": sub.views.tolist(), "headings": sub.headings.tolist()}


def probe_samples(probe: dict):
    from .sgm_data import SGMSamples

    return SGMSamples(np.asarray(probe["grids"], np.float32), [np.asarray(c, np.int64) for c in probe["cells"]],
                      [np.asarray(p, np.float64).reshape(-1, 2) for p in probe["polar"]],
                      np.asarray(probe["views"], np.float32), np.asarray(probe["headings"], np.float64))


def train_image_sgm(world_dir: str | Path, cfg: ImageSGMTrainConfig = ImageSGMTrainConfig(),
                    scan_path: str | Path | None = None, cnn_agent: str | Path | None = None,
                    progress: bool = True) -> tuple[ImageSGM, dict]:
    """Sample poses with their 36 views' CNN features, fine-tune the image U-Net from the scan-only one, and
    measure both on the same held-out poses. Returns the module and the report."""
    from .agent import DEFAULT_AGENT_CHECKPOINT, load_agent
    from .train_sgm import DEFAULT_CHECKPOINT, SGMTrainConfig, evaluate_sgm, train
    from .sgm_data import make_samples

    t0 = time.perf_counter()
    scan = load_sgm(scan_path or DEFAULT_CHECKPOINT)
    ce = load_agent(cnn_agent or DEFAULT_AGENT_CHECKPOINT, scan_path)
    cfg_u = SGMConfig(scan.cfg.in_channels, scan.cfg.widths, len(ALL_ROWS) * ce.cnn.feature_dim, cfg.image_channels, ALL_ROWS)
    probe = ImageSGM(init_from_scan(scan, cfg_u), ce.cnn, ce.config.view_size)
    feats = probe.view_features
    train_data = make_samples(world_dir, "train", cfg.train_poses, cfg.seed, feats, cfg.view_size)
    val_data = make_samples(world_dir, "val_unseen", cfg.val_poses, cfg.seed + 1, feats, cfg.view_size)
    t_data = time.perf_counter() - t0
    tcfg = SGMTrainConfig(len(train_data), len(val_data), cfg.epochs, lr=cfg.lr, seed=cfg.seed)
    unet = train(train_data, tcfg, cfg_u, progress, model=probe.unet)
    t_train = time.perf_counter() - t0 - t_data
    image_val, scan_val = evaluate_sgm(unet, val_data), evaluate_sgm(scan, val_data)
    n = min(cfg.probe_poses, len(val_data))
    sub = probe_samples(probe_record(val_data, n))
    extra = {**image_val, "scan_only_same_poses": scan_val, "train_poses": len(train_data),
             "data_seconds": round(t_data, 1), "train_seconds": round(t_train, 1),
             "seconds": round(time.perf_counter() - t0, 1), "parameters": num_parameters(unet),
             "world": str(world_dir), "train_config": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(cfg).items()},
             "nms": asdict(NMSConfig()), "probe": {**probe_record(val_data, n), **per_pose_numbers(unet, sub)}}
    model = ImageSGM(unet.eval(), ce.cnn, ce.config.view_size, extra)
    return model, {k: v for k, v in extra.items() if k != "probe"}


def main(argv: list[str] | None = None) -> int:
    d = ImageSGMTrainConfig()
    p = argparse.ArgumentParser(prog="python -m avln.continuous.image_sgm", description=__doc__.splitlines()[0])
    p.add_argument("--world", default=DEFAULT_WORLD)
    p.add_argument("--out", default=str(DEFAULT_IMAGE_SGM))
    p.add_argument("--train-poses", type=int, default=d.train_poses)
    p.add_argument("--val-poses", type=int, default=d.val_poses)
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--report", default=None, help="also write the report JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = ImageSGMTrainConfig(args.train_poses, args.val_poses, args.epochs, args.lr, seed=args.seed)
    model, report = train_image_sgm(args.world, cfg)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_image_sgm(out, model)
    report["command"] = "python -m avln.continuous.image_sgm " + " ".join(argv if argv is not None else __import__("sys").argv[1:])
    print(json.dumps(report, indent=1, default=str))
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(report, indent=1, default=str))
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
