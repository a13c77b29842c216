"""``avln train vit``: pretrain the reference ViT-Tiny from scratch on rendered views of training houses.

The world labels every view for free (room type, visible object categories, mean depth ...); each label
becomes a linear head on the CLS feature. With ``--dense`` and a store that has per-pixel label maps
(object category / floor / wall kind, object colour), a linear head on every normed patch token also
predicts the label mix under that patch: far more signal per view than one label per image. The per-view
heads are also applied, with a smaller weight, to the normed CLS token of intermediate blocks (deep
supervision): MuE-style early exit reads exactly those features, so making them linearly compatible with
the final ones keeps the agent's SR drop small.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

from ..cli_common import DEFAULT_WORLD
from ..errors import DataError
from ..weights_io import load_torch_file
from ..models.vit import IMAGENET_MEAN, IMAGENET_STD, VisionTransformer, vit_tiny
from .data import (IGNORE, LabelSpec, PanoramaSource, check_no_held_out_houses, house_seeds, infer_label_specs,
                   label_targets, load_items, open_store, scan_viewpoints)


@dataclass
class PretrainConfig:
    img_size: int = 112
    steps: int = 1500
    #: the first ``low_res_fraction`` of the steps run at ``low_res`` px (16 tokens instead of 49: ~3x
    #: cheaper on CPU); the rest at full resolution. 0 disables.
    low_res: int = 64
    low_res_fraction: float = 0.6
    #: stage 2: more full-resolution steps with a fresh optimiser (0 = none)
    finetune_steps: int = 0
    finetune_lr: float = 5e-4
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.05
    warmup: int = 150
    views_per_panorama: int = 12  # views drawn from each loaded panorama per batch
    group_panoramas: int = 32  # panoramas loaded together (views shuffled across them)
    deep_supervision: tuple[int, ...] = (4, 6, 8, 10)  # intermediate blocks with auxiliary losses
    deep_weight: float = 0.3
    thumbnail: bool = True  # also regress the 4x4 colour layout (colours are named in instructions)
    #: per-patch heads on the store's dense label maps (format-2 stores); off by default: the shipped
    #: checkpoint was trained without them, and with them (4000 steps, large world) unseen SR did not rise
    dense: bool = False
    dense_weight: float = 1.0
    seed: int = 0
    threads: int = 1


class LabelHeads(nn.Module):
    """One linear head per world label on the (normed) CLS feature."""

    def __init__(self, dim: int, specs: Sequence[LabelSpec]):
        super().__init__()
        self.specs = list(specs)
        self.heads = nn.ModuleDict({s.name: nn.Linear(dim, s.size) for s in self.specs})

    def loss(self, feat: Tensor, targets: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Loss of the per-view heads on CLS features ``feat`` (B, D)."""
        total, parts = feat.new_zeros(()), {}
        for s in self.specs:
            if s.kind == "dense":
                continue
            out, y = self.heads[s.name](feat), targets[s.name]
            if s.kind == "class":
                l = F.cross_entropy(out, y, ignore_index=IGNORE) if bool((y != IGNORE).any()) else out.sum() * 0
            elif s.kind == "multi":
                l = F.binary_cross_entropy_with_logits(out, y) * 4.0  # BCE is small per element
            elif s.kind == "vector":
                l = F.smooth_l1_loss(out, y)
            else:
                l = F.smooth_l1_loss(out.squeeze(-1), y)
            total = total + l
            parts[s.name] = float(l.detach())
        return total, parts

    def dense_loss(self, tokens: Tensor, targets: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Soft cross-entropy of the per-patch heads on normed patch tokens (B, g*g, D) against label
        mixes (B, C, g, g) (fractions of each id under each patch)."""
        total, parts = tokens.new_zeros(()), {}
        for s in self.specs:
            if s.kind != "dense":
                continue
            mix = targets[s.name].flatten(2).transpose(1, 2)  # (B, g*g, C)
            l = -(mix * F.log_softmax(self.heads[s.name](tokens), -1)).sum(-1).mean()
            total = total + l
            parts[s.name] = float(l.detach())
        return total, parts


def augment_geometry(x: Tensor, gen: torch.Generator, maps: Sequence[Tensor] = ()) -> tuple[Tensor, list[Tensor]]:
    """Random scale/shift crop and horizontal flip (the labels are left/right symmetric) of (N,3,H,W);
    float label maps (N,C,S,S) in ``maps`` get the same warp. Returns (images, warped maps)."""
    n = x.shape[0]
    scale = torch.empty(n).uniform_(0.75, 1.0, generator=gen)
    tx = (torch.rand(n, generator=gen) * 2 - 1) * (1 - scale)
    ty = (torch.rand(n, generator=gen) * 2 - 1) * (1 - scale)
    flip = torch.where(torch.rand(n, generator=gen) < 0.5, -1.0, 1.0)
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0], theta[:, 0, 2] = scale * flip, tx
    theta[:, 1, 1], theta[:, 1, 2] = scale, ty
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    out = F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection", align_corners=False)
    warped = [F.grid_sample(m, F.affine_grid(theta, list(m.shape), align_corners=False), mode="bilinear",
                            padding_mode="reflection", align_corners=False) for m in maps]
    return out, warped


def label_mix(ids: Tensor, classes: int) -> Tensor:
    """(B, S, S) integer label map -> (B, C, S, S) one-hot floats (warped and pooled into patch mixes)."""
    return F.one_hot(ids.long().clamp_(0, classes - 1), classes).permute(0, 3, 1, 2).float()


def augment_photometric(x: Tensor, gen: torch.Generator) -> Tensor:
    """Mild brightness/contrast/saturation jitter (mild: instructions name colours, so hue must survive)."""
    n = x.shape[0]
    b = torch.empty(n, 1, 1, 1).uniform_(0.8, 1.2, generator=gen)
    c = torch.empty(n, 1, 1, 1).uniform_(0.8, 1.2, generator=gen)
    s = torch.empty(n, 1, 1, 1).uniform_(0.8, 1.2, generator=gen)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * c + mean * b
    grey = x.mean(dim=1, keepdim=True)
    x = (x - grey) * s + grey
    return x.clamp(0, 1)


THUMBNAIL, THUMB = "_thumbnail", 4


def thumbnail(x01: Tensor) -> Tensor:
    """Self-supervised colour target: the view's 4x4 colour layout (normalised), from the pixels for free."""
    return normalise(F.adaptive_avg_pool2d(x01, THUMB)).flatten(1)


def normalise(x01: Tensor) -> Tensor:
    m = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    s = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (x01 - m) / s


def view_batches(store: PanoramaSource, vps: Sequence[tuple[str, str]], specs: Sequence[LabelSpec],
                 cfg: PretrainConfig, rng: random.Random) -> Iterator[tuple[Tensor, dict[str, Tensor]]]:
    """Endless (images uint8 (B,H,W,3), targets) batches: groups of panoramas, a random subset of views
    of each, shuffled together."""
    order: list[tuple[str, str]] = []
    view_specs = [s for s in specs if s.kind != "dense"]
    while True:
        if len(order) < cfg.group_panoramas:
            order += rng.sample(list(vps), len(vps))
        group, order = order[: cfg.group_panoramas], order[cfg.group_panoramas:]
        imgs, tgts = [], {s.name: [] for s in specs}
        for scan, vp in group:
            pano = np.asarray(store.panorama(scan, vp))
            lab = label_targets(store.labels(scan, vp), view_specs)
            if len(view_specs) < len(specs):
                lab.update(store.dense_labels(scan, vp))
            pick = rng.sample(range(pano.shape[0]), min(cfg.views_per_panorama, pano.shape[0]))
            imgs.append(pano[pick])
            for s in specs:
                tgts[s.name].append(lab[s.name][pick])
        images = np.concatenate(imgs)
        targets = {k: np.concatenate(v) for k, v in tgts.items()}
        perm = rng.sample(range(len(images)), len(images))
        for i in range(0, len(perm) - cfg.batch_size + 1, cfg.batch_size):
            idx = perm[i: i + cfg.batch_size]
            yield torch.from_numpy(images[idx]), {k: torch.from_numpy(v[idx]) for k, v in targets.items()}


def lr_at(step: int, cfg: PretrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, t)))


