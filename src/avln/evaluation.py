"""The evaluation harness: run a trained agent with each input-adaptive method and measure what it costs
in navigation quality and saves in compute.

Data flows one way: dataset item -> environment (graph) -> panorama images (store, optionally corrupted)
-> adaptive encoder -> agent -> metrics. Methods are named by the mechanisms they switch on:
``base``, ``mue`` (plain MuE, one threshold), ``kext``, ``thresholds`` (rank-dependent exit), ``lsh``,
``tome`` (token merging inside the ViT), the two peers ``nav-only`` (k-extension at k = 0) and ``random-k``
(k-extension's view count, drawn at random), any ``+``-combination of them, and ``all``
(= kext+thresholds+lsh). Batch size 1; step limits come from the task (15 for R2R, as HAMT).
"""

from __future__ import annotations

import copy
import itertools
import json
import math
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable, Sequence

import numpy as np
import torch
from tqdm import tqdm

from .compute import ViTCost
from .encoder import AdaptiveConfig, AdaptivePanoramaEncoder, ViewStatus
from .episodes import (EncoderObserver, EpisodeRecord, GraphEnv, ImageTransform, record_from_row, record_to_row,
                       run_episodes, total_cache_stats)
from .geometry import navigable_views
from .errors import DataError
from .mechanisms.early_exit import ExitConfig
from .mechanisms.kext import KExtConfig
from .mechanisms.lsh import DEFAULT_PRESET, LSHConfig
from .mechanisms.tome import ToMeConfig
from .metrics import PERCENT_METRICS, aggregate
from .models.vit import VIT_B16_CONFIG
from .tasks import task_for

if TYPE_CHECKING:
    from .distributed import Group
    from .plots import SRComputePlot
    from .resume import EpisodeLog as ResumeLog

MECHANISMS = ("kext", "thresholds", "lsh", "mue", "tome", "nav-only", "random-k")
#: the view selections: which views are encoded at all. At most one per method: ``nav-only`` is
#: k-extension at k = 0 (only navigable views; the pre-filter of NAP, "Walk and Read Less", 2025) and
#: ``random-k`` keeps as many views as k-extension at k, at random among the non-navigable ones (the
#: ``random`` k-extension mode, seeded): exact equivalents of ``kext`` with those settings (tested), as
#: methods of their own so that reports and sweeps name them
VIEW_SELECTIONS = ("kext", "nav-only", "random-k")
#: combinations refused because they would be another method under a new name: nav-only keeps navigable
#: views only, and the rank exits and the cache never touch a navigable view (they run in full, fresh)
NO_OP_COMBINATIONS = {"thresholds": "the rank thresholds exit non-navigable views only (navigable views run "
                                    "in full)",
                      "lsh": "the cache serves non-navigable views only (navigable views are always fresh)"}
PAPER_METHODS = ("base", "mue", "kext", "kext+lsh", "kext+thresholds", "all")
#: every non-empty combination of the three mechanisms, for the ablation table
COMBINATIONS = ("kext", "thresholds", "lsh", "kext+thresholds", "kext+lsh", "thresholds+lsh", "all")


@dataclass(frozen=True)
class MethodParams:
    """Knobs of the mechanisms; a sweep varies one or more of them."""

    k: int = 4
    kext_mode: str = "index"
    aggressiveness: float = 9e-4
    #: the LSH cache's design (``avln.mechanisms.lsh.PRESETS``: ``honest``, the default, or ``paper``); the
    #: threshold, metric and bits below override the design's own where not None
    lsh_cache: str = DEFAULT_PRESET
    lsh_threshold: float | None = None
    lsh_metric: str | None = None
    lsh_bits: int | None = None
    mue_threshold: float = 0.99
    #: ToMe tokens merged per block (methods with ``tome``); see :class:`avln.mechanisms.tome.ToMeConfig`
    #: for the default (r = 4 on the reference ViT-Tiny/112's 49 patches = ToMe's r = 16 on ViT-B/16's 196)
    tome_r: int = ToMeConfig().r
    #: whose semantics the mechanisms follow: ``avln`` (avln's designs) or ``reference`` (the paper's
    #: reference code: :mod:`avln.reference_encoder`; its cache, skipped-view feature, unrounded thresholds,
    #: panorama-level MuE and accounting)
    fidelity: str = "avln"


FIDELITIES = ("avln", "reference")


def method_mechanisms(name: str) -> set[str]:
    parts = {p.strip() for p in name.split("+") if p.strip()}
    if parts == {"base"}:
        return set()
    if "all" in parts:
        parts = (parts - {"all"}) | {"kext", "thresholds", "lsh"}
    bad = parts - set(MECHANISMS)
    from .errors import DataError  # a method name is user input (``avln eval --methods``)

    if bad or not parts:
        raise DataError(f"unknown method {name!r}: use base, all or '+'-joined {MECHANISMS}")
    if {"mue", "thresholds"} <= parts:
        raise DataError(f"method {name!r}: 'mue' and 'thresholds' are two exit rules; pick one")
    selections = sorted(parts & set(VIEW_SELECTIONS))
    if len(selections) > 1:
        raise DataError(f"method {name!r}: {' and '.join(selections)} are view selections ('all' includes kext); "
                        "pick one")
    if "nav-only" in parts:
        for mech, why in NO_OP_COMBINATIONS.items():
            if mech in parts:
                raise DataError(f"method {name!r} would be nav-only under another name: {why}, and nav-only "
                                "keeps no other view (use nav-only, nav-only+mue or nav-only+tome)")
    return parts


