"""Encoder micro-benchmark: does the wall time fall as much as the compute?

Real-sized random panoramas are encoded with navigable-view sets drawn from real R2R graphs, by every
method in one run and interleaved panorama by panorama, so machine noise hits all methods alike. Ratios
(base / method) of MACs and of total wall time are the results; absolute times are only context.
"""

from __future__ import annotations

import json
import random
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .encoder import AdaptiveConfig, AdaptivePanoramaEncoder
from .errors import DataError
from .mechanisms.early_exit import ExitConfig
from .mechanisms.kext import KExtConfig
from .mechanisms.tome import ToMeConfig
from .models.vit import create_model


@dataclass
class BenchConfig:
    model: str = "vit-b16"
    k: int = 4
    aggressiveness: float = 9e-4
    panoramas: int = 6
    warmup: int = 1  # untimed passes over all panoramas first (kernels for every batch shape get built)
    repeats: int = 1  # timed passes
    seed: int = 0
    data_dir: str | None = None  # real connectivity graphs for navigable-view sets
    split: str = "val_unseen"
    #: bf16 autocast variants: True / False, or None (the default) for "only where the CPU has bf16 hardware"
    #: (AMX-BF16 / AVX512-BF16; emulated bf16 ran 6x slower than fp32 on an AVX2 EPYC, so it is not tried there)
    bf16: bool | None = None
    threads: int | None = None
    weights: str | None = None  # optional state dict (timm layout) for realistic exit behaviour
    trust_checkpoint: bool = False  # ``--trust-checkpoint``: a full unpickle of ``weights`` (avln.weights_io)
    #: ToMe r values: each adds ``tome(r=R)`` (all 36 views, merged) and ``kext(k=K)+tome(r=R)``
    tome_r: tuple[int, ...] = ()
    #: where the encoder runs (``--device``: cpu, cuda, cuda:N, auto; :mod:`avln.device`). Timings on a GPU
    #: include copying each panorama there and the features back (what the harness pays per step)
    device: str = "cpu"


@dataclass
class MethodResult:
    name: str
    autocast: str
    gmacs_per_panorama: float  # paper convention
    gflops_per_panorama: float  # true FLOPs (torch flop-counter convention)
    views_encoded_per_panorama: float
    seconds_per_panorama: float  # mean over the measured panoramas
    panorama_views_per_s: float
    encoded_views_per_s: float
    macs_reduction: float = 1.0
    wall_speedup: float = 1.0
    speedup_over_reduction: float = 1.0


@dataclass
class BenchResult:
    config: dict
    navigable_views_mean: float
    methods: list[MethodResult] = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps({"config": self.config, "navigable_views_mean": self.navigable_views_mean,
                           "methods": [asdict(m) for m in self.methods]}, indent=2)

    def table(self) -> str:
        head = "| method | autocast | GMACs/pano | GFLOPs/pano | views enc. | s/pano | views/s | MACs red. | wall speedup | speedup/red. |"
        rows = [head, "|" + "---|" * 10]
        for m in self.methods:
            rows.append(
                f"| {m.name} | {m.autocast} | {m.gmacs_per_panorama:.2f} | {m.gflops_per_panorama:.2f} | "
                f"{m.views_encoded_per_panorama:.1f} | {m.seconds_per_panorama:.3f} | {m.panorama_views_per_s:.1f} | "
                f"{m.macs_reduction:.2f}x | {m.wall_speedup:.2f}x | {m.speedup_over_reduction:.2f} |"
            )
        dev = self.config.get("device_info") or {}
        if dev.get("device", "cpu") != "cpu":
            rows += ["", f"Device: {dev['device']} ({dev.get('name')}, CUDA {dev.get('cuda')})"]
        cpu = self.config.get("cpu") or {}
        if cpu:
            rows.append("")
            rows.append(f"CPU: {cpu.get('model')}; torch {cpu.get('torch_cpu_capability')}, bf16 hardware "
                        f"{'yes' if cpu.get('bf16_hardware') else 'no'}; bf16 variants "
                        f"{'run' if self.config.get('bf16_run') else 'skipped'} ({self.config.get('bf16_reason')})")
        return "\n".join(rows)


def sample_navigable_sets(n: int, seed: int, data_dir: str | None, split: str) -> list[list[int]]:
    """Navigable-view sets of panoramas on real R2R ground-truth paths (or a fallback if data is absent)."""
    rng = random.Random(seed)
    if data_dir is not None:
        from .graph import load_graph

        ann = Path(data_dir) / "r2r" / f"R2R_{split}.json"
        if ann.is_file():
            items = json.loads(ann.read_text())
            rng.shuffle(items)
            out: list[list[int]] = []
            for item in items:
                g = load_graph(Path(data_dir) / "connectivity", item["scan"])
                vp = rng.choice(item["path"])
                views = g.navigable_views(vp)
                if views:
                    out.append(views)
                if len(out) == n:
                    return out
    # fallback: 2-6 random horizon-ish views
    return [sorted(rng.sample(range(12, 24), rng.randint(2, 6))) for _ in range(n)]


def load_weights(model: torch.nn.Module, path: str, trust: bool = False) -> None:
    """Load ``--weights`` (a reference checkpoint, or a plain timm-layout state dict; ``.pt`` or
    ``.safetensors``) into ``model``; a missing file, a file that is not a torch checkpoint, a pickle that
    needs a full unpickle without ``trust`` and weights of another architecture are the user's errors."""
    from .weights_io import load_torch_file

    state = load_torch_file(path, trust=trust, what="weights")
    state = state.get("vit", state) if isinstance(state, dict) else state
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise DataError(f"{path}: expected a state dict of tensors (or a reference checkpoint with 'vit')")
    try:
        model.load_state_dict({k: v.float() for k, v in state.items()})
    except RuntimeError as exc:  # missing / unexpected keys, size mismatches
        raise DataError(f"{path}: weights do not fit {type(model).__name__}: {' '.join(str(exc).split())[:300]}") from exc


