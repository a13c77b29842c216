"""The paper's information-loss analysis for chosen episodes of a run (``avln report --analysis``).

At an episode's first step, every method of the run encodes the first panorama again (online, through the
run's own observer: the same features the run's agent saw) and:

* the agent's embeddings are compared with base's: the visual tokens of the 36 views, the language states
  and the history summary token after the cross-modal layers (L2 distance, mean over tokens, and relative
  to base's norm) — the paper's k-extension analysis. The reference agent encodes the instruction without
  looking at the views, so its language states are unchanged by construction (measured, 0);
* for views a method exited early, the CLS token's attention over the patches at the exit layer is drawn
  beside the full-depth one (mean over heads) — the paper's attention visualisation across exit thresholds.

Only the reference agent (avln's ViT and NavAgent) is analysed; other agents get a note.
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from . import data as D


def cls_attention(vit, x: torch.Tensor) -> np.ndarray:
    """(depth, g, g) attention of the CLS token over the g x g patches after each block (mean over heads)
    for one preprocessed view ``x`` (1, 3, H, W), read off the blocks' own q/k projections during a normal
    forward pass."""
    maps: list[torch.Tensor] = []

    def hook(attn, inputs):
        (h,) = inputs
        b, n, c = h.shape
        qkv = attn.qkv(h).reshape(b, n, 3, attn.num_heads, c // attn.num_heads).permute(2, 0, 3, 1, 4)
        weights = ((qkv[0] * attn.scale) @ qkv[1].transpose(-2, -1)).softmax(-1)  # (b, heads, n, n)
        maps.append(weights[0, :, 0, 1:].mean(0))

    handles = [blk.attn.register_forward_pre_hook(hook) for blk in vit.blocks]
    try:
        with torch.no_grad():
            vit.forward_features(x)
    finally:
        for h in handles:
            h.remove()
    g = int(round(maps[0].numel() ** 0.5))
    return torch.stack(maps).reshape(len(maps), g, g).cpu().numpy()


def attention_strip(image: np.ndarray, early: np.ndarray, full: np.ndarray, out: Path, size: int = 96) -> None:
    """[view | attention at the exit layer | attention at full depth], each map blended over the view."""
    from matplotlib import colormaps
    from PIL import Image

    view = np.asarray(Image.fromarray(image).resize((size, size), Image.BILINEAR), dtype=np.float32) / 255.0
    panels = [view]
    for m in (early, full):
        m = (m - m.min()) / (np.ptp(m) or 1.0)
        heat = np.asarray(Image.fromarray((m * 255).astype(np.uint8)).resize((size, size), Image.BILINEAR)) / 255.0
        panels.append(0.45 * view + 0.55 * colormaps["viridis"](heat)[..., :3])
    strip = np.concatenate([np.pad(p, ((0, 0), (0, 3), (0, 0)), constant_values=1.0) for p in panels], axis=1)
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray((strip * 255).clip(0, 255).astype(np.uint8)).save(out)


class _Taps:
    """The reference agent's visual tokens and history summary token of its last forward pass (hooks)."""

    def __init__(self, model):
        self.visual: torch.Tensor | None = None
        self.history: torch.Tensor | None = None
        self._handles = [model.view_embed.register_forward_hook(self._visual),
                         model.layers[-1].register_forward_hook(self._history)]

    def _visual(self, module, inputs, output):  # the panorama is embedded last in NavAgent.forward
        self.visual = output[0].detach().clone()

    def _history(self, module, inputs, output):
        self.history = output[0, 0].detach().clone()

    def close(self) -> None:
        for h in self._handles:
            h.remove()


def _distance(a: torch.Tensor, b: torch.Tensor) -> tuple[float, float]:
    """Mean per-token L2 distance of ``a`` to ``b`` and that relative to ``b``'s mean token norm."""
    a, b = a.reshape(-1, a.shape[-1]).double(), b.reshape(-1, b.shape[-1]).double()
    d = float((a - b).norm(dim=-1).mean())
    ref = float(b.norm(dim=-1).mean())
    return round(d, 6), round(d / ref if ref else 0.0, 6)


