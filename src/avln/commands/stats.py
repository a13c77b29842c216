"""``avln stats DATASET --split SPLIT``: dataset and k-extension statistics (see :mod:`avln.stats`)."""

from __future__ import annotations

import argparse
import json

from ..datasets import DATA_DIR_ENV, DATASETS


def _parse_ks(text: str) -> list[int]:
    try:
        ks = [int(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--ks expects comma-separated integers, got {text!r}") from exc
    if not ks or min(ks) < 0:
        raise argparse.ArgumentTypeError(f"--ks expects non-negative integers, got {text!r}")
    return ks


def run(args: argparse.Namespace) -> int:
    from ..stats import dataset_stats, format_stats

    stats = dataset_stats(args.dataset, args.split, args.data_dir, ks=args.ks)
    print(json.dumps(stats, indent=2) if args.json else format_stats(stats))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("stats", help="dataset statistics: path lengths, navigable views, k-extension savings")
    parser.add_argument("dataset", choices=DATASETS)
    parser.add_argument("--split", default="val_unseen", help="annotation split (default: val_unseen)")
    parser.add_argument(
        "--data-dir",
        default=None,
        help=f"data directory (default: ${DATA_DIR_ENV}, else ../shared/data from the current directory)",
    )
    parser.add_argument("--ks", type=_parse_ks, default=list(range(7)), help="k values, e.g. 0,1,2 (default 0..6)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    parser.set_defaults(func=run)