def method_config(name: str, p: MethodParams) -> AdaptiveConfig:
    parts = method_mechanisms(name)
    kext = None
    if "kext" in parts:
        kext = KExtConfig(p.k, p.kext_mode)
    elif "nav-only" in parts:
        kext = KExtConfig(0, "index")
    elif "random-k" in parts:
        kext = KExtConfig(p.k, "random")
    exit_cfg = None
    if "thresholds" in parts:
        exit_cfg = ExitConfig(mode="rank", aggressiveness=p.aggressiveness)
    elif "mue" in parts:
        exit_cfg = ExitConfig(mode="uniform", threshold=p.mue_threshold)
    lsh = (LSHConfig.preset(p.lsh_cache, bits=p.lsh_bits, threshold=p.lsh_threshold, metric=p.lsh_metric)
           if "lsh" in parts else None)
    tome = ToMeConfig(p.tome_r) if "tome" in parts else None
    return AdaptiveConfig(kext=kext, exit=exit_cfg, lsh=lsh, tome=tome)


def relevant_params(name: str) -> tuple[str, ...]:
    """Which MethodParams fields a method depends on (what a sweep should vary for it)."""
    parts = method_mechanisms(name)
    out = []
    if parts & {"kext", "random-k"}:
        out.append("k")
    if "thresholds" in parts:
        out.append("aggressiveness")
    if "mue" in parts:
        out.append("mue_threshold")
    if "lsh" in parts:
        out += ["lsh_cache", "lsh_threshold", "lsh_metric"]
    if "tome" in parts:
        out.append("tome_r")
    out.append("fidelity")  # every method, base too: the reference counts compute its own way
    return tuple(out)


def expand_runs(methods: Sequence[str], base: MethodParams, sweeps: dict[str, Sequence]) -> list[tuple[str, MethodParams]]:
    """(method, params) rows: each method crossed with the sweep values of the parameters it uses."""
    runs: list[tuple[str, MethodParams]] = []
    for m in methods:
        axes = [(f, sweeps[f]) for f in relevant_params(m) if f in sweeps and len(sweeps[f]) > 0]
        if not axes:
            runs.append((m, base))
            continue
        for values in itertools.product(*[v for _, v in axes]):
            runs.append((m, replace(base, **{f: v for (f, _), v in zip(axes, values)})))
    return list(dict.fromkeys(runs))


def run_label(name: str, params: MethodParams, swept: Iterable[str]) -> str:
    rel = [f for f in relevant_params(name) if f in set(swept)]
    return name if not rel else name + "[" + ",".join(f"{f}={getattr(params, f)}" for f in rel) + "]"


@dataclass
class EvalConfig:
    world_dir: str
    split: str = "val_unseen"
    dataset: str = "r2r"
    methods: tuple[str, ...] = PAPER_METHODS
    params: MethodParams = field(default_factory=MethodParams)
    sweeps: dict[str, tuple] = field(default_factory=dict)
    max_steps: int | None = None  # None: the task's own limit (15 for R2R, 30 for R2R-Back)
    limit: int | None = None  # first N instructions (None: all)
    use_bank: bool = True  # replay exits from a feature bank (exact; no wall time) where possible
    timing: bool = False  # also run online (real encoder) to measure wall time
    checkpoint: str | None = None
    seed: int = 0
    agent: str = "reference"  # registry name or package.module:factory (see avln.agents)
    source: str = "world"  # panorama source (see avln.sources.open_source)
    agent_options: dict[str, str] = field(default_factory=dict)
    source_options: dict[str, str] = field(default_factory=dict)
    #: CPU runtime of the backbone's blocks (:mod:`avln.backends`; ``avln eval --backend``); eager = PyTorch
    backend: str = "eager"
    #: where the encoder, bank and agent run (``--device``, :mod:`avln.device`): cpu, cuda, cuda:N or auto
    device: str = "cpu"


#: one episode's record (``avln.episodes.EpisodeRecord``); the name the harness used before
EpisodeLog = EpisodeRecord


def _vitb16_cost() -> ViTCost:
    return ViTCost.from_config(VIT_B16_CONFIG)