def embed_any_size(vit: VisionTransformer, x: Tensor) -> Tensor:
    """``vit.embed`` for any multiple of the patch size: the position grid is resized bilinearly (as
    FlexiViT does), so the cheap low-resolution phase trains the same parameters."""
    if x.shape[-1] == vit.cfg.img_size:
        return vit.embed(x)
    p = vit.cfg.patch_size
    side, g = vit.cfg.img_size // p, x.shape[-1] // p
    tokens = vit.patch_embed.proj(x).flatten(2).transpose(1, 2)
    grid = vit.pos_embed[:, 1:].reshape(1, side, side, -1).permute(0, 3, 1, 2)
    grid = F.interpolate(grid, size=(g, g), mode="bilinear", align_corners=False).flatten(2).transpose(1, 2)
    cls = vit.cls_token.expand(x.shape[0], -1, -1) + vit.pos_embed[:, :1]
    return torch.cat([cls, tokens + grid], dim=1)


def forward_with_exits(vit: VisionTransformer, x: Tensor, layers: Sequence[int]) -> tuple[dict[int, Tensor], Tensor]:
    """Normed CLS features after the given blocks (1-based) and after the last block, and the normed
    patch tokens of the last block (B, tokens, D)."""
    want = set(layers) | {vit.depth}
    h, out = embed_any_size(vit, x), {}
    for li, blk in enumerate(vit.blocks, start=1):
        h = blk(h)
        if li in want:
            out[li] = vit.cls_feature(h)
    return out, vit.norm(h[:, 1:])


