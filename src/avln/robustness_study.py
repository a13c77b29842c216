"""The robustness study: do the savings of input-adaptive inference survive damaged camera frames?

Table 1 runs ``base`` and ``all`` clean and under each of the five corruptions at one severity; table 2
runs every mechanism combination under Low Lighting and Motion Blur (the two corruptions that hurt the
mechanisms most in the paper). Optionally every condition is repeated with a denoiser after the
corruption. GMACs reductions are always against ``base`` *under the same condition*, so they measure
what the mechanisms save on those images, not what the corruption does to the agent.

Corrupted conditions run the real encoder (``online``): a feature bank holds clean features only, and
the LSH cache must see the corrupted pixels for its hit rate to mean anything. The clean condition
replays exits from the bank (exact, tested in ``tests/test_evaluation.py``). The corruption of a
panorama is keyed by (instruction, step), so every method of a condition sees identical images.

Runs shard their episodes over a process group and read episodes a killed study logged, as ``avln eval``
does (:meth:`avln.evaluation.Evaluator.evaluate_episodes`): each condition files its runs under its own
label in the one log, and what a condition's transform measured is kept per episode beside the record,
so a study on N ranks, or resumed, reports what one uninterrupted process reports.

Everything here returns plain dicts; ``avln robustness`` only parses arguments and writes files.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
from tqdm import tqdm

from .evaluation import COMBINATIONS, EvalConfig, Evaluator, ImageTransform, MethodParams, method_mechanisms
from .errors import DataError, MissingDataError
from .mechanisms.lsh import DEFAULT_PRESET, PRESETS
from .robustness import CORRUPTIONS, DENOISERS, SEVERITIES, CorruptionConfig, corruption_figure, denoise

TABLE1_METHODS = ("base", "all")
#: the corruptions of the per-mechanism table (paper: the two that cost the mechanisms most)
TABLE2_CORRUPTIONS = ("low_lighting", "motion_blur")
TABLE2_METHODS = ("base",) + COMBINATIONS

if TYPE_CHECKING:
    from .distributed import Group
    from .resume import EpisodeLog as ResumeLog

Log = Callable[[str], None]


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class StudyConfig:
    """What to run; ``corruptions`` defaults to all five (tests may pass fewer)."""

    world_dir: str
    severity: int = 3
    split: str = "val_unseen"
    dataset: str = "r2r"
    limit: int | None = None
    denoise: str | None = None
    checkpoint: str | None = None
    seed: int = 0
    #: which agent runs (``--agent``: reference, duet, or package.module:factory) and its options
    agent: str = "reference"
    agent_options: tuple[tuple[str, str], ...] = ()
    params: MethodParams = field(default_factory=MethodParams)
    corruptions: tuple[str, ...] = tuple(CORRUPTIONS)
    table2_corruptions: tuple[str, ...] = TABLE2_CORRUPTIONS
    max_steps: int = 15
    #: LSH cache designs to run every cached method with (``avln.mechanisms.lsh.PRESETS``); with more than
    #: one, a cached method's rows are labelled ``method[design]``
    lsh_caches: tuple[str, ...] = (DEFAULT_PRESET,)
    #: where the encoder and agent run (``--device``, resolved by :func:`avln.device.canonical`)
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.severity not in SEVERITIES:
            raise DataError(f"severity must be one of {SEVERITIES}, got {self.severity!r}")
        if self.limit is not None and self.limit < 1:
            raise DataError(f"limit must be a positive number of instructions, got {self.limit}")
        if self.denoise is not None:
            DENOISERS.check(self.denoise)
        for name in self.corruptions + self.table2_corruptions:
            CORRUPTIONS.check(name)
        if self.max_steps < 1:
            raise DataError(f"max_steps must be >= 1, got {self.max_steps}")
        if not self.lsh_caches:
            raise PRESETS.unknown(self.lsh_caches)
        for c in self.lsh_caches:
            PRESETS.check(c)
        missing = set(self.table2_corruptions) - set(self.corruptions)
        if missing:
            raise DataError(f"table-2 corruptions {sorted(missing)} are not among the studied corruptions")


@dataclass(frozen=True)
class Condition:
    """One image condition: clean or one corruption at a severity, optionally denoised afterwards."""

    corruption: str | None
    severity: int
    seed: int = 0
    denoise: str | None = None

    @property
    def label(self) -> str:
        core = "clean" if self.corruption is None else f"{self.corruption}-s{self.severity}"
        return core + (f"+{self.denoise}" if self.denoise else "")

    @property
    def title(self) -> str:
        core = "Clean" if self.corruption is None else f"{CORRUPTIONS[self.corruption].title} (s{self.severity})"
        return core + (f" + {self.denoise}" if self.denoise else "")

    @property
    def pristine(self) -> bool:
        """No transform at all: the only condition the clean feature bank is valid for."""
        return self.corruption is None and self.denoise is None

    def transform(self) -> ImageTransform | None:
        if self.pristine:
            return None
        if self.corruption is None:
            method = self.denoise
            return lambda images, key: denoise(images, method)
        cfg = CorruptionConfig(self.corruption, self.severity, self.seed, denoise=self.denoise)
        return lambda images, key: cfg.apply(images, *key)


class MeasuredTransform:
    """Wraps a transform to record how far it moved the pixels the encoder sees, and what it cost.

    ``pixel_shift`` (mean |out - in| in 8-bit levels per panorama) is the study's evidence that a
    condition actually changed the encoder's input; 0 for the clean condition.
    """

    def __init__(self, fn: ImageTransform | None):
        self.fn = fn
        self.reset()

    def reset(self) -> None:
        self.shift_sum, self.panoramas, self.seconds = 0.0, 0, 0.0

    def __call__(self, images: np.ndarray, key: tuple) -> np.ndarray:
        self.panoramas += 1
        if self.fn is None:
            return images
        t0 = time.perf_counter()
        out = self.fn(images, key)
        self.seconds += time.perf_counter() - t0
        self.shift_sum += float(np.abs(out.astype(np.int16) - images.astype(np.int16)).mean())
        return out

    def take(self) -> dict:
        """What was measured since the last call (or reset), as JSON-ready per-episode figures, and reset:
        called right after each episode, so a study can sum episodes in their order whichever rank ran
        them or whether a resumed run read them from its log (:func:`pooled`)."""
        out = {"shift_sum": self.shift_sum, "panoramas": self.panoramas, "transform_seconds": self.seconds}
        self.reset()
        return out

    @property
    def pixel_shift(self) -> float:
        return self.shift_sum / self.panoramas if self.panoramas else 0.0

    @property
    def ms_per_panorama(self) -> float:
        return 1000.0 * self.seconds / self.panoramas if self.panoramas else 0.0


def pooled(extras: list[dict]) -> MeasuredTransform:
    """A :class:`MeasuredTransform` holding the sum of per-episode :meth:`MeasuredTransform.take` figures, in
    the episodes' order: the same sum however the episodes were split over ranks or runs."""
    out = MeasuredTransform(None)
    for x in extras:
        out.shift_sum += float(x.get("shift_sum", 0.0))
        out.panoramas += int(x.get("panoramas", 0))
        out.seconds += float(x.get("transform_seconds", 0.0))
    return out