def summarise(logs: Sequence[EpisodeRecord], encoder: AdaptivePanoramaEncoder | None, timed: bool) -> dict:
    """Per-method aggregate: navigation metrics, compute per trajectory, view accounting, cache stats."""
    out = aggregate([l.metrics for l in logs])
    for k in PERCENT_METRICS:
        if k in out:
            out[k] *= 100.0
    panos = sum(l.panoramas for l in logs)
    out.update(
        episodes=len(logs),
        panoramas_per_trajectory=panos / len(logs),
        # SR's binomial standard error in points: std (ddof 0) of 0/1 successes = sqrt(p(1-p)), over sqrt(n)
        SR_se=100.0 * float(np.std([l.metrics["SR"] for l in logs])) / math.sqrt(len(logs)),
        GMACs=float(np.mean([l.macs_paper for l in logs])) / 1e9,
        GMACs_full=float(np.mean([l.macs_full for l in logs])) / 1e9,
        GFLOPs=float(np.mean([l.flops for l in logs])) / 1e9,
        GMACs_vit_b16_equiv=float(np.mean([l.vitb16_macs_paper for l in logs])) / 1e9,
        # the agent's own policy per trajectory (same convention as GMACs, which is the encoder's alone)
        GMACs_agent=float(np.mean([l.macs_agent for l in logs])) / 1e9,
        # the reference's extra panorama after STOP (fidelity "reference" only; 0 otherwise), kept apart so it
        # cannot inflate a reduction unnoticed: the reference's own per-trajectory count adds it
        GMACs_after_stop=float(np.mean([l.after_stop_macs_paper for l in logs])) / 1e9,
        GMACs_vit_b16_equiv_with_stop=float(np.mean([l.vitb16_macs_paper + l.after_stop_vitb16_macs_paper
                                                     for l in logs])) / 1e9,
        views_per_step={k: sum(l.views[k] for l in logs) / panos for k in logs[0].views},
        mean_exit_layer=float(np.mean(sum((l.exit_layers for l in logs), []))) if any(l.exit_layers for l in logs) else None,
        # views whose encoder input / output held a NaN or Inf: a run with any is not to be trusted as it is
        nonfinite_views={"inputs": sum(l.nonfinite_inputs for l in logs),
                         "outputs": sum(l.nonfinite_outputs for l in logs)},
    )
    cache = None if encoder is None else encoder.cache
    if cache is not None:
        # summed from the records where they carry them (records a resumed run read back, or other ranks
        # ran, never passed through this encoder), else the encoder's own run totals
        per_episode = [l.cache_stats for l in logs]
        stats = (total_cache_stats(per_episode) if all(st is not None for st in per_episode)
                 else {"lookups": cache.stats.lookups, "hits": cache.stats.hits,
                       "evictions": cache.stats.evictions, "peak_bytes": cache.stats.peak_bytes})
    out["cache"] = None if cache is None else {
        "hit_rate": stats["hits"] / stats["lookups"] if stats["lookups"] else 0.0, "lookups": stats["lookups"],
        "hits": stats["hits"], "evictions": stats["evictions"], "peak_bytes": stats["peak_bytes"],
        "max_bytes": cache.config.max_bytes, **hit_fidelity(logs),
    }
    out["GMACs_total"] = out["GMACs"] + out["GMACs_agent"]
    out["wall_ms_per_step"] = (
        1000.0 * sum(l.encoder_seconds + l.agent_seconds for l in logs) / panos if timed else None
    )
    out["encoder_ms_per_step"] = 1000.0 * sum(l.encoder_seconds for l in logs) / panos if timed else None
    return out


def warn_nonfinite(label: str, counts: dict[str, int]) -> None:
    """One stderr line when a method's encoder saw or produced NaN / Inf views (the counts are in the
    report as ``nonfinite_views``): such features reach the agent, so its SR is not the method's."""
    if counts["inputs"] or counts["outputs"]:
        print(f"avln: warning: {label}: {counts['inputs']} views with NaN/Inf encoder input and {counts['outputs']} "
              "with NaN/Inf features reached the agent (nonfinite_views in the report); check the images, the "
              "preprocessing or the feature file", file=sys.stderr)


def hit_fidelity(logs: Sequence[EpisodeRecord]) -> dict:
    """What the cache served, over every hit of ``logs``: median and 10th percentile of the cosine between a
    served embedding and the view's own, the share of hits at >= 0.9, and the share of each provenance
    (:data:`avln.episodes.HIT_PROVENANCE`). A hit rate alone cannot tell a repeat from a wrong view; these can.
    Values are None when no hit was measured."""
    from .episodes import HIT_PROVENANCE

    fid = np.array([f for l in logs for f in l.hit_fidelity], dtype=np.float64)
    prov = [p for l in logs for p in l.hit_provenance]
    n = len(fid)
    out: dict = {"fidelity_hits": n,
                 "fidelity_median": float(np.median(fid)) if n else None,
                 "fidelity_p10": float(np.percentile(fid, 10)) if n else None,
                 "share_fidelity_ge_0.9": float((fid >= 0.9).mean()) if n else None}
    for name in HIT_PROVENANCE:
        out[f"share_{name}"] = prov.count(name) / len(prov) if prov else None
    return out