def _methods(cfg: BenchConfig) -> dict[str, AdaptiveConfig]:
    out = {
        "base": AdaptiveConfig(),
        f"kext(k={cfg.k})": AdaptiveConfig(kext=KExtConfig(cfg.k)),
        f"kext(k={cfg.k})+thresholds": AdaptiveConfig(kext=KExtConfig(cfg.k), exit=ExitConfig(aggressiveness=cfg.aggressiveness)),
    }
    for r in cfg.tome_r:
        out[f"tome(r={r})"] = AdaptiveConfig(tome=ToMeConfig(r))
        out[f"kext(k={cfg.k})+tome(r={r})"] = AdaptiveConfig(kext=KExtConfig(cfg.k), tome=ToMeConfig(r))
    return out


def run_bench(cfg: BenchConfig, progress: bool = True) -> BenchResult:
    from .device import canonical, device_info, resolve_device

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device)  # DataError for cuda without a GPU, before the model is built
    torch.manual_seed(cfg.seed)
    model = create_model(cfg.model)
    if cfg.weights:
        load_weights(model, cfg.weights, trust=cfg.trust_checkpoint)
    model.eval().to(device)
    size = model.cfg.img_size
    rng = np.random.default_rng(cfg.seed)
    navsets = sample_navigable_sets(cfg.panoramas, cfg.seed, cfg.data_dir, cfg.split)
    # smooth random images (low-frequency noise upsampled) look more like photos than white noise does
    panos = []
    for _ in navsets:
        low = rng.integers(0, 256, (36, size // 16, size // 16, 3)).astype(np.uint8)
        panos.append(np.repeat(np.repeat(low, 16, 1), 16, 2))
    from .backends import cpu_features

    cpu = cpu_features()
    # bf16 hardware where the encoder runs: the CPU's AMX / AVX512-BF16, or a GPU's bf16 units (Ampere on)
    bf16_hw = cpu["bf16_hardware"] if device.type == "cpu" else bool(torch.cuda.is_bf16_supported())
    with_bf16 = bf16_hw if cfg.bf16 is None else bool(cfg.bf16)
    variants: list[tuple[str, str, AdaptiveConfig]] = []
    for name, mc in _methods(cfg).items():
        variants.append((name, "fp32", mc))
        if with_bf16:
            variants.append((name, "bf16", replace(mc, autocast=torch.bfloat16)))
    encoders = [AdaptivePanoramaEncoder(model, v) for _, _, v in variants]
    times = [[] for _ in variants]
    macs = [[] for _ in variants]
    flops = [[] for _ in variants]
    encoded = [[] for _ in variants]
    passes = cfg.warmup + cfg.repeats
    bar = tqdm(total=passes * len(panos) * len(variants), desc=f"bench {cfg.model}", disable=not progress)
    for rep in range(passes):
        for pano, nav in zip(panos, navsets):
            for i, enc in enumerate(encoders):
                res = enc.encode(pano, nav)
                bar.update()
                if rep < cfg.warmup:
                    continue
                times[i].append(res.seconds)
                # each encoder's own cost model: a merging one prices its shrinking token count
                macs[i].append(res.macs(enc.cost, "paper"))
                flops[i].append(sum(enc.cost.flop_counter_flops(int(l)) for l in res.layers))
                encoded[i].append(int((res.layers > 0).sum()))
    bar.close()
    out = BenchResult({**asdict(cfg), "device": canonical(cfg.device)}, float(np.mean([len(n) for n in navsets])))
    out.config["device_info"] = device_info(device)
    out.config["cpu"] = cpu
    out.config["bf16_run"] = with_bf16
    out.config["bf16_reason"] = ("asked" if cfg.bf16 is not None else
                                 "auto: the GPU supports bf16" if with_bf16 and device.type != "cpu" else
                                 "auto: the CPU has bf16 hardware" if with_bf16 else
                                 "auto: the GPU has no bf16 support" if device.type != "cpu" else
                                 "auto: no bf16 hardware (AMX-BF16 / AVX512-BF16), so bf16 would be emulated and slower")
    base_by_ac: dict[str, MethodResult] = {}
    for (name, ac, _), t, m, f, e in zip(variants, times, macs, flops, encoded):
        med = float(np.mean(t))
        r = MethodResult(name, ac, float(np.mean(m)) / 1e9, float(np.mean(f)) / 1e9, float(np.mean(e)), med,
                         36 / med, float(np.mean(e)) / med)
        if name == "base":
            base_by_ac[ac] = r
        out.methods.append(r)
    for r in out.methods:
        b = base_by_ac[r.autocast]
        r.macs_reduction = b.gmacs_per_panorama / r.gmacs_per_panorama
        r.wall_speedup = b.seconds_per_panorama / r.seconds_per_panorama
        r.speedup_over_reduction = r.wall_speedup / r.macs_reduction
    if "fp32" in base_by_ac and "bf16" in base_by_ac:
        out.config["bf16_base_speedup_over_fp32"] = base_by_ac["fp32"].seconds_per_panorama / base_by_ac["bf16"].seconds_per_panorama
    return out