def conditions(cfg: StudyConfig) -> list[Condition]:
    """Clean first (it is fast and calibrates the time estimate), then each corruption; with a
    denoiser the same list again, denoised."""
    base = [Condition(None, cfg.severity, cfg.seed)] + [Condition(c, cfg.severity, cfg.seed) for c in cfg.corruptions]
    if cfg.denoise is None:
        return base
    return base + [Condition(c.corruption, c.severity, c.seed, cfg.denoise) for c in base]


def method_labels(cfg: StudyConfig, methods: tuple[str, ...]) -> list[str]:
    """Row labels of ``methods``: a cached method once per LSH design when several are studied."""
    out: list[str] = []
    for m in methods:
        if "lsh" in method_mechanisms(m) and len(cfg.lsh_caches) > 1:
            out += [f"{m}[{c}]" for c in cfg.lsh_caches]
        else:
            out.append(m)
    return out


def label_params(cfg: StudyConfig, label: str) -> tuple[str, MethodParams]:
    """(method, params) a row label runs: ``all[paper]`` is ``all`` with the paper's cache design."""
    if label.endswith("]") and "[" in label:
        method, cache = label[:-1].split("[", 1)
        return method, replace(cfg.params, lsh_cache=cache)
    if "lsh" in method_mechanisms(label):
        return label, replace(cfg.params, lsh_cache=cfg.lsh_caches[0])
    return label, cfg.params


