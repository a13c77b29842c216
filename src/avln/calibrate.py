"""Calibration: the cheapest input-adaptive setting whose success rate stays within a budget of base.

The knobs are k (k-extension), A (rank-dependent exit thresholds T = exp(-A R); A = 0 never exits,
i.e. exits off) and the LSH cache threshold (``None`` = cache off). GMACs fall monotonically as k
shrinks, A grows and the cache threshold loosens; SR does not move monotonically, so each setting must
be measured. All runs replay exits from the feature bank, so a run costs agent steps, not ViT passes.

Search (``search="descent"``, the default): coordinate descent over the three axes in the order k, A,
LSH, starting from (largest k, A = 0, cache off). Each step measures every value of one axis with the
other two fixed and moves to the cheapest setting within budget on that axis (smallest k, largest A,
loosest threshold when GMACs are monotone); rounds repeat until a round moves nothing (at most
``max_rounds``). The current point is always on the scanned axis, so the descent never gets more
expensive. Finally the answer is the cheapest within-budget setting among *all* measured ones, which is
never worse than the descent's end point, and is itself a measured run (the "final check" is the
measurement). Typically 15-30 runs instead of the 150 of the full grid; ``search="grid"`` runs the
full grid when the non-separable interactions matter more than the time.

"Within budget" is decided on the paired comparison with base on the same episodes (``decide="interval"``,
the default): a setting fits when the *lower* bound of the paired bootstrap 95% interval of its SR minus
base SR is no lower than minus the budget (in SR points), i.e. the data exclude, at 97.5% one-sided
confidence, a drop larger than the budget. A setting whose point estimate is inside the budget but whose
interval reaches past it is *not* within budget: on a few hundred episodes that is most settings, which is
the honest answer. ``decide="point"`` compares the point estimate, as before (and as the paper does).
"""

from __future__ import annotations

import itertools
import json
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable, Sequence

from tqdm import tqdm

from .evaluation import EvalConfig, Evaluator, MethodParams, ratio
from .errors import DataError, MissingDataError
from .plots import SRComputePlot, pareto_front, plot_sr_vs_compute
from .registry import Registry

#: k = 0 is navigable-only encoding (the peer that NAP's pre-filter is): the search starts there, since on
#: R2R-style graphs it can be the cheapest setting within budget
K_VALUES = (0, 1, 2, 3, 4, 5, 6)
A_VALUES = (0.0, 0.007, 0.009, 0.015, 0.022)
LSH_VALUES: tuple[float | None, ...] = (None, 0.8, 0.85, 0.9, 0.95)
SEARCHES = Registry.of_names("search", ("descent", "grid"))
#: how "within budget" is decided: on the paired interval's lower bound, or on the point estimate
DECISIONS = Registry.of_names("budget decision", ("interval", "point"))
#: tolerance of the budget comparison (SR fractions come from a few dozen episodes; exact ties count)
EPS = 1e-9


@dataclass(frozen=True)
class Setting:
    """One point of the search space; ``aggressiveness == 0`` and ``lsh_threshold is None`` switch the
    exit and cache mechanisms off entirely (no MuE/hashing overhead)."""

    k: int
    aggressiveness: float = 0.0
    lsh_threshold: float | None = None
    #: tokens merged per ViT block (``tome``; 0 = off). Merged features are not in the bank, so a setting
    #: with merging runs the real encoder
    tome_r: int = 0

    @property
    def method(self) -> str:
        parts = ["kext"]
        if self.aggressiveness > 0:
            parts.append("thresholds")
        if self.lsh_threshold is not None:
            parts.append("lsh")
        if self.tome_r > 0:
            parts.append("tome")
        return "+".join(parts)

    @property
    def label(self) -> str:
        lsh = "off" if self.lsh_threshold is None else f"{self.lsh_threshold:g}"
        return f"k={self.k},A={self.aggressiveness:g},lsh={lsh}" + (f",r={self.tome_r}" if self.tome_r else "")

    def params(self, base: MethodParams | None = None) -> MethodParams:
        """Harness parameters: ``base`` (default ``MethodParams()``) with this setting's knobs."""
        base = base or MethodParams()
        return replace(base, k=self.k, aggressiveness=self.aggressiveness,
                       lsh_threshold=base.lsh_threshold if self.lsh_threshold is None else self.lsh_threshold,
                       **({"tome_r": self.tome_r} if self.tome_r else {}))

    def eval_flags(self) -> list[str]:
        """The mechanism flags of ``avln eval`` for this setting (method plus its parameters)."""
        flags = ["--methods", f"base,{self.method}", "--k", str(self.k)]
        if self.aggressiveness > 0:
            flags += ["--aggressiveness", repr(float(self.aggressiveness))]
        if self.lsh_threshold is not None:
            flags += ["--lsh-threshold", repr(float(self.lsh_threshold))]
        if self.tome_r:
            flags += ["--tome-r", str(self.tome_r)]
        return flags