def _evaluator(run: D.Run, world: Path):
    from ..evaluation import EvalConfig, Evaluator, MethodParams

    cfg = dict(run.report.get("config") or {})
    names = {f.name for f in fields(EvalConfig)}
    kept = {k: v for k, v in cfg.items() if k in names}
    kept.update(world_dir=str(world), params=MethodParams(**cfg.get("params", {})), limit=None, use_bank=False,
                timing=False, methods=tuple(cfg.get("methods", ())), sweeps={})
    return Evaluator(EvalConfig(**kept), progress=False)


def analyse(run: D.Run, episodes: Sequence[str], world: Path | None, out: Path, max_views: int = 3) -> tuple[dict, list[str]]:
    """The analysis of ``episodes`` at their first step: {episode id: {"deltas": [...], "attention": [...]}}
    (images under ``out/analysis/``) and notes on what could not be analysed."""
    from ..episodes import episode_seed
    from ..evaluation import MethodParams
    from ..interfaces import EpisodeStart
    from ..models.vit import VisionTransformer

    if world is None:
        return {}, ["--analysis needs the run's world (pass --world)"]
    ev = _evaluator(run, world)
    model = getattr(ev.agent, "model", None)
    if model is None or not hasattr(model, "view_embed") or not isinstance(ev.vit, VisionTransformer):
        return {}, [f"--analysis reads the reference agent's and avln ViT's internals; agent {ev.cfg.agent!r} has none"]
    items = {ev.task.start(it).episode_id: it for it in ev.items}
    results = run.report["results"]
    base = run.base
    out_rows: dict[str, dict] = {}
    notes: list[str] = []
    taps = _Taps(model)
    try:
        for eid in episodes:
            if eid not in items:
                notes.append(f"--analysis: episode {eid} is not in the run's dataset")
                continue
            item = items[eid]
            s = ev.task.start(item)
            start = EpisodeStart(**{**s.__dict__, "seed": episode_seed(ev.cfg.seed, s.episode_id)})
            taps_by: dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
            attention = []
            for r in results:
                params = MethodParams(**r["params"])
                _, observer = ev.observer(r["method"], params, online=True)
                ep = ev.env.reset(item, start)
                observer.begin(ep)
                feats, cost = observer.observe(ep)
                observer.end(ep)
                state = ev.agent.start([start])[0]
                model.logits(state, feats, ep.candidates, ep.heading, ep.elevation)
                taps_by[r["label"]] = (taps.visual, state.lang[0].detach().clone(), taps.history)
                if cost.status is not None and cost.exit_layers:
                    attention += _attention(ev, ep, r["label"], cost, out, eid, max_views)
            ref = taps_by.get(base) if base is not None else None
            deltas = []
            if ref is not None:
                for label, (vis, lang, hist) in taps_by.items():
                    if label == base:
                        continue
                    (v, vr), (l, lr), (h, hr) = _distance(vis, ref[0]), _distance(lang, ref[1]), _distance(hist, ref[2])
                    deltas.append({"label": label, "visual": v, "visual_rel": vr, "language": l, "language_rel": lr,
                                   "history": h, "history_rel": hr})
            out_rows[eid] = {"deltas": deltas, "attention": attention}
    finally:
        taps.close()
    if base is None:
        notes.append("--analysis: the run has no base, so no embedding changes against it")
    return out_rows, notes


def _attention(ev, ep, label: str, cost, out: Path, eid: str, max_views: int) -> list[dict]:
    """Attention strips of up to ``max_views`` of this step's exited views (the earliest exits first)."""
    from ..encoder import ViewStatus
    from ..models.vit import preprocess

    exited = [int(v) for v in np.flatnonzero(np.asarray(cost.status) == ViewStatus.EXITED)]
    layers = dict(zip(exited, cost.exit_layers))
    chosen = sorted(exited, key=lambda v: (layers[v], v))[:max_views]
    images = ev.panorama(ep.start.scan, ep.viewpoint)
    pre = ev.bundle.preprocess or preprocess
    rows = []
    for v in chosen:
        maps = cls_attention(ev.vit, pre(images[v:v + 1]))
        name = f"analysis/{eid}_{label}_{v}.png".replace("+", "-").replace("[", "_").replace("]", "").replace("=", "")
        attention_strip(images[v], maps[layers[v] - 1], maps[-1], out / name)
        rows.append({"label": label, "view": v, "layer": int(layers[v]), "depth": int(maps.shape[0]), "img": name})
    return rows