def planned_runs(cfg: StudyConfig) -> list[tuple[Condition, str]]:
    """(condition, row label) pairs the two tables need, each once, in execution order."""
    runs: list[tuple[Condition, str]] = []
    table1, table2 = method_labels(cfg, TABLE1_METHODS), method_labels(cfg, TABLE2_METHODS)
    for cond in conditions(cfg):
        methods = list(table1)
        # table 2 also shows every combination on clean images: the reference its SR changes are read
        # against (bank replay, so nearly free)
        if cond.corruption in cfg.table2_corruptions or cond.pristine:
            methods += [m for m in table2 if m not in methods]
        runs += [(cond, m) for m in methods]
    return runs


def derived_evaluator(proto: Evaluator, transform: ImageTransform | None) -> Evaluator:
    """An Evaluator for another image condition that shares ``proto``'s loaded world, agent and caches
    (a fresh one would re-read the checkpoint once per condition)."""
    return proto.with_transform(transform)


def _probe_seconds(ev: Evaluator, transforms: list[ImageTransform | None]) -> tuple[float, list[float]]:
    """Seconds to fully encode one panorama online, and to apply each transform to it: the units of
    the time estimate."""
    from .encoder import AdaptiveConfig, AdaptivePanoramaEncoder

    item = ev.items[0]
    vp = item.path[0]
    images = ev.panorama(item.scan, vp)
    nav = ev.graph(item.scan).navigable_views(vp)
    t0 = time.perf_counter()
    AdaptivePanoramaEncoder(ev.vit, AdaptiveConfig()).encode(images, nav)
    encode_s = time.perf_counter() - t0
    per_transform = []
    for fn in transforms:
        t0 = time.perf_counter()
        if fn is not None:
            fn(images, ("probe", 0))
        per_transform.append(time.perf_counter() - t0)
    return encode_s, per_transform


def _row(cond: Condition, method: str, summary: dict, measured: MeasuredTransform, seconds: float) -> dict:
    cache = summary.get("cache") or {}
    return {"condition": cond.label, "method": method, **summary,
            "hit_rate": cache.get("hit_rate"), "fidelity_median": cache.get("fidelity_median"),
            "share_fidelity_ge_0.9": cache.get("share_fidelity_ge_0.9"),
            "pixel_shift": measured.pixel_shift, "transform_ms_per_panorama": measured.ms_per_panorama,
            "seconds": seconds}


def run_study(cfg: StudyConfig, progress: bool = True, log: Log = _stderr,
              evaluator: Evaluator | None = None, group: "Group | None" = None,
              episode_log: "Callable[[Evaluator], ResumeLog] | None" = None) -> dict:
    """Run every planned (condition, method) and return the report dict (see :func:`markdown`).

    ``evaluator`` may pass an already-loaded clean Evaluator for the same world/split/limit/checkpoint.
    ``group`` (:mod:`avln.distributed`): every rank runs its share of each run's episodes and all get the
    whole report (only the caller's main rank should write it). ``episode_log``: called once with the clean
    Evaluator, returns the opened :class:`avln.resume.EpisodeLog` every episode of every (condition,
    method) is logged to, with what the condition's transform measured on it; the episodes it already
    holds are read, not run (``avln robustness --resume``).
    """
    if not Path(cfg.world_dir).is_dir():
        raise MissingDataError(
            f"world {cfg.world_dir} not found: build it with `avln world build --out {cfg.world_dir}`")
    if evaluator is not None:
        ec = evaluator.cfg
        theirs = (ec.split, ec.dataset, ec.limit, ec.max_steps, ec.seed, evaluator.transform, ec.agent,
                  dict(ec.agent_options))
        if theirs != (cfg.split, cfg.dataset, cfg.limit, cfg.max_steps, cfg.seed, None, cfg.agent,
                      dict(cfg.agent_options)):
            raise ValueError(f"evaluator (split, dataset, limit, max_steps, seed, transform, agent, options) = "
                             f"{theirs} does not "
                             f"match the study config")
    t_start = time.perf_counter()
    proto = evaluator or Evaluator(
        EvalConfig(cfg.world_dir, split=cfg.split, dataset=cfg.dataset, methods=TABLE1_METHODS, params=cfg.params,
                   max_steps=cfg.max_steps, limit=cfg.limit, use_bank=True, checkpoint=cfg.checkpoint,
                   seed=cfg.seed, agent=cfg.agent, agent_options=dict(cfg.agent_options), device=cfg.device),
        progress=progress, group=group)
    if group is not None and proto.group is None:
        proto.group = group
    study_log = None if episode_log is None else episode_log(proto)
    conds = conditions(cfg)
    runs = planned_runs(cfg)
    n_online = sum(not c.pristine for c, _ in runs)
    log(f"robustness study: {len(proto.items)} instructions x {len(runs)} runs "
        f"({n_online} online, real encoder) over {len(conds)} conditions at severity {cfg.severity}")

    evaluators: dict[str, tuple[Evaluator, MeasuredTransform]] = {}
    for cond in conds:
        measured = MeasuredTransform(cond.transform())
        ev = derived_evaluator(proto, None if cond.pristine else measured)
        # every condition files its episodes under its own label in the one log
        ev.log, ev.log_scope = study_log, cond.label
        evaluators[cond.label] = (ev, measured)

    results: list[dict] = []
    estimate_s: float | None = None
    bar = tqdm(runs, desc="robustness", disable=not progress)
    for cond, method in bar:
        bar.set_postfix_str(f"{cond.label}/{method}")
        ev, measured = evaluators[cond.label]
        if estimate_s is None and not cond.pristine:
            estimate_s = _estimate(cfg, proto, runs, results, evaluators, log)
        measured.reset()
        t0 = time.perf_counter()
        name, params = label_params(cfg, method)
        summary, _, extras = ev.evaluate_episodes(name, params, online=not cond.pristine, label=f"{cond.label}/{method}",
                                                  extra=lambda record: measured.take())
        results.append(_row(cond, method, summary, pooled(extras), time.perf_counter() - t0))
    bar.close()
    _add_relative_metrics(results)
    log(f"robustness study done in {(time.perf_counter() - t_start) / 60:.1f} min")
    from .device import device_info, resolve_device

    return {
        "config": {**asdict(cfg), "params": asdict(cfg.params)},
        "agent": proto.meta,
        "device": device_info(getattr(proto, "device", None) or resolve_device(cfg.device)),
        "episodes": len(proto.items),
        "conditions": [{"label": c.label, "title": c.title, "corruption": c.corruption, "severity": c.severity,
                        "denoise": c.denoise, "online": not c.pristine} for c in conds],
        "results": results,
        "tables": tables(cfg),
        "estimate_seconds": estimate_s,
        "seconds": time.perf_counter() - t_start,
    }


