"""Remote object grounding for REVERIE- / SOON-style tasks: which visible object the instruction names.

When a navigation agent stops, :class:`GroundedAgent` scores the :class:`~avln.interfaces.ObjectCandidate`s
the harness lists there and names the best in its ``Stop(object_id=...)``. The score comes from a small
:class:`GroundingHead` over what the agent already has, so grounding costs no extra backbone compute: the
agent's frozen language states (``state.lang``, as its own encoder made them) and, per object, the feature
of the view the object lies in (a zero row when the adaptive encoder masked that view, the early layer's
feature when it exited, the served one when cached) plus the object's box, distance and view row. No crop
is encoded, so nothing here needs pricing or the mechanisms.

A head is trained per agent (``avln train grounding``; minutes on one core) on frozen agent states and
full-depth view features of the train split's goal viewpoints, with view features dropped at random so
it learns to fall back on the box when the target's view is missing; it ships beside the agent's
checkpoint as ``<checkpoint stem>_grounding.pt`` (agent-only weights: the ViT is shared).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .geometry import NUM_HEADINGS, NUM_VIEWS
from .errors import DataError
from .interfaces import Action, EpisodeStart, ObjectCandidate, StepObservation, Stop

#: per-object geometry: box (x0, y0, x1, y1), centre (2), area, distance / 3 m, view row one-hot (3)
GEOM_DIM = 11
FORMAT = "avln-grounding-1"


def object_geometry(objects: Sequence[ObjectCandidate]) -> np.ndarray:
    """(K, GEOM_DIM) float32 geometry of each candidate (a missing box counts as the whole view)."""
    out = np.zeros((len(objects), GEOM_DIM), np.float32)
    for i, o in enumerate(objects):
        x0, y0, x1, y1 = o.box if o.box is not None else (0.0, 0.0, 1.0, 1.0)
        d = 3.0 if o.distance is None else float(o.distance)
        out[i, :8] = (x0, y0, x1, y1, (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) * (y1 - y0), d / 3.0)
        out[i, 8 + int(o.view_index) // NUM_HEADINGS] = 1.0
    return out


def object_views(features: np.ndarray, objects: Sequence[ObjectCandidate]) -> np.ndarray:
    """(K, D) the feature of the view each candidate lies in (zeros where the encoder left it out)."""
    feats = np.asarray(features, np.float32)
    if feats.shape[0] != NUM_VIEWS:
        raise ValueError(f"expected ({NUM_VIEWS}, D) view features, got {feats.shape}")
    return feats[[int(o.view_index) for o in objects]] if objects else np.zeros((0, feats.shape[1]), np.float32)


@dataclass
class GroundingConfig:
    lang_dim: int = 128
    img_dim: int = 192
    hidden: int = 64
    dropout: float = 0.1


class GroundingHead(nn.Module):
    """Scores object candidates against an instruction: each object's token (view feature or a learned
    "missing" vector, plus its geometry) attends over the language states; an MLP scores the token with
    what it read."""

    def __init__(self, cfg: GroundingConfig):
        super().__init__()
        self.cfg = cfg
        h = cfg.hidden
        self.view = nn.Sequential(nn.Linear(cfg.img_dim, h), nn.LayerNorm(h))
        self.missing = nn.Parameter(torch.zeros(h))
        self.geom = nn.Sequential(nn.Linear(GEOM_DIM, h), nn.LayerNorm(h))
        self.lang = nn.Sequential(nn.Linear(cfg.lang_dim, h), nn.LayerNorm(h))
        self.q, self.k = nn.Linear(h, h), nn.Linear(h, h)
        self.drop = nn.Dropout(cfg.dropout)
        self.score = nn.Sequential(nn.Linear(3 * h, h), nn.GELU(), nn.Dropout(cfg.dropout), nn.Linear(h, 1))

    def forward(self, lang: Tensor, lang_pad: Tensor, view: Tensor, geom: Tensor, mask: Tensor) -> Tensor:
        """``lang`` (B, L, Hl), ``lang_pad`` (B, L) True = padding, ``view`` (B, K, D), ``geom`` (B, K, G),
        ``mask`` (B, K) True = a real candidate -> logits (B, K), -inf on padding."""
        missing = (view == 0).all(-1, keepdim=True)
        o = torch.where(missing, self.missing, self.view(view)) + self.geom(geom)
        o = self.drop(o)
        l = self.lang(lang)
        att = (self.q(o) @ self.k(l).transpose(1, 2)) / math.sqrt(o.shape[-1])
        att = att.masked_fill(lang_pad[:, None, :], -math.inf).softmax(-1)
        c = att @ l
        logits = self.score(torch.cat([o, c, o * c], -1)).squeeze(-1)
        return logits.masked_fill(~mask, -math.inf)

    @torch.no_grad()
    def choose(self, lang: Tensor, lang_pad: Tensor, features: np.ndarray, objects: Sequence[ObjectCandidate]) -> int:
        """Index of the best of ``objects`` for one episode (``lang`` (1, L, H))."""
        was = self.training
        self.eval()
        try:
            view = torch.from_numpy(object_views(features, objects))[None]
            geom = torch.from_numpy(object_geometry(objects))[None]
            mask = torch.ones(1, len(objects), dtype=torch.bool)
            return int(self(lang.float().cpu(), lang_pad.cpu(), view, geom, mask)[0].argmax())
        finally:
            self.train(was)


class GroundedAgent:
    """Any agent whose episode states carry ``lang`` / ``lang_pad`` (the reference and DUET-like agents),
    naming an object when it stops. Without a head it names the candidate with the largest box (a
    baseline that reads no language).

    ``stop_at_limit``: the episode's last decision is a stop wherever the agent is, as DUET's REVERIE and
    SOON agents end at their step limit (they name the object at the last node they observed); otherwise
    an episode cut by the limit ends on a move and names nothing."""

    def __init__(self, inner, head: GroundingHead | None = None, stop_at_limit: bool = True):
        self.inner, self.head, self.stop_at_limit = inner, head, stop_at_limit
        self._limits: dict[int, int] = {}  # id(state) -> the episode's step limit

    def start(self, episodes: Sequence[EpisodeStart]) -> list[Any]:
        states = self.inner.start(episodes)
        for s, e in zip(states, episodes):
            self._limits[id(s)] = int(e.max_steps)
        return states

    def act(self, states: Sequence[Any], observations: Sequence[StepObservation]) -> list[Action]:
        actions = list(self.inner.act(states, observations))
        for i, (a, s, o) in enumerate(zip(actions, states, observations)):
            last = self.stop_at_limit and o.step >= self._limits.get(id(s), 1 << 30) - 1
            if last and not isinstance(a, Stop):
                a = actions[i] = Stop()
            if isinstance(a, Stop):
                self._limits.pop(id(s), None)
                if a.object_id is None and o.objects:
                    actions[i] = Stop(object_id=o.objects[self.pick(s, o)].object_id)
        return actions

    def pick(self, state, obs: StepObservation) -> int:
        if self.head is None:
            area = object_geometry(obs.objects)[:, 6]
            return int(np.argmax(area))
        return self.head.choose(state.lang, state.lang_pad, obs.features, obs.objects)


# ------------------------------------------------------------------ weights


def head_path(agent: str, checkpoint: str | None) -> Path:
    """Where an agent's head lives: beside its checkpoint (``<stem>_grounding.pt``; a bare packaged name such
    as ``reference_reverie_soon`` resolves to the packaged file), or beside the packaged checkpoint of a
    built-in agent."""
    if checkpoint is not None:
        from .agent.checkpoint import resolve_checkpoint

        p = resolve_checkpoint(checkpoint)  # a bare name of a packaged checkpoint: beside that file
        return p.with_name(f"{p.stem}_grounding.pt")
    from importlib import resources

    return Path(str(resources.files("avln") / "checkpoints" / f"{agent}_grounding.pt"))


def save_head(path: str | Path, head: GroundingHead, meta: dict) -> Path:
    from .atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        plain = json.loads(json.dumps(dict(meta), default=str))  # plain types: loads without a full unpickle
        torch.save({"format": FORMAT, "config": asdict(head.cfg), "state": head.state_dict(), "meta": plain}, tmp)
    path.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")
    return path


def load_head(path: str | Path) -> tuple[GroundingHead, dict]:
    from .weights_io import load_torch_file

    state = load_torch_file(path, what="grounding head")
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise DataError(f"{path} is not a grounding head ({FORMAT}); train one with `avln train grounding`")
    head = GroundingHead(GroundingConfig(**state["config"]))
    head.load_state_dict(state["state"])
    return head.eval(), dict(state.get("meta", {}))


def grounded(agent, spec: str, checkpoint: str | None) -> tuple[GroundedAgent, dict]:
    """``agent`` with its head (see :func:`head_path`), or with the largest-box baseline when none exists;
    the second value says which, for the report."""
    path = head_path(spec, checkpoint)
    if not path.is_file():
        return GroundedAgent(agent), {"head": None, "rule": "largest box (no grounding head at " + str(path) + ")"}
    head, meta = load_head(path)
    return GroundedAgent(agent, head), {"head": str(path), **{k: meta[k] for k in ("recipe", "train_seconds",
                                                                                   "accuracy") if k in meta}}


# ------------------------------------------------------------------ training


@dataclass
class GroundingTrainConfig:
    """Recipe of a head: frozen agent states and full-depth view features at every goal viewpoint of the
    train split's REVERIE and SOON items."""

    world: str
    agent: str = "reference"
    checkpoint: str | None = None
    datasets: tuple[str, ...] = ("reverie", "soon")
    epochs: int = 40
    batch: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    #: chance of zeroing an object's view feature in training (what a masked view looks like at evaluation)
    view_drop: float = 0.3
    #: splits whose goal viewpoints are encoded: train to fit, the rest to report accuracy on (val_unseen's
    #: held-out houses cost as many panoramas again; the navigation runs measure grounding there)
    splits: tuple[str, ...] = ("train", "val_seen")
    hidden: int = 64
    seed: int = 0
    extra: dict = field(default_factory=dict)


