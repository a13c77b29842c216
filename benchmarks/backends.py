"""CPU backends for the encoder, side by side in one run: wall time per panorama, speed-up over eager fp32
and feature cosine vs eager fp32, each backend run block by block through the adaptive encoder (so the
budgeted-batch exits and k-extension are the encoder's own code on top of every backend).

    OMP_NUM_THREADS=1 python benchmarks/backends.py --model reference --world worlds/default \
        --panoramas 8 --repeats 7 --out benchmarks/results/backends/reference
    OMP_NUM_THREADS=1 python benchmarks/backends.py --model vit-b16 --world worlds/default \
        --panoramas 2 --repeats 3 --methods kext --out benchmarks/results/backends/vit_b16

Panoramas are real views of the embedded world (val_unseen viewpoints on annotated paths, with their real
navigable views); calibration images for ``openvino-int8`` come from other viewpoints than the timed ones.
Every repeat encodes every panorama with every backend and method, the backend order rotated per repeat,
so drift and the other jobs on the machine hit all backends alike. Speed-ups are paired per repeat (eager's
seconds in that repeat over the backend's); the table gives their median and min-max over repeats. The
ViT-B/16 has random weights (its views never reach the rank thresholds, so only the no-exit methods mean
anything there) and runs fewer repeats.
"""

from __future__ import annotations

import argparse
import json
import platform
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from avln.backends import BACKENDS, BackendUnavailable, apply_backend, available_backends, cpu_features
from avln.encoder import AdaptiveConfig, AdaptivePanoramaEncoder
from avln.mechanisms.early_exit import ExitConfig
from avln.mechanisms.kext import KExtConfig
from avln.models.vit import create_model, preprocess

METHODS = {
    "base": AdaptiveConfig(),
    "kext": AdaptiveConfig(kext=KExtConfig(4)),
    "kext+thresholds": AdaptiveConfig(kext=KExtConfig(4), exit=ExitConfig(mode="rank", aggressiveness=9e-4)),
}


def load_panoramas(world: Path, n: int, calib: int, seed: int, size: int) -> tuple[list, list, np.ndarray]:
    """(timed panoramas, their navigable views, calibration views (M, size, size, 3)) from the world."""
    from avln.datasets import load_dataset
    from avln.episodes import GraphEnv
    from avln.sources import open_source

    items = load_dataset("r2r", "val_unseen", world)
    rng = random.Random(seed)
    rng.shuffle(items)
    store = open_source("world", world)
    env = GraphEnv(world / "connectivity")
    picks: list[tuple[str, str]] = []
    for it in items:
        key = (it.scan, rng.choice(list(it.path)))
        if key not in picks:
            picks.append(key)
        if len(picks) == n + calib:
            break
    panos, navs = [], []
    for scan, vp in picks[:n]:
        panos.append(_resize(store.panorama(scan, vp), size))
        navs.append(env.graph(scan).navigable_views(vp))
    cal = [_resize(store.panorama(s, v), size)[rng.sample(range(36), 8)] for s, v in picks[n:]]
    return panos, navs, np.concatenate(cal) if cal else np.zeros((0, size, size, 3), np.uint8)


def _resize(images: np.ndarray, size: int) -> np.ndarray:
    """Views at the model's input size (the world renders 112 px; ViT-B/16 wants 224)."""
    if images.shape[1] == size:
        return images
    t = torch.from_numpy(images).permute(0, 3, 1, 2).float()
    t = F.interpolate(t, size=(size, size), mode="bilinear", align_corners=False)
    return t.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous().numpy()