def study_settings(cfg: StudyConfig, evaluator: Evaluator) -> dict:
    """Everything a study's episodes depend on, as its log's header keeps them (``--resume`` refuses a log
    whose settings differ, naming what): the study's config (conditions, severity, denoiser, parameters,
    cache designs, seed ...) and what :func:`avln.resume.evaluator_settings` adds (agent metadata, the
    SHA-256 of the checkpoint, of the world's manifest and of the episode ids)."""
    from .resume import evaluator_settings

    return {"command": "avln robustness", "study": {**asdict(cfg), "params": asdict(cfg.params)},
            **evaluator_settings(evaluator)}


def _estimate(cfg: StudyConfig, proto: Evaluator, runs: list[tuple[Condition, str]], done: list[dict],
              evaluators: dict, log: Log) -> float:
    """Upper-bound time of the online runs: runs x episodes x panoramas per episode (from the clean
    base run) x the probed seconds to corrupt and fully encode one panorama."""
    clean_base = next((r for r in done if r["condition"] == "clean" and r["method"] == "base"), None)
    panos = clean_base["panoramas_per_trajectory"] if clean_base else cfg.max_steps
    labels = list(dict.fromkeys(c.label for c, _ in runs if not c.pristine))
    encode_s, transform_s = _probe_seconds(proto, [evaluators[label][1].fn for label in labels])
    total = 0.0
    for label, t in zip(labels, transform_s, strict=True):
        n = sum(c.label == label for c, _ in runs)
        total += n * len(proto.items) * panos * (encode_s + t)
    log(f"estimate for the online runs: <= {total / 60:.1f} min ({len(proto.items)} instr. x ~{panos:.1f} "
        f"panoramas each, {1000 * encode_s:.0f} ms to encode a panorama in full; use --limit to shorten)")
    return total


def _add_relative_metrics(results: list[dict]) -> None:
    """GMACs reduction vs base under the same condition; SR change vs the same method on clean images."""
    by = {(r["condition"], r["method"]): r for r in results}
    for r in results:
        base = by.get((r["condition"], "base"))
        r["GMACs_reduction"] = (base["GMACs"] / r["GMACs"] if r["GMACs"] else math.inf) if base else None
        clean = by.get(("clean", r["method"]))
        r["SR_delta_vs_clean"] = None if clean is None else r["SR"] - clean["SR"]