@dataclass
class Samples:
    text: list[int]  # index into texts
    views: list[np.ndarray]  # (K, D)
    geoms: list[np.ndarray]  # (K, G)
    target: list[int]


def _samples(items, split_objects, features, texts: dict[str, int]) -> Samples:
    out = Samples([], [], [], [])
    for it in items:
        for vp in it.extra.get("end_panos", ()):
            objs = split_objects(it.scan, vp)
            ids = [o.object_id for o in objs]
            if str(it.obj_id) not in ids:
                continue
            out.text.append(texts.setdefault(it.instruction, len(texts)))
            out.views.append(object_views(features(it.scan, vp), objs))
            out.geoms.append(object_geometry(objs))
            out.target.append(ids.index(str(it.obj_id)))
    return out


def _batch(s: Samples, idx: Sequence[int], lang: Tensor, pad: Tensor, drop: float, rng: np.random.Generator | None):
    k = max(1, max(s.views[i].shape[0] for i in idx))
    d = s.views[idx[0]].shape[1]
    view = np.zeros((len(idx), k, d), np.float32)
    geom = np.zeros((len(idx), k, GEOM_DIM), np.float32)
    mask = np.zeros((len(idx), k), bool)
    for j, i in enumerate(idx):
        n = s.views[i].shape[0]
        view[j, :n], geom[j, :n], mask[j, :n] = s.views[i], s.geoms[i], True
        if rng is not None and drop > 0:
            view[j, :n][rng.random(n) < drop] = 0.0
    t = torch.as_tensor([s.text[i] for i in idx])
    return (lang[t], pad[t], torch.from_numpy(view), torch.from_numpy(geom), torch.from_numpy(mask),
            torch.as_tensor([s.target[i] for i in idx]))