class Evaluator:
    """Loads the dataset, the agent (and what feeds it), the panorama source and (optionally) a feature bank
    once; evaluates many methods through the one episode loop (:func:`avln.episodes.run_episodes`).

    ``group`` (:mod:`avln.distributed`): every rank runs its share of each method's episodes (a
    contiguous block of the items, :meth:`avln.distributed.Group.shard`) and gets every rank's records
    back in the items' order, so summaries, paired statistics and reports are the one-process ones. ``log`` (:class:`avln.resume.EpisodeLog`, opened):
    episodes are logged as they finish, and the ones it already holds are read, not run."""

    def __init__(self, cfg: EvalConfig, transform: ImageTransform | None = None, progress: bool = True,
                 group: "Group | None" = None, log: "ResumeLog | None" = None):
        from .agents import load_agent, resolve_factory
        from .datasets import load_dataset
        from .interfaces import AgentContext, EarlyExitBackbone
        from .sources import open_source

        resolve_factory(cfg.agent)  # a bad --agent fails before any data is read
        self.cfg, self.transform, self.group, self.log = cfg, transform, group, log
        #: what this evaluator's log rows are filed under beside the method (see :func:`run_key`)
        self.log_scope: str | None = None
        self.progress = progress and (group is None or group.is_main)
        world = Path(cfg.world_dir)
        self.connectivity = world / "connectivity"
        self.task = task_for(cfg.dataset, cfg.max_steps)
        self.items = load_dataset(cfg.dataset, cfg.split, world)
        if cfg.limit:
            self.items = self.items[: cfg.limit]
        if not self.items:
            raise DataError(f"no instructions in {cfg.dataset}/{cfg.split} of {world}")
        self.store = open_source(cfg.source, world, cfg.source_options)
        self._panos: dict[tuple[str, str], np.ndarray] = {}
        size = None
        if self.store is not None:
            size = tuple(self.panorama(self.items[0].scan, self.items[0].path[0]).shape[1:3])
        from .device import check_backend, module_device, resolve_device

        self.device = resolve_device(cfg.device, group)  # DataError for cuda without a GPU, before the models load
        check_backend(cfg.backend, self.device)
        ctx = AgentContext(str(world), cfg.checkpoint, size, dict(cfg.agent_options), device=str(self.device))
        self.bundle = load_agent(cfg.agent, ctx)
        if isinstance(self.bundle.backbone, torch.nn.Module) and module_device(self.bundle.backbone) != self.device:
            self.bundle.backbone = self.bundle.backbone.to(self.device)  # a factory that left it on the CPU
        if self.store is None and self.bundle.backbone is not None:
            raise DataError(f"agent {cfg.agent!r} encodes panoramas, and --source none gives none: use a panorama "
                            "source, or feed the agent precomputed features (--features FILE.hdf5)")
        self.agent, self.meta = self.bundle.agent, self.bundle.meta
        objects = None
        if self.task.grounding:  # the agent names an object when it stops, among those the sidecars list
            from .grounding import grounded
            from .world.objects import object_source

            objects = object_source(world)
            self.agent, head = grounded(self.agent, cfg.agent, cfg.checkpoint)
            self.meta = {**self.meta, "grounding": head}
        self.vit = self.bundle.backbone  # the backbone the adaptive encoder runs (None: precomputed features)
        if cfg.backend != "eager" and self.vit is not None:  # its blocks on another runtime (--backend)
            from .backends import BackendUnavailable, apply_backend

            try:
                self.vit = apply_backend(self.vit, cfg.backend)
            except (ValueError, BackendUnavailable) as exc:  # unknown name, runtime not installed, foreign ViT
                raise DataError(f"--backend {cfg.backend}: {exc}") from exc
        self.bank = None
        if cfg.use_bank and transform is None and isinstance(self.vit, EarlyExitBackbone):
            from .bank import FeatureBank

            # the bank reads through the same panorama cache as the encoder: each viewpoint is read once
            self.bank = FeatureBank.lazy(self.vit, self.panorama, self.bundle.preprocess)
        self.b16 = _vitb16_cost()
        self.env = GraphEnv(self.connectivity, objects=objects)
        from .policy_compute import PolicyCounter, policy_modules

        backbones = [m for m in (self.vit, self.bundle.backbone) if isinstance(m, torch.nn.Module)]
        #: counts the agent's own MACs, episode by episode (EpisodeRecord.macs_agent)
        self.policy_macs = PolicyCounter(policy_modules(self.agent, exclude=backbones), exclude=backbones)
        #: the chosen setting ``avln eval --chosen`` adds as the row labelled ``calibrated``
        #: (:class:`avln.protocol.ChosenSetting`; None: every row is typed by hand)
        self.calibrated = None

    def with_transform(self, transform: ImageTransform | None) -> "Evaluator":
        """An evaluator for another image condition sharing this one's world, models and panorama cache
        (panoramas are cached before the transform). The bank holds clean features, so any transform drops it."""
        ev = copy.copy(self)
        ev.transform = transform
        ev.log, ev.log_scope = None, None  # another image condition: the log's records are not its own
        if transform is not None:
            ev.bank = None
        return ev

    def graph(self, scan: str):
        return self.env.graph(scan)

    def panorama(self, scan: str, vp: str) -> np.ndarray:
        key = (scan, vp)
        if key not in self._panos:
            if self.store is None:
                raise DataError("no panorama source (--source none): this run needs pixels")
            self._panos[key] = self.store.panorama(scan, vp)
        return self._panos[key]

    def encoder(self, name: str, params: MethodParams) -> AdaptivePanoramaEncoder | None:
        """The adaptive encoder of a method (None when the agent reads precomputed features); with
        ``params.fidelity == "reference"`` the reference code's semantics (:mod:`avln.reference_encoder`)."""
        if self.vit is None:
            return None
        if params.fidelity not in FIDELITIES:
            raise DataError(f"unknown fidelity {params.fidelity!r}; use one of {', '.join(FIDELITIES)}")
        if params.fidelity == "reference":
            from .reference_encoder import ReferencePanoramaEncoder, reference_config

            ref = reference_config(name, params.k, params.aggressiveness,
                                   0.85 if params.lsh_threshold is None else params.lsh_threshold,
                                   params.mue_threshold)
            return ReferencePanoramaEncoder(self.vit, ref, self.bundle.preprocess)
        config = method_config(name, params)
        try:
            return AdaptivePanoramaEncoder(self.vit, config, self.bundle.preprocess)
        except ValueError as exc:
            if config.tome is None:
                raise
            raise DataError(f"method {name!r}: {exc}") from exc  # a backbone token merging cannot run

    def observer(self, name: str, params: MethodParams, online: bool):
        """The method's encoder and observer. Token merging changes the features, so a tome method (r > 0)
        always runs the real encoder: the bank holds the unmerged backbone's per-layer states. Its
        B/16-equivalent compute prices ViT-B/16 with r scaled to B/16's patch count
        (:func:`avln.compute.scaled_tome_r`: the same fraction of tokens merged per block)."""
        config = method_config(name, params)
        merging = config.tome is not None and config.tome.r > 0
        encoder = self.encoder(name, params)
        if encoder is None:
            if params.fidelity == "reference":
                raise DataError("--fidelity reference runs the reference code's encoder; this agent reads "
                                "precomputed features (use the agent's backbone)")
            if merging:
                raise DataError(f"method {name!r} merges tokens inside the backbone; this agent reads "
                                "precomputed features, so only base and kext apply")
            return None, precomputed_observer(self.bundle.features, config, self.b16)
        # the reference MuE compares the whole panorama's tokens: the bank keeps per-view similarities only
        panorama_mue = getattr(getattr(encoder, "reference", None), "mode", None) == "mue"
        bank = None if online or merging or panorama_mue else self.bank
        b16 = self.b16
        if merging:
            from .compute import scaled_tome_r

            b16 = ViTCost.from_config(VIT_B16_CONFIG, tome_r=scaled_tome_r(config.tome.r, encoder.cost.tokens,
                                                                            VIT_B16_CONFIG.num_tokens))
        return encoder, EncoderObserver(encoder, self.panorama, bank, self.transform, b16)

    def evaluate(self, name: str, params: MethodParams, online: bool,
                 label: str | None = None) -> tuple[dict, list[EpisodeRecord]]:
        """One method over every item: its summary and its records in the items' order (``label``: how the
        log names the run; the default is the method's name)."""
        summary, records, _ = self.evaluate_episodes(name, params, online, label)
        return summary, records

    def evaluate_episodes(self, name: str, params: MethodParams, online: bool, label: str | None = None,
                          extra: "Callable[[EpisodeRecord], dict] | None" = None
                          ) -> tuple[dict, list[EpisodeRecord], list[dict]]:
        """:meth:`evaluate`, plus what ``extra(record)`` measured right after each episode ended (called once
        per episode run here, in order; JSON-ready dicts). The measurements travel with the records: logged
        beside them (read back on ``--resume``) and gathered from every rank, so a caller that reports
        something the record does not hold (the robustness study's pixel shift) reports the one-process
        figure. Without ``extra`` the list holds empty dicts."""
        torch.manual_seed(self.cfg.seed)
        encoder, observer = self.observer(name, params, online)
        logs, extras = self._records(name, params, online, label or name, observer, extra)
        summary = summarise(logs, encoder, timed=online)
        warn_nonfinite(label or name, summary["nonfinite_views"])
        return summary, logs, extras

    def _records(self, name: str, params: MethodParams, online: bool, label: str, observer,
                 extra: "Callable[[EpisodeRecord], dict] | None" = None) -> tuple[list[EpisodeRecord], list[dict]]:
        """Every item's record of one method (and its ``extra``): this rank's share run (less what the log
        already holds), then every rank's gathered. Records are normalised to their JSON form
        (:func:`record_to_row`), so a record read back from a log, or sent by another rank, is the one this
        process would have made."""
        items = self.items if self.group is None else self.group.shard(self.items)
        key = run_key(name, params, online, self.log_scope)
        done = {} if self.log is None else self.log.done(key)
        done_extra = {} if not done else self.log.done_extras(key)
        ids = [self.task.start(it).episode_id for it in items] if done else []
        todo = [it for it, eid in zip(items, ids) if eid not in done] if done else items
        fresh_extra: list[dict] = []

        def on_record(record: EpisodeRecord) -> None:  # right after the episode: extra sees only its own
            record.macs_agent = self.policy_macs.take().paper  # batch size 1: this episode's policy calls
            measured = {} if extra is None else extra(record)
            fresh_extra.append(measured)
            if self.log is not None:
                self.log.append(key, label, record, measured if extra is not None else None)

        hooked = self.log is not None or extra is not None
        self.policy_macs.take()
        with self.policy_macs:
            fresh = run_episodes(todo, self.task, self.env, self.agent, observer, batch_size=1, seed=self.cfg.seed,
                                 progress=label if self.progress else None, leave=False, on_record=on_record)
        fresh = [record_from_row(record_to_row(r)) for r in fresh]
        if not hooked:
            fresh_extra = [{} for _ in fresh]
        pairs = list(zip(fresh, fresh_extra))
        if done:
            by_id = {r.episode_id: (r, x) for r, x in pairs}
            pairs = [(done[eid], done_extra.get(eid, {})) if eid in done else by_id[eid] for eid in ids]
        if self.group is not None:
            pairs = self.group.unshard(self.group.all_gather_object(pairs))
        return [r for r, _ in pairs], [x for _, x in pairs]

    def run(self) -> dict:
        from .device import device_info
        from .protocol import CALIBRATED_LABEL

        cfg = self.cfg
        runs = [(name, params, run_label(name, params, cfg.sweeps))
                for name, params in expand_runs(cfg.methods, cfg.params, cfg.sweeps)]
        if self.calibrated is not None:
            runs.append((self.calibrated.method, self.calibrated.params, CALIBRATED_LABEL))
        results: list[dict] = []
        episodes: dict[str, list[dict]] = {}
        banked: set[tuple[str, str]] = set()  # viewpoints replayed from the bank (what it encoded for this run)
        bar = tqdm(runs, desc="methods", disable=not self.progress)
        for name, params, label in bar:
            bar.set_postfix_str(label)
            online = self.bank is None
            summary, logs = self.evaluate(name, params, online=online, label=label)
            if not online:
                banked |= {(l.scan, vp) for l in logs for vp in l.viewpoints}
            if cfg.timing and not online:
                timed, timed_logs = self.evaluate(name, params, online=True, label=label)
                summary["wall_ms_per_step"] = timed["wall_ms_per_step"]
                summary["encoder_ms_per_step"] = timed["encoder_ms_per_step"]
                summary["online_matches_bank"] = [l.trajectory for l in logs] == [l.trajectory for l in timed_logs]
            adaptive = method_config(name, params)
            # the resolved cache design, so a report says what ran even after a preset's defaults change
            # ``calibrated``: the row is a chosen setting (avln.protocol), not one typed by hand
            results.append({"method": name, "label": label, "calibrated": label == CALIBRATED_LABEL,
                            "params": asdict(params), "config": adaptive.name,
                            "lsh_config": None if adaptive.lsh is None else asdict(adaptive.lsh), **summary})
            episodes[label] = [episode_row(l) for l in logs]  # rows, JSON-ready
        base = next((r for r in results if r["method"] == "base"), None)
        if base is not None and len(results) > 1:
            paired = paired_vs(base["label"], episodes, seed=cfg.seed)
            for r in results:
                r["paired_vs_base"] = paired.get(r["label"])
        for r in results:  # what the cache adds: each cached run against the same run with the cache off
            twin = uncached_twin(r, results)
            if twin is not None:
                paired = paired_vs(twin["label"], {twin["label"]: episodes[twin["label"]],
                                                   r["label"]: episodes[r["label"]]}, seed=cfg.seed)[r["label"]]
                r["cache_vs_uncached"] = {"against": twin["label"],
                                          "GMACs_saving": ratio(twin["GMACs"], r["GMACs"]),
                                          **paired}
        for r in results:
            if base is not None:
                r["GMACs_reduction"] = ratio(base["GMACs"], r["GMACs"])
                r["SR_drop_relative"] = (base["SR"] - r["SR"]) / base["SR"] if base["SR"] else None
                if r.get("wall_ms_per_step") and base.get("wall_ms_per_step"):
                    r["wall_speedup"] = base["wall_ms_per_step"] / r["wall_ms_per_step"]
        add_reduction_with_stop(results)
        return {
            "config": {**asdict(cfg), "params": asdict(cfg.params)},
            "agent": self.meta,
            "device": device_info(self.device),
            # counted from the records (not len(self.bank)), so a resumed or sharded run reports the same
            "bank": None if self.bank is None else {"entries": len(banked)},
            "results": results,
            "episodes": episodes,
            "chosen": None if self.calibrated is None else self.calibrated.source,
        }