def _optimise(vit: VisionTransformer, heads: LabelHeads, batches, gen: torch.Generator, cfg: PretrainConfig,
              steps: int, lr_fn, low_res_steps: int, desc: str) -> tuple[list[dict], float | None]:
    """One optimisation stage (fresh AdamW) over ``steps`` batches; returns loss history and final loss."""
    params = list(vit.parameters()) + list(heads.parameters())
    opt = torch.optim.AdamW([{"params": [p for p in params if p.ndim >= 2], "weight_decay": cfg.weight_decay},
                             {"params": [p for p in params if p.ndim < 2], "weight_decay": 0.0}], lr=lr_fn(0))
    deep = [l for l in cfg.deep_supervision if 1 <= l < vit.depth]
    dense = [s for s in heads.specs if s.kind == "dense"]
    history, smooth = [], None
    vit.train()
    heads.train()
    bar = tqdm(range(steps), desc=desc, unit="step", dynamic_ncols=True)
    for step in bar:
        images, targets = next(batches)
        for g in opt.param_groups:
            g["lr"] = lr_fn(step)
        geo, maps = augment_geometry(images.permute(0, 3, 1, 2).float().div_(255.0), gen,
                                     [label_mix(targets[s.name], s.size) for s in dense])
        if step < low_res_steps:
            geo = F.interpolate(geo, size=(cfg.low_res, cfg.low_res), mode="bilinear", antialias=True,
                                align_corners=False)
        if cfg.thumbnail:
            targets = {**targets, THUMBNAIL: thumbnail(geo)}
        g = geo.shape[-1] // vit.cfg.patch_size
        targets = {**targets, **{s.name: F.adaptive_avg_pool2d(m, g) for s, m in zip(dense, maps)}}
        x = normalise(augment_photometric(geo, gen))
        feats, tokens = forward_with_exits(vit, x, deep)
        loss, parts = heads.loss(feats[vit.depth], targets)
        if dense:
            dl, dparts = heads.dense_loss(tokens, targets)
            loss, parts = loss + cfg.dense_weight * dl, {**parts, **dparts}
        for l in deep:
            loss = loss + cfg.deep_weight / len(deep) * heads.loss(feats[l], targets)[0]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        lv = float(loss.detach())
        smooth = lv if smooth is None else 0.98 * smooth + 0.02 * lv
        if step % 50 == 0 or step == steps - 1:
            history.append({"step": step, "loss": smooth, **parts})
            bar.set_postfix(loss=f"{smooth:.3f}", px=int(x.shape[-1]))
    vit.eval()
    heads.eval()
    return history, smooth


