"""``avln bench encoder``: MACs reduction vs wall-clock speedup of the adaptive encoder."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from ..cli_common import add_device_argument, add_trust_argument, ints
from ..models.vit import MODELS


def default_data_dir() -> str | None:
    """``$AVLN_DATA_DIR``, else ``../shared/data`` if it exists."""
    env = os.environ.get("AVLN_DATA_DIR")
    if env:
        return env
    guess = Path("..") / "shared" / "data"
    return str(guess) if guess.is_dir() else None


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("bench", help="micro-benchmarks")
    bsub = parser.add_subparsers(dest="bench_command", required=True)
    enc = bsub.add_parser("encoder", help="base vs k-extension vs k-extension+thresholds (and ToMe with --tome-r) on one encoder")
    enc.add_argument("--model", choices=sorted(MODELS), default="vit-b16")
    enc.add_argument("--k", type=int, default=4)
    enc.add_argument("--aggressiveness", type=float, default=9e-4)
    enc.add_argument("--panoramas", type=int, default=6, help="measured panoramas per method")
    enc.add_argument("--warmup", type=int, default=1, help="untimed passes over all panoramas")
    enc.add_argument("--repeats", type=int, default=1, help="timed passes over all panoramas")
    enc.add_argument("--seed", type=int, default=0)
    enc.add_argument("--data-dir", default=default_data_dir(), help="dir with connectivity/ and r2r/ (navigable-view sets)")
    enc.add_argument("--bf16", choices=["auto", "on", "off"], default="auto",
                     help="bf16 autocast variants: auto (default: only where the CPU has AMX-BF16 / AVX512-BF16; "
                          "emulated bf16 is several times slower than fp32), on, off")
    enc.add_argument("--no-bf16", action="store_true", help="same as --bf16 off")
    enc.add_argument("--threads", type=int, default=None)
    enc.add_argument("--weights", default=None,
                     help="state dict (timm layout; .pt or .safetensors) to load into the encoder")
    add_trust_argument(enc)
    enc.add_argument("--tome-r", type=ints, default=(),
                     help="ToMe r values (e.g. 4 or 8,16): add tome(r) and kext(k)+tome(r) (token merging inside the ViT)")
    add_device_argument(enc)
    enc.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    enc.add_argument("--out", default=None, help="also write the JSON here")
    enc.set_defaults(func=run_encoder)


def run_encoder(args: argparse.Namespace) -> int:
    from ..bench import BenchConfig, run_bench

    cfg = BenchConfig(model=args.model, k=args.k, aggressiveness=args.aggressiveness, panoramas=args.panoramas,
                      warmup=args.warmup, repeats=args.repeats, seed=args.seed, data_dir=args.data_dir, bf16=False if args.no_bf16 else {"auto": None, "on": True, "off": False}[args.bf16],
                      threads=args.threads, weights=args.weights,
                      trust_checkpoint=args.trust_checkpoint, tome_r=tuple(args.tome_r),
                      device=getattr(args, "device", "cpu"))
    result = run_bench(cfg, progress=not args.json)
    text = result.to_json()
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    if args.json:
        obj = json.loads(text)
        obj["macs_reduction"] = {m["name"] + ("" if m["autocast"] == "fp32" else "@bf16"): m["macs_reduction"] for m in obj["methods"]}
        obj["wall_speedup"] = {m["name"] + ("" if m["autocast"] == "fp32" else "@bf16"): m["wall_speedup"] for m in obj["methods"]}
        print(json.dumps(obj, indent=2))
    else:
        print(result.table())
    return 0