def add_reduction_with_stop(results: Sequence[dict]) -> None:
    """``GMACs_reduction_with_stop`` of each reference-fidelity row: the reference's own per-trajectory count
    (the decisions' panoramas + the one after STOP) against the base of the same fidelity."""
    for r in results:
        same = next((b for b in results if b.get("method") == "base"
                     and b["params"].get("fidelity") == r["params"].get("fidelity")), None)
        if r["params"].get("fidelity") == "reference" and same is not None:
            r["GMACs_reduction_with_stop"] = ratio(same["GMACs"] + same["GMACs_after_stop"],
                                                   r["GMACs"] + r["GMACs_after_stop"])


def ratio(base: float, other: float) -> float | None:
    """``base / other``, or None when ``other`` costs nothing (an unpriced feature file): never inf."""
    return base / other if other else None


def uncached_twin(result: dict, results: Sequence[dict]) -> dict | None:
    """The run among ``results`` that is ``result`` with the LSH cache switched off (same mechanisms but
    the cache, same parameters but the cache's), or None: how a cache's saving and SR cost are judged."""
    parts = method_mechanisms(result["method"])
    if "lsh" not in parts:
        return None
    lsh_fields = {f for f in result["params"] if f.startswith("lsh_")}
    same = lambda p: {k: v for k, v in p.items() if k not in lsh_fields}
    for other in results:
        if method_mechanisms(other["method"]) == parts - {"lsh"} and (
                not (parts - {"lsh"}) or same(other["params"]) == same(result["params"])):
            return other
    return None


