"""The continuous agent: scan -> SGM subgoals -> encode their views -> policy picks one (or STOP) ->
local controller walks there. At most 25 decisions per episode, as in Sim2Sim.

The SGM runs before any image is touched, so the encoder only sees the views its subgoals fall in; the
policy reads the features of those views (a subgoal's feature is its view's feature) with the subgoal's
relative heading and distance.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..text import Tokenizer
from ..geometry import view_index_for_heading
from ..models.resnet import ResNet, ResNetConfig
from .controller import go_to
from ..encoder import ViewStatus
from .encoding import CNNBackbone, encode_panorama, panorama_array, views_to_render
from .env import Episode, WorldEnv
from .occupancy import occupancy_grid
from .policy import CrossModalPolicy, PolicyConfig, geometry_features
from .sgm import SubgoalUNet, load_sgm
from .subgoals import NMSConfig, Subgoal, nms

DEFAULT_AGENT_CHECKPOINT = Path(__file__).resolve().parent.parent / "checkpoints" / "ce_agent.pt"


@dataclass(frozen=True)
class AgentConfig:
    cnn: ResNetConfig = field(default_factory=lambda: ResNetConfig("basic", (1, 1, 1, 1), 16))
    view_size: tuple[int, int] = (64, 64)
    max_decisions: int = 25
    max_actions: int = 40  # low-level actions per decision
    max_text: int = 80
    nms: NMSConfig = field(default_factory=NMSConfig)


@dataclass
class Decision:
    subgoals: list[Subgoal]
    views: list[int]  # views holding a subgoal (the encoder's navigable views)
    sub_views: list[int]  # view of each subgoal
    features: torch.Tensor  # (K, D) feature of each subgoal's view
    geo: torch.Tensor  # (K, GEO_DIM)


@dataclass
class Trajectory:
    episode_id: str
    positions: list[np.ndarray]
    decisions: int
    actions: int
    stopped: bool
    views_encoded: int = 0
    views_cached: int = 0
    macs: int = 0  # visual encoder (its own backbone at its input size) + cache overheads
    vitb16_macs: int = 0  # the same views priced as ViT-B/16 at 224 (0 when the backbone is not a ViT)
    sgm_macs: int = 0  # subgoal module (and the CNN of its image branch, if any)
    sgm_r152_macs: int = 0  # the image branch's views priced as ResNet-152 at 480x640 (0 for a scan-only SGM)
    policy_macs: int = 0  # the cross-modal policy's own MACs over the episode (thop's, avln.policy_compute)
    #: per cache hit, in order: cosine of the served embedding and the view's own (cache off); only with a cache
    hit_fidelity: list[float] = field(default_factory=list)
    fidelity_seconds: float = 0.0  # wall time of that side pass (not part of the episode's cost)
    offnode: list[float] = field(default_factory=list)  # per decision: metres to the nearest graph node


def subgoal_geometry(subgoals: list[Subgoal], step: int) -> torch.Tensor:
    if not subgoals:
        return torch.zeros(0, 5)
    h = torch.tensor([s.rel_heading for s in subgoals], dtype=torch.float32)
    d = torch.tensor([s.distance for s in subgoals], dtype=torch.float32)
    return geometry_features(h, d, step)


@torch.no_grad()
def scan_subgoals(sgm: SubgoalUNet, env: WorldEnv, nms_cfg: NMSConfig, image: torch.Tensor | None = None) -> list[Subgoal]:
    """The SGM's subgoals at the agent's pose: laser scan -> radial occupancy grid (+ ``image``: (D, sectors)
    features for an SGM with an image branch) -> distribution -> NMS peaks."""
    ranges, headings = env.scan()
    g = occupancy_grid(ranges, headings, sgm.grid, env.config.max_range)
    logits = sgm(torch.from_numpy(g)[None], None if image is None else image[None])
    return nms(SubgoalUNet.distribution(logits)[0].numpy(), nms_cfg, sgm.grid)


def unet_macs(sgm: SubgoalUNet) -> int:
    """MACs of one forward pass of a subgoal U-Net (torch's flop counter / 2), image branch included."""
    from torch.utils.flop_counter import FlopCounterMode

    grid = torch.zeros(1, sgm.cfg.in_channels, sgm.grid.range_bins, sgm.grid.heading_bins)
    image = torch.zeros(1, sgm.cfg.image_dim, sgm.grid.heading_bins) if sgm.cfg.image_dim else None
    with FlopCounterMode(display=False) as fc, torch.no_grad():
        sgm(grid, image)
    return fc.get_total_flops() // 2


class ContinuousAgent:
    def __init__(self, sgm: SubgoalUNet, cnn: ResNet, policy: CrossModalPolicy, tokenizer: Tokenizer,
                 config: AgentConfig = AgentConfig()):
        self.sgm, self.cnn, self.policy, self.tokenizer, self.config = sgm.eval(), cnn.eval(), policy.eval(), tokenizer, config
        self.backbone = CNNBackbone(cnn, config.view_size)
        self._sgm_macs: int | None = None
        #: ``chooser(env, subgoals) -> subgoal index or -1 (STOP)`` replaces the policy when set
        #: (:mod:`avln.continuous.choosers`: the random and oracle bounds)
        self.chooser = None

    # -- perception -------------------------------------------------------------------------------
    def predict_subgoals(self, env: WorldEnv) -> list[Subgoal]:
        return scan_subgoals(self.sgm, env, self.config.nms)

    def sgm_macs(self) -> int:
        """MACs of one SGM forward pass (conv layers, via torch's flop counter / 2)."""
        if self._sgm_macs is None:
            self._sgm_macs = unet_macs(self.sgm)
        return self._sgm_macs

    def observe(self, env: WorldEnv, encoder, step: int, traj: Trajectory | None = None) -> Decision:
        """Subgoals, their views rendered and encoded by ``encoder``; updates the trajectory's compute."""
        subgoals = self.predict_subgoals(env)
        sub_views = [view_index_for_heading(env.heading + s.rel_heading) for s in subgoals]
        res = encode_views(env, encoder, sub_views, self.config.view_size, traj)
        if traj is not None:
            traj.sgm_macs += self.sgm_macs()
        feats = res.features[sub_views] if sub_views else torch.zeros(0, self.backbone.embed_dim)
        return Decision(subgoals, sorted(set(sub_views)), sub_views, feats, subgoal_geometry(subgoals, step))

    def encode_text(self, text: str) -> torch.Tensor:
        return torch.tensor([self.tokenizer.encode(text, self.config.max_text)])

    # -- acting -----------------------------------------------------------------------------------
    @torch.no_grad()
    def run_episode(self, env: WorldEnv, episode: Episode, encoder) -> Trajectory:
        env.reset(episode)
        encoder.reset_episode()
        if self.chooser is not None:
            self.chooser.begin(episode.episode_id)
        text = self.encode_text(episode.instruction)
        state = self.policy.initial_state(1)
        traj = Trajectory(episode.episode_id, [env.position], 0, 0, False)
        from ..policy_compute import PolicyCounter

        with PolicyCounter([self.policy]) as policy_macs:
            self._decide(env, encoder, text, state, traj)
        traj.policy_macs = policy_macs.take().paper
        return traj

    def _decide(self, env: WorldEnv, encoder, text: torch.Tensor, state: torch.Tensor, traj: Trajectory) -> Trajectory:
        """The episode's decisions (:meth:`run_episode`), until STOP or the decision limit."""
        for step in range(self.config.max_decisions):
            dec = self.observe(env, encoder, step, traj)
            self.last_decision = dec  # for privileged reference policies (evaluate's oracle)
            traj.decisions += 1
            k = len(dec.subgoals)
            vis = dec.features[None] if k else torch.zeros(1, 1, self.backbone.embed_dim)
            geo = dec.geo[None] if k else torch.zeros(1, 1, 5)
            mask = torch.ones(1, max(k, 1), dtype=torch.bool) if k else torch.zeros(1, 1, dtype=torch.bool)
            if self.chooser is not None:  # a reference chooser instead of the policy (evaluate's bounds)
                choice = self.chooser(env, dec.subgoals) + 1
            else:
                logits, state = self.policy(text, state, vis, geo, mask, step)
                choice = int(logits[0].argmax())
            if choice == 0:
                traj.stopped = True
                break
            target = dec.subgoals[choice - 1].position(env.position, env.heading)
            app = go_to(env, target, self.config.max_actions)
            traj.actions += app.actions
            traj.positions += app.positions
        return traj

    # -- persistence ------------------------------------------------------------------------------
    def save(self, path: str | Path, extra: dict | None = None) -> None:
        cfg = asdict(self.config)
        torch.save({"config": cfg, "cnn": self.cnn.state_dict(), "policy": self.policy.state_dict(),
                    "policy_config": self.policy.cfg.to_dict(), "tokenizer": self.tokenizer.state_dict(),
                    "extra": extra or {}}, path)


def encode_views(env: WorldEnv, encoder, sub_views: list[int], view_size: tuple[int, int],
                 traj: Trajectory | None = None, images: dict[int, np.ndarray] | None = None):
    """Render the views ``encoder``'s method needs (all 36 for ``base``, else the subgoal views; those already
    in ``images`` are not rendered again), encode them with ``sub_views`` as the navigable views, and add
    the compute to ``traj``: views encoded / cached, MACs of the backbone (and as ViT-B/16 at 224 for a
    ViT), and what each cache hit served (an untimed side pass). Both continuous agents perceive this way."""
    from ..compute import ViTCost
    from ..models.vit import VIT_B16_CONFIG

    views = sorted(set(sub_views))
    render = views_to_render(encoder_method(encoder), views)
    images = {} if images is None else images
    todo = [v for v in render if v not in images]
    if todo:
        images.update(zip(todo, env.render_views(todo)))
    shown = {v: images[v] for v in render}
    if not render:  # no subgoal: nothing is rendered or encoded (the cache cannot hash zero views)
        from ..encoder import PanoramaResult

        return PanoramaResult(torch.zeros(36, encoder.backbone.embed_dim), np.full(36, int(ViewStatus.MASKED)),
                              np.zeros(36, np.int64), np.ones(36, np.float32), 0)
    res = encode_panorama(encoder, shown, views, view_size)
    if traj is not None:
        counts = res.counts()
        traj.views_encoded += counts["full"] + counts["exited"]
        traj.views_cached += counts["cached"]
        traj.macs += encoder.macs(res)
        if isinstance(encoder.cost, ViTCost):
            traj.vitb16_macs += res.macs(ViTCost.from_config(VIT_B16_CONFIG))
        if getattr(encoder, "cache", None) is not None and counts["cached"]:
            # untimed side pass, after the encode (its MACs and seconds never see it): what each hit served
            t0 = time.perf_counter()
            hits = np.flatnonzero(res.status == ViewStatus.CACHED)
            fid = encoder.served_fidelity(res, panorama_array(shown, view_size))
            traj.hit_fidelity += [float(f) for f in fid[hits]]
            traj.fidelity_seconds += time.perf_counter() - t0
    return res


def encoder_method(encoder) -> str:
    return getattr(encoder, "method", "sgm")


def load_agent(path: str | Path = DEFAULT_AGENT_CHECKPOINT, sgm_path: str | Path | None = None) -> ContinuousAgent:
    from .train_sgm import DEFAULT_CHECKPOINT

    from ..weights_io import load_torch_file

    ck = load_torch_file(path, what="continuous agent checkpoint")
    c = ck["config"]
    cfg = AgentConfig(ResNetConfig(c["cnn"]["block"], tuple(c["cnn"]["layers"]), c["cnn"]["base_width"], c["cnn"]["num_classes"]),
                      tuple(c["view_size"]), c["max_decisions"], c["max_actions"], c["max_text"], NMSConfig(**c["nms"]))
    cnn = ResNet(cfg.cnn)
    cnn.load_state_dict(ck["cnn"])
    policy = CrossModalPolicy(PolicyConfig(**ck["policy_config"]))
    policy.load_state_dict(ck["policy"])
    agent = ContinuousAgent(load_sgm(sgm_path or DEFAULT_CHECKPOINT), cnn, policy, Tokenizer.from_state_dict(ck["tokenizer"]), cfg)
    agent.extra = ck.get("extra", {})  # type: ignore[attr-defined]
    return agent