@dataclass(frozen=True)
class Budget:
    """SR may drop by at most ``max_drop`` below base: an absolute fraction (0.05 = 5 SR points) or,
    with ``relative``, a fraction of base SR. SR values are percentages, as the harness reports them."""

    base_sr: float
    max_drop: float
    relative: bool = False

    def drop(self, sr: float) -> float:
        if self.relative:
            return (self.base_sr - sr) / self.base_sr if self.base_sr > 0 else 0.0
        return (self.base_sr - sr) / 100.0

    def within(self, sr: float) -> bool:
        """The point-estimate rule: the measured SR itself is within budget."""
        return self.drop(sr) <= self.max_drop + EPS

    @property
    def points(self) -> float:
        """The allowed drop in SR points (5.0 for an absolute 0.05; 0.05 x base SR when relative)."""
        return self.max_drop * self.base_sr if self.relative else 100.0 * self.max_drop

    def interval_within(self, ci_low: float) -> bool:
        """The interval rule: the lower bound of the paired interval of (setting SR - base SR), in points,
        excludes a drop larger than the budget."""
        return ci_low >= -self.points - EPS

    @property
    def min_sr(self) -> float:
        """Lowest SR (%) within budget."""
        return self.base_sr * (1 - self.max_drop) if self.relative else self.base_sr - 100.0 * self.max_drop


@dataclass(frozen=True)
class CalibrationConfig:
    world_dir: str
    max_sr_drop: float = 0.05
    relative: bool = False
    split: str = "val_seen"
    dataset: str = "r2r"
    limit: int | None = None
    checkpoint: str | None = None
    seed: int = 0
    search: str = "descent"
    k_values: tuple[int, ...] = K_VALUES
    a_values: tuple[float, ...] = A_VALUES
    lsh_values: tuple[float | None, ...] = LSH_VALUES
    #: ToMe r candidates (0 = no merging, the default and only value unless asked)
    tome_values: tuple[int, ...] = (0,)
    max_rounds: int = 3
    params: MethodParams = field(default_factory=MethodParams)
    decide: str = "interval"
    #: the agent calibrated (``avln eval --agent``: ``reference``, ``duet`` or ``package.module:factory``)
    agent: str = "reference"
    agent_options: dict[str, str] = field(default_factory=dict)
    #: the panorama source (``avln eval --source``; ``none`` with an agent fed from a feature file)
    source: str = "world"
    source_options: dict[str, str] = field(default_factory=dict)
    #: where the encoder and agent run (``--device``, resolved by :func:`avln.device.canonical`)
    device: str = "cpu"

    def __post_init__(self) -> None:
        if not (isinstance(self.max_sr_drop, (int, float)) and 0.0 <= self.max_sr_drop <= 1.0):
            raise DataError(f"max SR drop is a fraction in [0, 1] (0.05 = 5 points), got {self.max_sr_drop!r}")
        if self.limit is not None and self.limit < 1:
            raise DataError(f"limit must be a positive number of instructions, got {self.limit}")
        SEARCHES.check(self.search)
        if not self.k_values or any(k < 0 for k in self.k_values):
            raise DataError(f"k values must be >= 0 (0: navigable views only), got {self.k_values}")
        if not self.a_values or any(a < 0 for a in self.a_values):
            raise DataError(f"A values must be >= 0, got {self.a_values}")
        if not self.tome_values or any(r < 0 for r in self.tome_values):
            raise DataError(f"ToMe r values must be >= 0 (0: no merging), got {self.tome_values}")
        if not self.lsh_values or any(t is not None and not 0 < t <= 1 for t in self.lsh_values):
            raise DataError(f"LSH thresholds must be in (0, 1] or off, got {self.lsh_values}")
        if self.max_rounds < 1:
            raise DataError(f"max_rounds must be >= 1, got {self.max_rounds}")
        DECISIONS.check(self.decide)