def build_model(name: str, seed: int):
    if name == "reference":
        from avln.agent.checkpoint import load_reference

        return load_reference().vit.eval()
    torch.manual_seed(seed)
    return create_model(name).eval()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="reference", help="reference (the shipped ViT-Tiny/112) or vit-tiny, vit-b16 (random)")
    ap.add_argument("--world", default="worlds/default")
    ap.add_argument("--backends", default=",".join(BACKENDS))
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--panoramas", type=int, default=8)
    ap.add_argument("--calibration-panoramas", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--warmup", type=int, default=1, help="untimed passes first (runtimes build kernels per shape)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write OUT.json and OUT.md")
    ap.add_argument("--compare", nargs=2, metavar=("EAGER_JSON", "BACKEND_JSON"), default=None,
                    help="instead of timing: pair two `avln eval --json` reports of the same episodes (eager and "
                         "--backend X) episode by episode: SR of each method on both, paired SR difference, ms/step ratio")
    args = ap.parse_args(argv)
    if args.compare:
        return compare_evals(*args.compare, out=args.out, argv=argv)

    torch.set_num_threads(args.threads)
    try:  # no pool of compile worker processes next to a single-thread measurement
        import torch._inductor.config as inductor_config

        inductor_config.compile_threads = 1
    except ImportError:
        pass
    vit = build_model(args.model, args.seed)
    size = vit.cfg.img_size
    panos, navs, cal_views = load_panoramas(Path(args.world), args.panoramas, args.calibration_panoramas, args.seed, size)
    methods = [m for m in args.methods.split(",") if m]
    wanted = [b for b in args.backends.split(",") if b]
    avail = available_backends()
    models, convert_s, skipped = {}, {}, {}
    for b in wanted:
        t0 = time.perf_counter()
        try:
            models[b] = apply_backend(vit, b, threads=args.threads,
                                      calibration=preprocess(cal_views) if b == "openvino-int8" else None)
        except BackendUnavailable as exc:
            skipped[b] = str(exc)
            continue
        convert_s[b] = time.perf_counter() - t0
        print(f"{b}: converted in {convert_s[b]:.1f} s", file=sys.stderr)
    names = list(models)
    enc = {(b, m): AdaptivePanoramaEncoder(models[b], METHODS[m]) for b in names for m in methods}
    # seconds[b][m][rep] = total over panoramas; features of the last timed pass for the cosines
    seconds = {b: {m: [] for m in methods} for b in names}
    feats: dict[tuple[str, str, int], torch.Tensor] = {}
    layers: dict[tuple[str, str, int], np.ndarray] = {}
    rows: dict[tuple[str, int], list[int]] = {}
    start = time.perf_counter()
    for rep in range(args.warmup + args.repeats):
        order = names[rep % len(names):] + names[: rep % len(names)]
        tot = {(b, m): 0.0 for b in names for m in methods}
        for pi, (pano, nav) in enumerate(zip(panos, navs)):
            for b in order:
                for m in methods:
                    res = enc[b, m].encode(pano, nav)
                    tot[b, m] += res.seconds
                    if rep == args.warmup + args.repeats - 1:
                        feats[b, m, pi] = res.features.clone()
                        layers[b, m, pi] = res.layers.copy()
                        rows[m, pi] = [int(v) for v in np.flatnonzero(res.layers > 0)]
        if rep >= args.warmup:
            for (b, m), t in tot.items():
                seconds[b][m].append(t / len(panos))
        print(f"pass {rep + 1}/{args.warmup + args.repeats} ({time.perf_counter() - start:.0f} s)", file=sys.stderr)

    results = []
    for b in names:
        for m in methods:
            base = np.array(seconds["eager"][m]) if "eager" in seconds else None
            own = np.array(seconds[b][m])
            cos = []
            same_layers = 0
            views = 0
            for pi in range(len(panos)):
                enc_rows = rows[m, pi]
                if "eager" in names and enc_rows:
                    ref, got = feats["eager", m, pi][enc_rows], feats[b, m, pi][enc_rows]
                    cos.append(F.cosine_similarity(got, ref, dim=1).numpy())
                    same_layers += int((layers[b, m, pi] == layers["eager", m, pi]).sum())
                    views += 36
            cos_all = np.concatenate(cos) if cos else np.array([np.nan])
            ratio = base / own if base is not None else np.array([np.nan])
            results.append({
                "backend": b, "method": m, "views_encoded_per_panorama": float(np.mean([len(rows[m, p]) for p in range(len(panos))])),
                "seconds_per_panorama_median": float(np.median(own)), "seconds_per_panorama_min": float(own.min()),
                "seconds_per_panorama_max": float(own.max()),
                "speedup_median": float(np.median(ratio)), "speedup_min": float(ratio.min()), "speedup_max": float(ratio.max()),
                "cosine_min": float(cos_all.min()), "cosine_mean": float(cos_all.mean()),
                "same_exit_layer_share": same_layers / views if views else None,
                "convert_seconds": convert_s[b],
            })
    report = {
        "command": "OMP_NUM_THREADS=1 python benchmarks/backends.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "model": args.model, "img_size": size, "tokens": vit.cfg.num_tokens, "threads": args.threads,
        "panoramas": len(panos), "repeats": args.repeats, "warmup": args.warmup,
        "navigable_views_mean": float(np.mean([len(n) for n in navs])),
        "cpu": cpu_features(), "platform": platform.platform(), "torch": torch.__version__,
        "versions": _versions(), "available": avail, "skipped": skipped, "results": results,
    }
    table = markdown(report)
    print(table)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
        out.with_suffix(".md").write_text(f"`{report['command']}`\n\n{table}\n")
    return 0


def compare_evals(eager_json: str, backend_json: str, out: str | None, argv: list[str] | None) -> int:
    """SR per method on eager and on a backend, their paired difference on the same episodes (bootstrap
    interval, McNemar), and the wall ms/step ratio; plus ``all`` on the backend against eager ``base``."""
    from avln.paired import mcnemar, paired_difference

    def load(path: str) -> tuple[dict, dict[str, dict[str, dict]]]:
        report = json.loads(Path(path).read_text())
        eps: dict[str, dict[str, dict]] = {}
        for line in Path(path).with_suffix(".episodes.jsonl").read_text().splitlines():
            rec = json.loads(line)
            eps.setdefault(rec["label"], {})[rec["episode_id"]] = rec
        return report, eps

    (rep_a, eps_a), (rep_b, eps_b) = load(eager_json), load(backend_json)
    rows_a = {r["method"]: r for r in rep_a["results"]}
    rows_b = {r["method"]: r for r in rep_b["results"]}
    lines = []
    for m in rows_a:
        if m not in rows_b:
            continue
        ids = sorted(set(eps_a[m]) & set(eps_b[m]))
        sa = np.array([eps_a[m][e]["metrics"]["SR"] for e in ids])
        sb = np.array([eps_b[m][e]["metrics"]["SR"] for e in ids])
        same_path = float(np.mean([eps_a[m][e]["trajectory"] == eps_b[m][e]["trajectory"] for e in ids]))
        d = paired_difference(100 * sa, 100 * sb)
        lines.append({"method": m, "episodes": len(ids), "SR_eager": 100 * sa.mean(), "SR_backend": 100 * sb.mean(),
                      "SR_diff": d["diff"], "SR_diff_ci": [d["ci_low"], d["ci_high"]], "mcnemar_p": mcnemar(sa, sb)["p_exact"],
                      "same_trajectory_share": same_path,
                      "ms_per_step_eager": rows_a[m]["wall_ms_per_step"], "ms_per_step_backend": rows_b[m]["wall_ms_per_step"],
                      "encoder_ms_per_step_eager": rows_a[m]["encoder_ms_per_step"],
                      "encoder_ms_per_step_backend": rows_b[m]["encoder_ms_per_step"]})
    for r in lines:
        r["wall_speedup"] = r["ms_per_step_eager"] / r["ms_per_step_backend"]
        r["encoder_speedup"] = r["encoder_ms_per_step_eager"] / r["encoder_ms_per_step_backend"]
    head = {"eager": eager_json, "backend": backend_json, "rows": lines,
            "command": "python benchmarks/backends.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    if "base" in rows_a and "all" in rows_b:
        head["all_on_backend_over_eager_base_wall"] = rows_a["base"]["wall_ms_per_step"] / rows_b["all"]["wall_ms_per_step"]
        head["all_on_backend_over_eager_base_encoder"] = rows_a["base"]["encoder_ms_per_step"] / rows_b["all"]["encoder_ms_per_step"]
    md = ["| method | episodes | SR eager | SR backend | paired SR diff [95% CI] (McNemar p) | same trajectory | "
          "ms/step eager | ms/step backend | wall speed-up | encoder speed-up |", "|" + "---|" * 10]
    for r in lines:
        md.append(f"| {r['method']} | {r['episodes']} | {r['SR_eager']:.1f} | {r['SR_backend']:.1f} | {r['SR_diff']:+.1f} "
                  f"[{r['SR_diff_ci'][0]:+.1f}, {r['SR_diff_ci'][1]:+.1f}] (p {r['mcnemar_p']:.2g}) | "
                  f"{100 * r['same_trajectory_share']:.0f}% | {r['ms_per_step_eager']:.0f} | {r['ms_per_step_backend']:.0f} | "
                  f"{r['wall_speedup']:.2f}x | {r['encoder_speedup']:.2f}x |")
    if "all_on_backend_over_eager_base_wall" in head:
        md.append(f"\n`all` on the backend over eager `base`: {head['all_on_backend_over_eager_base_wall']:.2f}x wall "
                  f"(encoder alone {head['all_on_backend_over_eager_base_encoder']:.2f}x)")
    table = "\n".join(md)
    print(table)
    if out:
        Path(out).with_suffix(".json").write_text(json.dumps(head, indent=2) + "\n")
        Path(out).with_suffix(".md").write_text(f"`{head['command']}`\n\n{table}\n")
    return 0


def _versions() -> dict[str, str | None]:
    import importlib.metadata as md

    out = {}
    for pkg in ("onnxruntime", "onnx", "openvino", "nncf"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def markdown(report: dict) -> str:
    head = ("| backend | method | views enc. | s/pano (median) | speed-up vs eager (median [min, max]) | "
            "cosine vs eager (min / mean) | same exit layer | convert s |")
    lines = [head, "|" + "---|" * 8]
    for r in report["results"]:
        same = "" if r["same_exit_layer_share"] is None else f"{100 * r['same_exit_layer_share']:.1f}%"
        lines.append(f"| {r['backend']} | {r['method']} | {r['views_encoded_per_panorama']:.1f} | "
                     f"{r['seconds_per_panorama_median']:.3f} | {r['speedup_median']:.2f}x "
                     f"[{r['speedup_min']:.2f}, {r['speedup_max']:.2f}] | {r['cosine_min']:.5f} / {r['cosine_mean']:.5f} | "
                     f"{same} | {r['convert_seconds']:.0f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