def paired_vs(baseline: str, episodes: dict[str, list[EpisodeRecord]], seed: int = 0) -> dict[str, dict]:
    """Each method against ``baseline`` on the same episodes: SR and SPL differences (percentage points) with
    a paired bootstrap 95% interval, and McNemar's exact test for SR (``avln.paired``)."""
    from .paired import compare_methods

    rows = {label: [{"episode_id": r["episode_id"], **r["metrics"]} for r in recs] for label, recs in episodes.items()}
    first = next((recs[0]["metrics"] for recs in episodes.values() if recs), {})
    # grounding tasks: RGS / RGSPL too (RGS is binary, so it gets McNemar's test as SR does)
    grounding = tuple(m for m in ("RGS", "RGSPL") if m in first)
    progress = ("GP",) if "GP" in first else ()  # goal-region tasks (CVDN): metres, left unscaled
    out = compare_methods(rows, baseline=baseline, metrics=("SR", "SPL") + grounding + progress, seed=seed,
                          scale={m: 100.0 for m in ("SR", "SPL") + grounding}, binary=("SR", "RGS")[:1 + bool(grounding)])
    return {label: {m: {k: v[k] for k in ("diff", "ci_low", "ci_high", "se", "resolved") if k in v}
                    | ({"mcnemar_p": v["mcnemar"]["p_exact"], "discordant": v["mcnemar"]["discordant"]}
                       if "mcnemar" in v else {})
                    for m, v in res.items()} for label, res in out.items()}