Measure = Callable[[Setting], dict]


class Runs:
    """Memoised measurements in the order they were made; ``measure`` returns a harness summary, which for
    ``decide="interval"`` carries ``paired_vs_base["SR"]`` (the paired comparison with base)."""

    def __init__(self, measure: Measure, budget: Budget, decide: str = "point"):
        DECISIONS.check(decide)
        self.measure, self.budget, self.decide = measure, budget, decide
        self.records: dict[Setting, dict] = {}

    def within(self, summary: dict) -> bool:
        if self.decide == "point":
            return self.budget.within(summary["SR"])
        paired = (summary.get("paired_vs_base") or {}).get("SR")
        if paired is None:
            raise ValueError("the interval rule needs the paired comparison with base (per-episode records)")
        return self.budget.interval_within(paired["ci_low"])

    def __call__(self, s: Setting, step: str) -> dict:
        if s not in self.records:
            summary = self.measure(s)
            self.records[s] = {"setting": s, "step": step, "SR": summary["SR"], "GMACs": summary["GMACs"],
                               "summary": summary, "within_budget": self.within(summary)}
        return self.records[s]

    def cheapest(self, settings: Iterable[Setting]) -> Setting | None:
        """Cheapest within-budget setting among ``settings`` (ties: higher SR, then first measured)."""
        ok = [self.records[s] for s in settings if self.records[s]["within_budget"]]
        if not ok:
            return None
        return min(ok, key=lambda r: (r["GMACs"], -r["SR"]))["setting"]


def coordinate_descent(runs: Runs, k_values: Sequence[int], a_values: Sequence[float],
                       lsh_values: Sequence[float | None], max_rounds: int = 3,
                       tome_values: Sequence[int] = (0,)) -> Setting | None:
    """Descend axis by axis (k, then A, then LSH, then ToMe r) to the cheapest within-budget value; see
    module doc. Every axis starts at its mechanism off (the most faithful value)."""
    current = Setting(max(k_values), 0.0 if 0.0 in a_values else min(a_values),
                      None if None in lsh_values else max(lsh_values), min(tome_values))
    axes = (("k", k_values), ("aggressiveness", a_values), ("lsh_threshold", lsh_values), ("tome_r", tome_values))
    for rnd in range(1, max_rounds + 1):
        moved = False
        for name, values in axes:
            candidates = [replace(current, **{name: v}) for v in values]
            for s in candidates:
                runs(s, f"round {rnd}: {name}")
            best = runs.cheapest(candidates)
            if best is None:  # nothing on this axis is within budget (only possible before any move)
                continue
            moved |= best != current
            current = best
        if not moved:
            break
    return current if runs.records.get(current, {}).get("within_budget") else None


def grid_search(runs: Runs, k_values: Sequence[int], a_values: Sequence[float],
                lsh_values: Sequence[float | None], tome_values: Sequence[int] = (0,)) -> None:
    for k, a, t, r in itertools.product(k_values, a_values, lsh_values, tome_values):
        runs(Setting(k, a, t, r), "grid")


def pareto(records: Sequence[dict]) -> list[dict]:
    """Records no other record beats on both GMACs (lower) and SR (higher), cheapest first."""
    return [records[i] for i in pareto_front(records)]  # the frontier the plot draws, by the same rule