def tables(cfg: StudyConfig) -> dict[str, dict]:
    """Which (condition, method) rows each table shows, in order."""
    conds = conditions(cfg)
    names = " and ".join(CORRUPTIONS[n].title for n in cfg.table2_corruptions)
    out = {}
    for suffix, dn in [("", None)] + ([(f"_{cfg.denoise}", cfg.denoise)] if cfg.denoise else []):
        group = [c for c in conds if c.denoise == dn]
        tail = f", denoised with {dn}" if dn else ""
        out["table1" + suffix] = {
            "title": f"Table 1: base vs all, clean and corrupted (severity {cfg.severity}){tail}",
            "rows": [[c.label, m] for c in group for m in method_labels(cfg, TABLE1_METHODS)]}
        out["table2" + suffix] = {
            "title": f"Table 2: per-mechanism savings under {names} (severity {cfg.severity}){tail}"
                     + ("; clean rows for reference" if dn is None else ""),
            "rows": [[c.label, m] for c in group if c.corruption in cfg.table2_corruptions or c.pristine
                     for m in method_labels(cfg, TABLE2_METHODS)]}
    return out


_COLUMNS = (("SR", "SR", "{:.1f}"), ("SR_delta_vs_clean", "ΔSR vs clean", "{:+.1f}"), ("SPL", "SPL", "{:.1f}"),
            ("GMACs", "GMACs", "{:.2f}"), ("GMACs_reduction", "MACs red. vs base", "{:.2f}x"),
            ("hit_rate", "cache hit", "{:.2f}"), ("fidelity_median", "hit fidelity (median)", "{:.2f}"),
            ("share_fidelity_ge_0.9", "hits >= 0.9", "{:.2f}"), ("pixel_shift", "Δpixel", "{:.1f}"))


def markdown(report: dict) -> str:
    """All tables of a study report as markdown (GMACs per trajectory, paper convention)."""
    by = {(r["condition"], r["method"]): r for r in report["results"]}
    titles = {c["label"]: c["title"] for c in report["conditions"]}
    parts = [f"# Robustness study ({report['episodes']} instructions, {report['config']['split']})"]
    for table in report["tables"].values():
        lines = [f"## {table['title']}", "", "| condition | method | " + " | ".join(c[1] for c in _COLUMNS) + " |",
                 "|" + "---|" * (len(_COLUMNS) + 2)]
        for cond, method in table["rows"]:
            r = by[(cond, method)]
            cells = ["-" if r.get(k) is None else fmt.format(r[k]) for k, _, fmt in _COLUMNS]
            lines.append(f"| {titles[cond]} | {method} | " + " | ".join(cells) + " |")
        parts.append("\n".join(lines))
    parts.append("Δpixel: mean absolute change of the encoder's input, 8-bit levels. Reductions are against "
                 "base under the same condition.")
    return "\n\n".join(parts) + "\n"


def figure_panorama(cfg: StudyConfig) -> tuple[np.ndarray, str]:
    """The start panorama of the split's first instruction, and a caption naming it."""
    from .datasets import load_dataset
    from .world.store import PanoramaStore

    item = load_dataset(cfg.dataset, cfg.split, cfg.world_dir)[0]
    with PanoramaStore(cfg.world_dir) as store:
        return store.panorama(item.scan, item.path[0]), f"{item.scan}/{item.path[0]}"


def write_study(report: dict, cfg: StudyConfig, out_dir: str | Path) -> dict[str, Path]:
    """robustness.json, robustness.md and corruptions.png (+ corruptions_<denoiser>.png) in ``out_dir``, each
    written atomically (a temporary file, then a rename: a study killed here leaves the old file or the new
    one, never half of one); the JSON last, so a JSON on disk always has its tables and figures beside it."""
    from .atomic import atomic_path, atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    panorama, where = figure_panorama(cfg)
    report = {**report, "figure_panorama": where}
    paths = {"json": out / "robustness.json", "markdown": out / "robustness.md"}
    atomic_write_text(paths["markdown"], markdown(report))
    with atomic_path(out / "corruptions.png") as tmp:
        corruption_figure(panorama, cfg.severity, tmp, seed=cfg.seed)
    paths["figure"] = out / "corruptions.png"
    if cfg.denoise:
        paths["figure_denoised"] = out / f"corruptions_{cfg.denoise}.png"
        with atomic_path(paths["figure_denoised"]) as tmp:
            corruption_figure(panorama, cfg.severity, tmp, seed=cfg.seed, denoise_method=cfg.denoise)
    atomic_write_text(paths["json"], json.dumps(report, indent=2, default=str))
    return paths