def episode_row(record: EpisodeRecord) -> dict:
    """One episode of one method, as the report's ``.episodes.jsonl`` keeps it: every field, with the
    per-step view statuses packed one string per step (:func:`avln.episodes.pack_view_status`; the exit
    layers of the exited views follow in ``exit_layers``, the cache hits' origins in ``hit_sources``), so a
    finished run can still be drawn step by step (``avln report``)."""
    from .episodes import pack_view_status

    row = record_to_row(record)
    row["view_status"] = pack_view_status(record.view_status)
    return row


def run_key(name: str, params: MethodParams, online: bool, scope: str | None = None) -> str:
    """What a resumable run's log files a method's episodes under: the method, all its parameters, and
    whether it ran online or from the bank (an ``--timing`` run logs both); ``scope`` (an
    :attr:`Evaluator.log_scope`) tells apart runs of one command that differ otherwise (the robustness
    study's image conditions: the same method under another corruption is another run)."""
    parts = [name, asdict(params), "online" if online else "bank"]
    return json.dumps(parts if scope is None else [scope, *parts], sort_keys=True)


def precomputed_observer(features, config: AdaptiveConfig, b16: ViTCost | None = None):
    """Observer for an agent fed by precomputed features: only k-extension applies (masked views are
    zero rows); exits and the cache need a backbone to run. A source that knows what made its features
    (``features.cost``: :func:`avln.features_io.feature_cost`) has each kept view priced as one full pass."""
    from .episodes import FeatureObserver

    if config.exit is not None or config.lsh is not None:
        raise DataError(f"method {config.name!r} needs a backbone to run (early exit / LSH); this agent reads "
                         "precomputed features, so only base and kext apply")
    observer = FeatureObserver(features) if config.kext is None else MaskedFeatureObserver(features, config.kext)
    cost = getattr(features, "cost", None)
    return observer if cost is None else PricedFeatureObserver(observer, cost, b16 or _vitb16_cost())


class PricedFeatureObserver:
    """Precomputed features priced as the backbone that made them would cost online: every view the agent
    is given (not masked) is one full forward pass, in both conventions, and in ViT-B/16 equivalents."""

    def __init__(self, inner, cost: ViTCost, b16: ViTCost):
        self.inner, self.cost, self.b16 = inner, cost, b16

    def begin(self, ep) -> None:
        self.inner.begin(ep)

    def end(self, ep) -> None:
        self.inner.end(ep)

    def observe(self, ep):
        feats, step = self.inner.observe(ep)
        kept = len(feats) if step.status is None else int((np.asarray(step.status) == int(ViewStatus.FULL)).sum())
        c = self.cost
        return feats, replace(step, macs_paper=kept * c.full_view_macs("paper"), macs_full=kept * c.full_view_macs("full"),
                              flops=kept * c.flop_counter_flops(c.depth),
                              vitb16_macs_paper=kept * self.b16.full_view_macs("paper"))


class MaskedFeatureObserver:
    """Precomputed features with k-extension: views outside the window are zeroed and cost nothing."""

    def __init__(self, features, kext: KExtConfig):
        self.features, self.kext = features, kext

    def begin(self, ep) -> None:
        pass

    def end(self, ep) -> None:
        pass

    def observe(self, ep):
        from .episodes import StepCost, nonfinite_views

        feats = np.array(self.features(ep.start.scan, ep.viewpoint), dtype=np.float32)
        keep = self.kext.keep(np.asarray(navigable_views(ep.candidates)))
        feats[~keep] = 0.0
        status = np.where(keep, int(ViewStatus.FULL), int(ViewStatus.MASKED))
        return feats, StepCost(status=status, nonfinite_outputs=nonfinite_views(feats))


def paired_cell(d: dict | None) -> str:
    """``-5.9 [-9.5, -2.4] (p 0.002)``: a paired SR difference in points, its interval, McNemar's p."""
    if not d or d.get("discordant", 1) == 0 and d["diff"] == 0:
        return "-" if not d else "+0.0 (no episode differs)"
    p = f" (p {d['mcnemar_p']:.3g})" if "mcnemar_p" in d else ""
    return f"{d['diff']:+.1f} [{d['ci_low']:+.1f}, {d['ci_high']:+.1f}]{p}"


#: markdown columns read from a result's ``cache`` entry
CACHE_COLUMNS = ("hit_rate", "fidelity_median", "share_fidelity_ge_0.9")