def _accuracy(head: GroundingHead, s: Samples, lang: Tensor, pad: Tensor) -> float:
    if not s.target:
        return math.nan
    head.eval()
    right = 0
    with torch.no_grad():
        for lo in range(0, len(s.target), 256):
            idx = list(range(lo, min(lo + 256, len(s.target))))
            *x, y = _batch(s, idx, lang, pad, 0.0, None)
            right += int((head(*x).argmax(-1) == y).sum())
    return right / len(s.target)


def train_head(cfg: GroundingTrainConfig, out: str | Path | None = None, progress: bool = True, features=None,
               bundle=None) -> tuple[GroundingHead, dict]:
    """Train a head for ``cfg.agent`` (see :class:`GroundingTrainConfig`); writes it to ``out`` (default:
    :func:`head_path`) with its recipe, time and accuracies (picking the target at a goal viewpoint, per
    split, and on the last split with every view feature zeroed: what the box alone gives)."""
    from .agents import load_agent
    from .bank import extract_features
    from .datasets import load_dataset
    from .interfaces import AgentContext
    from .world.objects import object_source
    from .world.store import PanoramaStore

    t0 = time.perf_counter()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    bundle = bundle or load_agent(cfg.agent, AgentContext(cfg.world, cfg.checkpoint))
    objects = object_source(cfg.world)
    splits = {s: [it for d in cfg.datasets for it in load_dataset(d, s, cfg.world)] for s in cfg.splits}
    if features is None:  # ``features(scan, vp) -> (36, D)`` full depth; e.g. an evaluation's feature bank
        keys = sorted({(it.scan, vp) for items in splits.values() for it in items
                       for vp in it.extra.get("end_panos", ())})
        features = extract_features(bundle.backbone, PanoramaStore(cfg.world), keys, desc="goal viewpoints")
    texts: dict[str, int] = {}
    data = {s: _samples(items, objects, features, texts) for s, items in splits.items()}
    feat_s = time.perf_counter() - t0
    # the agent's frozen language states, one per distinct text
    order = sorted(texts, key=texts.get)
    states = bundle.agent.start([EpisodeStart(str(i), "", "", 0.0, instruction=t) for i, t in enumerate(order)])
    length = max(s.lang.shape[1] for s in states)
    lang = torch.zeros(len(states), length, states[0].lang.shape[2])
    pad = torch.ones(len(states), length, dtype=torch.bool)
    for i, s in enumerate(states):
        lang[i, : s.lang.shape[1]] = s.lang[0].float().cpu()
        pad[i, : s.lang.shape[1]] = s.lang_pad[0].cpu()
    head = GroundingHead(GroundingConfig(lang_dim=lang.shape[2], img_dim=bundle.backbone.embed_dim, hidden=cfg.hidden))
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    train = data["train"]
    n = len(train.target)
    if n == 0:
        raise DataError(f"no grounding samples in the train split of {cfg.datasets} in {cfg.world}")
    steps = cfg.epochs * math.ceil(n / cfg.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=steps)
    t1 = time.perf_counter()
    for epoch in range(cfg.epochs):
        head.train()
        perm = rng.permutation(n)
        total = 0.0
        for lo in range(0, n, cfg.batch):
            *x, y = _batch(train, perm[lo: lo + cfg.batch].tolist(), lang, pad, cfg.view_drop, rng)
            loss = F.cross_entropy(head(*x), y)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(y)
        if progress and (epoch % 10 == 9 or epoch == cfg.epochs - 1):
            print(f"epoch {epoch + 1}: loss {total / n:.3f}, val_seen acc {_accuracy(head, data['val_seen'], lang, pad):.3f}")
    train_s = time.perf_counter() - t1
    held = data["val_unseen" if "val_unseen" in data else "val_seen"]
    blind = Samples(held.text, [np.zeros_like(v) for v in held.views], held.geoms, held.target)
    chance = {s: float(np.mean([1.0 / len(v) for v in d.views])) if d.target else math.nan for s, d in data.items()}
    accuracy = {**{s: _accuracy(head, d, lang, pad) for s, d in data.items()},
                ("val_unseen" if "val_unseen" in data else "val_seen") + "_all_views_masked": _accuracy(head, blind, lang, pad)}
    meta = {"format": FORMAT, "agent": cfg.agent, "checkpoint": cfg.checkpoint, "recipe": asdict(cfg),
            "samples": {s: len(d.target) for s, d in data.items()}, "texts": len(texts),
            "accuracy": accuracy, "chance": chance, "feature_seconds": round(feat_s, 1),
            "train_seconds": round(train_s, 1), "threads": torch.get_num_threads(), "torch": torch.__version__,
            "params": sum(p.numel() for p in head.parameters())}
    path = Path(out) if out is not None else head_path(cfg.agent, cfg.checkpoint)
    save_head(path, head.eval(), meta)
    return head, meta


def add_arguments(p) -> None:
    """``avln train grounding``."""
    d = GroundingTrainConfig(world="")
    p.add_argument("--world", required=True, help="embedded world with object sidecars and reverie/soon tasks")
    p.add_argument("--agent", default=d.agent, help="reference, duet or package.module:factory")
    p.add_argument("--checkpoint", default=None, help="the agent's checkpoint (default: the packaged one)")
    p.add_argument("--out", default=None, help="head file (default: beside the checkpoint, <stem>_grounding.pt)")
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--view-drop", type=float, default=d.view_drop)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=None)


def run(args) -> int:
    import sys

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = GroundingTrainConfig(world=args.world, agent=args.agent, checkpoint=args.checkpoint, epochs=args.epochs,
                               view_drop=args.view_drop, seed=args.seed, extra={"command": " ".join(sys.argv)})
    _, meta = train_head(cfg, out=args.out)
    print(json.dumps({k: meta[k] for k in ("accuracy", "chance", "samples", "train_seconds", "feature_seconds")}))
    return 0