def eval_command(cfg: CalibrationConfig, s: Setting) -> list[str]:
    """``avln eval`` arguments that reproduce a setting's numbers (same world, split, limit, seed)."""
    args = ["--world", str(cfg.world_dir), "--split", cfg.split]
    if cfg.dataset != "r2r":
        args += ["--dataset", cfg.dataset]
    args += s.eval_flags()
    if cfg.limit:
        args += ["--limit", str(cfg.limit)]
    if cfg.agent != "reference":
        args += ["--agent", cfg.agent]
    for key, value in dict(cfg.agent_options).items():
        args += ["--agent-option", f"{key}={value}"]
    if cfg.source != "world":
        args += ["--source", cfg.source]
    for key, value in dict(cfg.source_options).items():
        args += ["--source-option", f"{key}={value}"]
    if cfg.checkpoint:
        args += ["--checkpoint", str(cfg.checkpoint)]
    if cfg.seed:
        args += ["--seed", str(cfg.seed)]
    return args


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def calibrate(cfg: CalibrationConfig, progress: bool = True, log: Callable[[str], None] = _stderr,
              evaluator: Evaluator | None = None, group=None,
              episode_log: Callable[[Evaluator], object] | None = None) -> dict:
    """Measure base, search, and return the report dict (``chosen`` is None when nothing fits). ``group``
    (:mod:`avln.distributed`): every rank runs this together; each run's episodes are sharded and gathered
    by the Evaluator, so every rank sees every record and takes the same search steps. ``episode_log(ev)``:
    the opened :class:`avln.resume.EpisodeLog` the evaluator logs to (and resumes from: the search is
    deterministic, so a resumed calibration asks for the same runs and reads the ones already logged)."""
    if not Path(cfg.world_dir).is_dir():
        raise MissingDataError(
            f"world {cfg.world_dir} not found: build it with `avln world build --out {cfg.world_dir}`")
    from .protocol import chosen_record, refuse_report_split

    refuse_report_split(cfg.world_dir, cfg.split)  # settings are chosen off the report split (avln.protocol)
    t0 = time.perf_counter()
    ev = evaluator or Evaluator(EvalConfig(cfg.world_dir, split=cfg.split, dataset=cfg.dataset, methods=("base",),
                                           params=cfg.params, limit=cfg.limit, use_bank=True,
                                           checkpoint=cfg.checkpoint, seed=cfg.seed, agent=cfg.agent,
                                           agent_options=dict(cfg.agent_options), source=cfg.source,
                                           source_options=dict(cfg.source_options), device=cfg.device),
                                progress=progress, group=group)
    if ev.bank is None and ev.vit is None:  # an agent fed from precomputed features: only k can be searched
        if any(a != 0 for a in cfg.a_values) or any(t is not None for t in cfg.lsh_values) or any(cfg.tome_values):
            raise DataError("this agent reads precomputed features: only k can be calibrated (use --a-values 0 "
                            "--lsh-values off --tome-values 0); exits need per-layer states, the cache and "
                            "token merging need pixels")
    elif ev.bank is None:
        raise ValueError("calibration replays exits from the feature bank; pass an Evaluator with use_bank=True "
                         "and no image transform")
    if episode_log is not None:
        ev.log = episode_log(ev)
    n_grid = len(cfg.k_values) * len(cfg.a_values) * len(cfg.lsh_values) * len(cfg.tome_values)
    log(f"calibrate: {len(ev.items)} instructions of {cfg.dataset}/{cfg.split}, {cfg.search} search "
        f"(full grid: {n_grid} settings), {'bank' if ev.bank is not None else 'feature-file'} mode")
    bar = tqdm(desc="calibrate", unit="run", disable=not progress)
    base, base_logs = ev.evaluate("base", cfg.params, online=False)
    bar.update()
    budget = Budget(base["SR"], cfg.max_sr_drop, cfg.relative)

    def measure(s: Setting) -> dict:
        bar.set_postfix_str(s.label)
        summary, logs = ev.evaluate(s.method, s.params(cfg.params), online=False)
        bar.update()
        return {**summary, "paired_vs_base": paired_with_base(base_logs, logs, cfg.seed)}

    runs = Runs(measure, budget, cfg.decide)
    if cfg.search == "grid":
        grid_search(runs, cfg.k_values, cfg.a_values, cfg.lsh_values, cfg.tome_values)
        endpoint = None
    else:
        endpoint = coordinate_descent(runs, cfg.k_values, cfg.a_values, cfg.lsh_values, cfg.max_rounds,
                                      cfg.tome_values)
    bar.close()
    chosen = runs.cheapest(list(runs.records))
    front = {id(r) for r in pareto(list(runs.records.values()))}
    records = []
    for r in runs.records.values():
        s: Setting = r["setting"]
        records.append({
            "label": s.label, "k": s.k, "aggressiveness": s.aggressiveness, "lsh_threshold": s.lsh_threshold,
            "tome_r": s.tome_r,
            "method": s.method, "step": r["step"], "SR": r["SR"], "SPL": r["summary"]["SPL"], "GMACs": r["GMACs"],
            "GMACs_reduction": ratio(base["GMACs"], r["GMACs"]),
            "SR_drop": budget.drop(r["SR"]), "paired_SR": (r["summary"].get("paired_vs_base") or {}).get("SR"),
            "within_budget": r["within_budget"], "pareto": id(r) in front,
            "chosen": s == chosen, "summary": r["summary"],
        })
    from .device import device_info, resolve_device

    report = {
        "config": {**asdict(cfg), "params": asdict(cfg.params)},
        "agent": ev.meta,
        "device": device_info(getattr(ev, "device", None) or resolve_device(cfg.device)),  # (a test's evaluator has none)
        "episodes": len(ev.items),
        "base": {"SR": base["SR"], "SPL": base["SPL"], "GMACs": base["GMACs"], "summary": base},
        "budget": {"max_sr_drop": cfg.max_sr_drop, "relative": cfg.relative, "min_SR": budget.min_sr,
                   "points": budget.points, "decide": cfg.decide, "rule": DECISION_RULES[cfg.decide]},
        "search": {"name": cfg.search, "runs": len(records), "grid_size": n_grid,
                   "descent_endpoint": None if endpoint is None else endpoint.label},
        "records": records,
        "chosen": None,
        # what ``avln eval --chosen`` reads: the setting, the grid, the searched split and agent by content hash
        "protocol": chosen_record(cfg, chosen, None if chosen is None else chosen.params(cfg.params)),
        "seconds": time.perf_counter() - t0,
    }
    if chosen is not None:
        rec = next(r for r in records if r["chosen"])
        args = eval_command(cfg, chosen)
        report["chosen"] = {**{k: v for k, v in rec.items() if k != "summary"}, "eval_args": args,
                            "eval_command": shlex.join(["avln", "eval", *args])}
    return report