def markdown_table(report: dict) -> str:
    cols = [("label", "method", "{}"), ("TL", "TL", "{:.2f}"), ("NE", "NE", "{:.2f}"), ("OSR", "OSR", "{:.1f}"),
            ("SR", "SR", "{:.1f}"), ("SPL", "SPL", "{:.1f}"), ("nDTW", "nDTW", "{:.1f}"), ("SDTW", "SDTW", "{:.1f}"),
            ("GMACs", "encoder GMACs", "{:.1f}"), ("GMACs_agent", "agent GMACs", "{:.3f}"),
            ("GMACs_total", "total GMACs", "{:.1f}"), ("GMACs_reduction", "MACs red.", "{:.2f}x"),
            ("GFLOPs", "GFLOPs", "{:.1f}"), ("GMACs_vit_b16_equiv", "B/16-eq. GMACs", "{:.0f}"),
            ("mean_exit_layer", "exit layer", "{:.1f}"), ("hit_rate", "cache hit", "{:.2f}"),
            ("fidelity_median", "hit fidelity (median)", "{:.2f}"),
            ("share_fidelity_ge_0.9", "hits >= 0.9", "{:.2f}"),
            ("wall_ms_per_step", "ms/step", "{:.1f}"), ("wall_speedup", "wall speedup", "{:.2f}x")]
    # grounding tasks (REVERIE, SOON): RGS, RGSPL and the paired RGS drop, after SPL
    grounding = any("RGS" in r for r in report["results"])
    if grounding:
        cols[6:6] = [("RGS", "RGS", "{:.1f}"), ("RGSPL", "RGSPL", "{:.1f}")]
    extra = " RGS - base [95% CI] (McNemar p) |" if grounding else ""
    lines = ["| " + " | ".join(c[1] for c in cols) + " | SR - base [95% CI] (McNemar p) |" + extra
             + " views/step (full/exited/cached/masked) |", "|" + "---|" * (len(cols) + 2 + bool(grounding))]
    for r in report["results"]:
        cells = []
        for key, _, fmt in cols:
            v = (r.get("cache") or {}).get(key) if key in CACHE_COLUMNS else r.get(key)
            cells.append("-" if v is None else fmt.format(v))
        cells.append(paired_cell((r.get("paired_vs_base") or {}).get("SR")))
        if grounding:
            cells.append(paired_cell((r.get("paired_vs_base") or {}).get("RGS")))
        vps = r["views_per_step"]
        cells.append("/".join(f"{vps[k]:.1f}" for k in ("full", "exited", "cached", "masked")))
        lines.append("| " + " | ".join(cells) + " |")
    lines += reference_base_note(report)
    return "\n".join(lines)


#: the paper's HAMT base on R2R val-unseen: GMACs per trajectory as its reference code logs them
PAPER_BASE_GMACS = 4763.0


def reference_base_note(report: dict) -> list[str]:
    """A line under the table for a run with reference-fidelity rows: its base per trajectory in the
    reference's convention, priced as ViT-B/16 at 224 px, beside the paper's 4763 GMACs."""
    base = next((r for r in report["results"] if r.get("method") == "base"
                 and (r.get("params") or {}).get("fidelity") == "reference"), None)
    if base is None:
        return []
    panos = base["panoramas_per_trajectory"] + 1
    return ["", f"Reference convention, base, priced as ViT-B/16 at 224 px: {base['GMACs_vit_b16_equiv_with_stop']:.0f} "
                f"GMACs per trajectory ({panos:.2f} panoramas: {base['panoramas_per_trajectory']:.2f} decisions + 1 "
                f"after STOP) + {base.get('GMACs_agent', 0.0):.3f} GMACs of this agent's policy; the paper's HAMT: "
                f"{PAPER_BASE_GMACS:.0f} GMACs (its trajectories' length and HAMT's own transformer, not measured "
                "here, make the difference)."]


def plot_sr_vs_gmacs(report: dict, out_png: str | Path) -> "SRComputePlot":
    """The report's SR-vs-GMACs figure, drawn by the one plot every report shares
    (:func:`avln.plots.plot_sr_vs_compute`: 95% intervals, merged labels, Pareto frontier); returns what
    it drew."""
    from .plots import plot_sr_vs_compute

    cfg, rows = report["config"], report["results"]
    title = f"SR vs compute: {cfg['dataset']} {cfg['split']} ({rows[0]['episodes']} instr.)"
    return plot_sr_vs_compute(rows, title, out_png)


def write_report(report: dict, out_json: str | Path) -> dict[str, Path]:
    """JSON + markdown table + SR-vs-GMACs plot beside it, each written atomically (a temporary file, then
    a rename: a run killed here leaves the old file or the new one, never half of one). The episodes file
    goes first and the JSON last, so a JSON on disk always has its episodes beside it."""
    from .atomic import atomic_path, atomic_write_text

    out_json = Path(out_json)
    out_json.parent.mkdir(parents=True, exist_ok=True)
    episodes = report.get("episodes")
    report = {k: v for k, v in report.items() if k != "episodes"}
    paths: dict[str, Path] = {}
    if episodes:
        paths["episodes"] = out_json.with_suffix(".episodes.jsonl")
        atomic_write_text(paths["episodes"], "".join(json.dumps({"label": label, **row}, default=str) + "\n"
                                                     for label, rows in episodes.items() for row in rows))
    md = atomic_write_text(out_json.with_suffix(".md"), markdown_table(report) + "\n")
    png = out_json.with_suffix(".png")
    with atomic_path(png) as tmp:
        plot_sr_vs_gmacs(report, tmp)
    atomic_write_text(out_json, json.dumps(report, indent=2, default=str))
    return {"json": out_json, "markdown": md, "plot": png, **paths}