def pretrain(store: PanoramaSource, vps: Sequence[tuple[str, str]], cfg: PretrainConfig,
             specs: Sequence[LabelSpec] | None = None, log=print) -> tuple[VisionTransformer, LabelHeads, dict]:
    """Stage 1 (mixed resolution) then, if ``cfg.finetune_steps``, stage 2 (full resolution, see
    :func:`finetune`). Returns the model, its label heads and a summary dict."""
    torch.manual_seed(cfg.seed)
    rng = random.Random(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    if specs is None:
        sample = [store.labels(*vp) for vp in rng.sample(list(vps), min(len(vps), 256))]
        specs = infer_label_specs(sample)
        # a sample may miss the rarest room type: take the class count from the store when it says
        n_rooms = len(getattr(store, "room_types", ()))
        specs = [replace(s, size=max(s.size, n_rooms)) if s.name == "room" and s.kind == "class" else s
                 for s in specs]
    if not specs:
        raise DataError("the panorama store gives no per-view numeric labels to pretrain on")
    if cfg.dense:
        if hasattr(store, "dense_labels") and store.dense_labels(*vps[0]):
            specs = [*specs, *(LabelSpec(name, "dense", size) for name, size in store.dense_sizes.items())]
        else:
            log("dense pretraining asked for, but this panorama store has no dense label maps (world store "
                "format 1: rebuild the world with `avln world build`); training the per-view heads only")
    head_specs = [*specs, LabelSpec(THUMBNAIL, "vector", 3 * THUMB * THUMB)] if cfg.thumbnail else list(specs)
    log("pretraining targets: " + ", ".join(f"{s.name}({s.kind},{s.size})" for s in head_specs))
    vit = vit_tiny(img_size=cfg.img_size)
    heads = LabelHeads(vit.embed_dim, head_specs)
    t0 = time.time()
    low_res_steps = int(round(cfg.low_res_fraction * cfg.steps)) if cfg.low_res else 0
    history, smooth = _optimise(vit, heads, view_batches(store, vps, specs, cfg, rng), gen, cfg, cfg.steps,
                                lambda i: lr_at(i, cfg), low_res_steps, "pretrain vit")
    summary = {"config": asdict(cfg), "targets": [s.to_dict() for s in head_specs], "history": history,
               "final_loss": smooth, "stage1_wall_s": time.time() - t0, "wall_s": time.time() - t0,
               "views_seen": cfg.steps * cfg.batch_size}
    if cfg.finetune_steps:
        finetune(vit, heads, store, vps, cfg, summary)
    return vit, heads, summary


def finetune(vit: VisionTransformer, heads: LabelHeads, store: PanoramaSource, vps: Sequence[tuple[str, str]],
             cfg: PretrainConfig, summary: dict) -> None:
    """Stage 2: ``finetune_steps`` more steps at full resolution with a fresh optimiser and its own seed
    (seed + 1), so resuming from a saved stage-1 model gives exactly the same result as one long run."""
    rng = random.Random(cfg.seed + 1)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    torch.manual_seed(cfg.seed + 1)
    specs = [s for s in heads.specs if s.name != THUMBNAIL]
    t0 = time.time()
    warm = min(50, cfg.finetune_steps // 5)

    def lr_fn(i: int) -> float:
        if i < warm:
            return cfg.finetune_lr * (i + 1) / warm
        return cfg.finetune_lr * 0.5 * (1 + math.cos(math.pi * (i - warm) / max(1, cfg.finetune_steps - warm)))

    history, smooth = _optimise(vit, heads, view_batches(store, vps, specs, cfg, rng), gen, cfg,
                                cfg.finetune_steps, lr_fn, 0, "finetune vit")
    summary.update({"finetune_history": history, "final_loss": smooth, "stage2_wall_s": time.time() - t0,
                    "wall_s": summary.get("stage1_wall_s", 0.0) + time.time() - t0,
                    "views_seen": (cfg.steps + cfg.finetune_steps) * cfg.batch_size, "config": asdict(cfg)})


@torch.no_grad()
def evaluate_heads(vit: VisionTransformer, heads: LabelHeads, store: PanoramaSource,
                   vps: Sequence[tuple[str, str]]) -> dict[str, float]:
    """Held-out quality of the heads (diagnostic only): accuracy of each class head, mean average
    precision over categories of each multi-label head (``NAME_map``, with ``NAME_prior`` = the
    positive rate, which is what a head that knows nothing scores)."""
    classes = [s for s in heads.specs if s.kind == "class"]
    multis = [s for s in heads.specs if s.kind == "multi"]
    correct: dict[str, list[float]] = {s.name: [] for s in classes}
    scores: dict[str, list[np.ndarray]] = {s.name: [] for s in multis}
    truth: dict[str, list[np.ndarray]] = {s.name: [] for s in multis}
    for scan, vp in vps:
        x = normalise(torch.from_numpy(np.asarray(store.panorama(scan, vp))).permute(0, 3, 1, 2).float() / 255)
        f = vit.forward_features(x)
        t = label_targets(store.labels(scan, vp), classes + multis)
        for s in classes:
            ok = t[s.name] != IGNORE
            if ok.any():
                correct[s.name].append(float((heads.heads[s.name](f).argmax(-1).numpy()[ok] == t[s.name][ok]).mean()))
        for s in multis:
            scores[s.name].append(torch.sigmoid(heads.heads[s.name](f)).numpy())
            truth[s.name].append(t[s.name] > 0.5)
    out = {k: float(np.mean(v)) for k, v in correct.items()}
    for name in scores:
        p, y = np.concatenate(scores[name]), np.concatenate(truth[name])
        aps = [average_precision(p[:, c], y[:, c]) for c in range(y.shape[1]) if y[:, c].any()]
        out[f"{name}_map"], out[f"{name}_prior"] = float(np.mean(aps)), float(y.mean())
    return out


def average_precision(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the precision-recall curve, as the mean precision at each positive (ties by order)."""
    hit = positive[np.argsort(-score, kind="stable")].astype(np.float64)
    precision = np.cumsum(hit) / np.arange(1, len(hit) + 1)
    return float((precision * hit).sum() / max(1.0, hit.sum()))


# ------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--world", default=DEFAULT_WORLD, help="embedded world directory")
    parser.add_argument("--out", default="runs/reference", help="run directory (vit.pt is written here)")
    d = PretrainConfig()
    parser.add_argument("--steps", type=int, default=d.steps)
    parser.add_argument("--batch-size", type=int, default=d.batch_size)
    parser.add_argument("--lr", type=float, default=d.lr)
    parser.add_argument("--low-res", type=int, default=d.low_res, help="px of the cheap first phase (0: off)")
    parser.add_argument("--low-res-fraction", type=float, default=d.low_res_fraction)
    parser.add_argument("--finetune-steps", type=int, default=d.finetune_steps,
                        help="stage 2: extra full-resolution steps (fresh optimiser, seed + 1)")
    parser.add_argument("--finetune-lr", type=float, default=d.finetune_lr)
    parser.add_argument("--dense", action="store_true",
                        help="also supervise patch tokens with the store's dense label maps (world store format 2)")
    parser.add_argument("--vit-world", default=None,
                        help="pretrain the ViT on every house of this other embedded world (built with another "
                             "--seed, so none of its houses is one of WORLD's), as a stand-in for ImageNet-scale "
                             "data; default: WORLD's train houses")
    parser.add_argument("--resume-stage1", action="store_true",
                        help="reuse OUT/vit_stage1.pt if its stage-1 config matches, and run stage 2 only")
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--threads", type=int, default=d.threads, help="torch threads (results are seeded per "
                        "thread count)")


def config_from_args(args: argparse.Namespace) -> PretrainConfig:
    return PretrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                          threads=args.threads, low_res=args.low_res, low_res_fraction=args.low_res_fraction,
                          finetune_steps=args.finetune_steps, finetune_lr=args.finetune_lr,
                          dense=getattr(args, "dense", False))


def train_scans(world_dir: str | Path) -> list[str]:
    return sorted({it.scan for it in load_items(world_dir, "train")})


def pretraining_scans(world_dir: str | Path, vit_world: str | Path | None) -> tuple[str | Path, list[str]]:
    """(world to read views from, its scans): WORLD's train houses, or all houses of ``vit_world``, which
    must share no house with WORLD's held-out houses (else val_unseen would not be unseen)."""
    if not vit_world:
        return world_dir, train_scans(world_dir)
    check_no_held_out_houses(world_dir, vit_world, "--vit-world")
    extra = house_seeds(vit_world)
    return vit_world, sorted(extra)


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    torch.set_num_threads(cfg.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    source, scans = pretraining_scans(args.world, getattr(args, "vit_world", None))
    store = open_store(source)
    vps = scan_viewpoints(source, scans)
    print(f"pretraining on {len(vps)} viewpoints ({len(vps) * 36} views) of {len(scans)} houses of {source}")
    stage1 = out / "vit_stage1.pt"
    stage1_cfg = {k: v for k, v in asdict(cfg).items() if k not in ("finetune_steps", "finetune_lr")}
    resumed = False
    if getattr(args, "resume_stage1", False) and stage1.is_file():
        state = load_torch_file(stage1, what="ViT stage-1 file")
        saved = json.loads(json.dumps({k: v for k, v in state["summary"]["config"].items() if k in stage1_cfg}))
        if saved == json.loads(json.dumps(stage1_cfg)):
            vit = vit_tiny(img_size=cfg.img_size)
            vit.load_state_dict(state["vit"])
            heads = LabelHeads(vit.embed_dim, [LabelSpec(**t) for t in state["summary"]["targets"]])
            heads.load_state_dict(state["heads"])
            summary = dict(state["summary"])
            print(f"resuming from stage 1 in {stage1}")
            if cfg.finetune_steps:
                finetune(vit, heads, store, vps, cfg, summary)
            resumed = True
        else:
            print(f"{stage1} was trained with another stage-1 config; training from scratch")
    if not resumed:
        stage2_steps = cfg.finetune_steps
        vit, heads, summary = pretrain(store, vps, replace(cfg, finetune_steps=0))
        torch.save({"vit": vit.state_dict(), "heads": heads.state_dict(), "summary": summary}, stage1)
        if stage2_steps:
            finetune(vit, heads, store, vps, cfg, summary)
    summary["config"] = asdict(cfg)
    summary["data"] = {"world": str(source), "houses": len(scans), "viewpoints": len(vps)}
    torch.save({"vit": vit.state_dict(), "heads": heads.state_dict(), "summary": summary}, out / "vit.pt")
    (out / "vit_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {out / 'vit.pt'} ({summary['wall_s']:.0f} s, final loss {summary['final_loss']:.3f})")
    return 0