def _times(x: float | None) -> str:
    """``2.50x``, or ``-`` for a reduction that has no value (settings priced at 0 GMACs)."""
    return "-" if x is None else f"{x:.2f}x"


def _cache_cell(record: dict) -> str:
    """What a cached setting's hits served: hit rate / fidelity median, p10 (``-`` without a cache)."""
    cache = (record.get("summary") or {}).get("cache") or {}
    if not cache:
        return "-"
    fid = cache.get("fidelity_median")
    tail = "" if fid is None else f" / {fid:.2f}, {cache['fidelity_p10']:.2f}"
    return f"{cache['hit_rate']:.2f}{tail}"


DECISION_RULES = {
    "interval": "lower bound of the paired 95% bootstrap interval of (SR - base SR) >= -budget",
    "point": "measured SR >= base SR - budget (point estimate)",
}


def paired_with_base(base_logs: Sequence, logs: Sequence, seed: int = 0) -> dict | None:
    """The paired comparison of a run with base on the same episodes (SR and SPL in points, bootstrap 95%
    interval, McNemar for SR; :func:`avln.evaluation.paired_vs`); None without per-episode records."""
    if not base_logs or not logs:
        return None
    from .evaluation import paired_vs

    rows = {name: [{"episode_id": l.episode_id, "metrics": l.metrics} for l in recs]
            for name, recs in (("base", base_logs), ("run", logs))}
    return paired_vs("base", rows, seed=seed)["run"]


def markdown(report: dict) -> str:
    """The chosen setting, then every setting tried (cheapest first); * = Pareto frontier."""
    b, budget = report["base"], report["budget"]
    kind = "relative" if budget["relative"] else "absolute"
    search = report["search"]
    lines = [f"# Calibration ({report['episodes']} instructions, {report['config']['split']}, "
             f"{search['name']} search: {search['runs']} of {search['grid_size']} settings)",
             "", f"base: SR {b['SR']:.1f}, {b['GMACs']:.2f} GMACs/trajectory; budget: {kind} SR drop <= "
             f"{budget['max_sr_drop']:g} (SR >= {budget['min_SR']:.1f})",
             "", f"within budget: {budget.get('rule', DECISION_RULES['point'])}", ""]
    ch = report["chosen"]
    if ch is None:
        lines.append("**no setting within budget** (run base)")
    else:
        lines += [f"**chosen: {ch['label']}** ({ch['method']}): SR {ch['SR']:.1f}, {ch['GMACs']:.2f} GMACs "
                  f"({_times(ch['GMACs_reduction'])} less than base)", "", f"    {ch['eval_command']}"]
    from .evaluation import paired_cell

    lines += ["", "| setting | method | SR | SPL | SR drop | SR - base, paired | GMACs | MACs red. | cache hit / fidelity "
              "median, p10 | within | frontier |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(report["records"], key=lambda r: (r["GMACs"], -r["SR"])):
        name = f"**{r['label']}**" if r["chosen"] else r["label"]
        lines.append(f"| {name} | {r['method']} | {r['SR']:.1f} | {r['SPL']:.1f} | {r['SR_drop']:+.3f} | "
                     f"{paired_cell(r.get('paired_SR'))} | "
                     f"{r['GMACs']:.2f} | {_times(r['GMACs_reduction'])} | {_cache_cell(r)} | "
                     f"{'yes' if r['within_budget'] else 'no'} | {'*' if r['pareto'] else ''} |")
    return "\n".join(lines) + "\n"


def plot(report: dict, out_png: str | Path) -> Path:
    """SR against GMACs of base and every setting tried, by the plot every report shares
    (:func:`avln.plots.plot_sr_vs_compute`), plus the budget line and the chosen setting."""
    return plot_calibration(report).save(out_png)


def plot_calibration(report: dict, out_png: str | Path | None = None) -> SRComputePlot:
    """What :func:`plot` draws: settings coloured by budget, base, the frontier over all of them (its
    settings labelled, with base and the chosen one), the SR budget line and the chosen setting's star."""
    b, ch = report["base"], report["chosen"]

    def row(r: dict, group: str) -> dict:
        s = r["summary"]
        return {"label": r.get("label", "base"), "SR": r["SR"], "GMACs": r["GMACs"], "group": group,
                "SR_se": s.get("SR_se"), "episodes": s.get("episodes", report["episodes"]),
                "paired_vs_base": s.get("paired_vs_base")}

    # base last: a setting that ties it is the frontier point, as in the records' ``pareto`` flags
    rows = [row(r, "within" if r["within_budget"] else "over") for r in report["records"]] + [row(b, "base")]
    groups = {"base": {"color": "k", "marker": "s", "label": "base"},
              "within": {"color": "tab:blue", "label": "within budget"},
              "over": {"color": "0.6", "label": "over budget"}}
    front = {rows[i]["label"] for i in pareto_front(rows)}
    named = front | {"base"} | ({ch["label"]} if ch else set())

    def decorate(ax) -> None:
        ax.axhline(report["budget"]["min_SR"], ls="--", c="tab:red", lw=1, label="SR budget")
        if ch:
            ax.scatter([ch["GMACs"]], [ch["SR"]], marker="*", s=220, facecolors="none", edgecolors="tab:red",
                       lw=1.5, zorder=6, label=f"chosen {ch['label']}")

    title = f"Calibration: {report['config']['split']} ({report['episodes']} instr.)"
    return plot_sr_vs_compute(rows, title, out_png, groups=groups, labelled=lambda r: r["label"] in named,
                              decorate=decorate)


def write_calibration(report: dict, out_json: str | Path) -> dict[str, Path]:
    """JSON + markdown table + GMACs-vs-SR plot beside it, each written atomically (``avln.atomic``)."""
    from .atomic import atomic_path, atomic_write_text

    out_json = Path(out_json)
    out_json.parent.mkdir(parents=True, exist_ok=True)
    md = atomic_write_text(out_json.with_suffix(".md"), markdown(report))
    png = out_json.with_suffix(".png")
    with atomic_path(png) as tmp:
        plot(report, tmp)
    atomic_write_text(out_json, json.dumps(report, indent=2, default=str))
    return {"json": out_json, "markdown": md, "plot": png}
