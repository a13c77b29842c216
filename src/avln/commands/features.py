"""``avln features export`` / ``avln features diff``: HAMT/DUET view-feature files (see :mod:`avln.features_io`).

``export`` writes the adaptive encoder's per-viewpoint output in the layout HAMT and DUET read
(``<scan>_<viewpoint>`` -> (36, D)), with a compute sidecar; ``diff`` compares two such files view by
view. Reading a file back into ``avln eval`` is ``avln eval --features FILE``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from ..cli_common import add_device_argument, add_trust_argument, add_world_argument, floats, key_value, strs

if TYPE_CHECKING:
    from ..distributed import Group


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("features", help="HAMT/DUET feature files: export adaptive features, compare files")
    fsub = parser.add_subparsers(dest="features_command", required=True)

    e = fsub.add_parser("export", help="write the adaptive encoder's (36, D) features per viewpoint in HAMT/DUET layout")
    add_world_argument(e, "world or data directory: connectivity/ (+ r2r/ for --split) (avln world build; or "
                          "../shared/data with --source mattersim)")
    e.add_argument("--source", default="world", choices=["world", "mattersim", "habitat"],
                   help="where panoramas come from, as avln eval takes it (see avln.sources.open_source)")
    e.add_argument("--source-option", action="append", type=key_value, default=[], metavar="KEY=VALUE",
                   help="e.g. mp3d_dir=DIR for mattersim, scenes_dir=DIR for habitat, size=224 (repeatable)")
    e.add_argument("--agent", default="reference",
                   help="whose backbone encodes: 'reference' (the shipped ViT, 192 wide) or package.module:factory "
                        "returning an AgentBundle with a backbone (ignored with --weights)")
    e.add_argument("--agent-option", action="append", type=key_value, default=[], metavar="KEY=VALUE")
    e.add_argument("--checkpoint", default=None, help="reference checkpoint (default: the shipped one)")
    e.add_argument("--weights", default=None,
                   help="timm ViT state dict (.pt or .safetensors; HAMT checkpoints with wrapper prefixes too) to encode "
                        "with instead of the agent's backbone: your ViT-B/16 makes a file an unmodified HAMT/DUET can "
                        "read. A .pt that holds more than tensors (HAMT's vit_step_22000.pt carries its training "
                        "args) is refused: convert it once with `avln features convert-weights IN.pt --out "
                        "vit.safetensors --trust-checkpoint`, or pass --trust-checkpoint")
    add_trust_argument(e)
    e.add_argument("--num-heads", type=int, default=None, help="--weights: attention heads (default width / 64)")
    e.add_argument("--mean", type=floats, default=None, help="normalisation mean (default ImageNet's 0.485,0.456,0.406)")
    e.add_argument("--std", type=floats, default=None, help="normalisation std (default ImageNet's 0.229,0.224,0.225)")
    e.add_argument("--method", default="base",
                   help="one method without the cache: base, kext, mue, thresholds or '+'-joined (e.g. kext+thresholds)")
    e.add_argument("--k", type=int, default=4, help="k-extension k")
    e.add_argument("--kext-mode", choices=["index", "angular", "random"], default="index")
    e.add_argument("--aggressiveness", type=float, default=9e-4, help="A in T = exp(-A R)")
    e.add_argument("--mue-threshold", type=float, default=0.99, help="plain MuE threshold")
    e.add_argument("--split", default=None, help="only the scans of this R2R split (default: every scan)")
    e.add_argument("--scans", type=strs, default=None, help="only these scans (comma list)")
    e.add_argument("--limit", type=int, default=None, help="first N viewpoints only (a quick trial)")
    e.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    e.add_argument("--no-progress", action="store_true")
    e.add_argument("--procs", type=int, default=1,
                   help="shard the viewpoints over N processes on this machine (as `avln eval --procs`; under "
                        "torchrun leave it at 1); rank 0 writes the file, with the one-process contents")
    add_device_argument(e)
    e.add_argument("--out", required=True, help="the HDF5 file to write (compute goes to OUT.json); viewpoints are "
                                                "logged to OUT.partial.jsonl as they are encoded (see --resume)")
    e.add_argument("--resume", action="store_true",
                   help="continue the killed export of the same --out and settings from its progress log (refused if "
                        "the settings differ); the file equals an uninterrupted export's")
    e.set_defaults(func=run_export)

    c = fsub.add_parser("convert-weights",
                        help="a checkpoint's timm-layout ViT weights as .safetensors (read once, then no unpickle again)")
    c.add_argument("weights", help="the .pt checkpoint (timm ViT state dict, HAMT-style, or an avln reference checkpoint)")
    c.add_argument("--out", required=True, help="the .safetensors file to write")
    c.add_argument("--all-tensors", action="store_true",
                   help="keep every top-level tensor as it is (default: the ViT's weights, wrapper prefixes stripped)")
    add_trust_argument(c)
    c.set_defaults(func=run_convert)

    d = fsub.add_parser("diff", help="per-view cosine and max abs difference of two HAMT/DUET feature files")
    d.add_argument("a")
    d.add_argument("b")
    d.add_argument("--columns", type=int, default=None,
                   help="compare the first N columns (e.g. 768 of a HAMT file saved with image logits)")
    d.add_argument("--json", action="store_true", help="print the report as JSON")
    d.set_defaults(func=run_diff)


def run_convert(args: argparse.Namespace) -> int:
    from ..errors import DataError
    from ..weights_io import convert_to_safetensors, is_safetensors

    if not is_safetensors(args.out):
        raise DataError(f"--out {args.out}: the converted file must end in .safetensors")
    out, count = convert_to_safetensors(args.weights, args.out, trust=args.trust_checkpoint,
                                        vit_only=not args.all_tensors)
    print(f"wrote {out} ({count} tensors); use it as --weights {out}")
    return 0


def scan_list(world: Path, split: str | None, scans: tuple[str, ...] | None) -> list[str]:
    """The scans to export: ``--scans``, else those of ``--split``, else every scan of the data directory
    (``connectivity/scans.txt``, else every ``*_connectivity.json``), as HAMT's precompute walks them."""
    from ..errors import DataError

    if scans:
        return list(scans)
    if split:
        from ..datasets import load_dataset

        return sorted({it.scan for it in load_dataset("r2r", split, world)})
    listing = world / "connectivity" / "scans.txt"
    if listing.is_file():
        return [s for s in listing.read_text().split() if s]
    found = sorted(p.name[: -len("_connectivity.json")] for p in (world / "connectivity").glob("*_connectivity.json"))
    if not found:
        raise DataError(f"no navigation graphs in {world / 'connectivity'}")
    return found


def input_side(backbone) -> int | None:
    """The square input size a backbone was built for (our ViT's config, a timm ViT's patch embedding)."""
    cfg = getattr(backbone, "cfg", None)
    if cfg is not None and getattr(cfg, "img_size", None):
        return int(cfg.img_size)
    size = getattr(getattr(backbone, "patch_embed", None), "img_size", None)
    if isinstance(size, (tuple, list)) and len(size) == 2 and size[0] == size[1]:
        return int(size[0])
    return int(size) if isinstance(size, int) else None


def run_export(args: argparse.Namespace) -> int:
    import torch

    from ..device import canonical
    from ..distributed import env_world, launch
    from ..evaluation import method_config
    from ..features_io import export_chunk, refuse_cache
    from ..errors import MissingDataError

    if args.threads:
        torch.set_num_threads(args.threads)
    world = Path(args.world)
    if not world.is_dir():
        raise MissingDataError(f"world {world} not found: build it with `avln world build --out {world}`")
    refuse_cache(args.method)  # before any model or panorama is loaded (or any process started)
    canonical(getattr(args, "device", "cpu"))  # cuda without a GPU too
    method_config(args.method, _export_params(args))  # bad names / values are refused here too
    if getattr(args, "procs", 1) > 1 or env_world() > 1:
        export_chunk()  # a bad AVLN_EXPORT_CHUNK too
    return launch(_export, args, getattr(args, "procs", 1), args.threads, what="a feature-export rank")


def _export_params(args: argparse.Namespace):
    from ..evaluation import MethodParams

    return MethodParams(k=args.k, kext_mode=args.kext_mode, aggressiveness=args.aggressiveness,
                        mue_threshold=args.mue_threshold)


def _export(args: argparse.Namespace, group: "Group | None") -> int:
    """One rank's export: every rank loads the source and the backbone and encodes its block of the
    viewpoints; rank 0 writes the file and prints (:func:`avln.features_io.export_features`)."""
    import functools

    import numpy as np
    import torch

    from ..device import resolve_device
    from ..features_io import Preprocessing, backbone_from_weights, export_features, scan_viewpoints
    from ..errors import DataError
    from ..models.vit import IMAGENET_MEAN, IMAGENET_STD, preprocess as default_preprocess
    from ..sources import ResizedPanoramas, open_source

    world = Path(args.world)
    params = _export_params(args)
    device = resolve_device(getattr(args, "device", "cpu"), group)  # each rank its own GPU under torchrun
    keys = scan_viewpoints(world / "connectivity", scan_list(world, args.split, args.scans))
    if args.limit is not None:
        keys = keys[: max(0, args.limit)]
    if not keys:
        raise DataError("no viewpoints to export")
    source = open_source(args.source, world, dict(args.source_option))
    view_size = tuple(int(v) for v in np.asarray(source.panorama(*keys[0])).shape[1:3])

    provenance: dict = {"source": args.source, "source_options": dict(args.source_option), "world": str(world)}
    if args.weights:
        backbone, preprocess = backbone_from_weights(args.weights, args.num_heads, trust=args.trust_checkpoint), None
        provenance["weights"] = str(args.weights)
    else:
        from ..agents import load_agent
        from ..interfaces import AgentContext

        bundle = load_agent(args.agent, AgentContext(str(world), args.checkpoint, view_size, dict(args.agent_option),
                                                     device=str(device)))
        if bundle.backbone is None:
            raise DataError(f"agent {args.agent!r} reads precomputed features and has no backbone to encode with; "
                            "pass --weights")
        backbone, preprocess = bundle.backbone, bundle.preprocess
        provenance["weights"] = f"agent {args.agent}" + (f", checkpoint {args.checkpoint}" if args.checkpoint else
                                                         " (shipped checkpoint)" if args.agent == "reference" else "")
    mean, std = tuple(args.mean or IMAGENET_MEAN), tuple(args.std or IMAGENET_STD)
    if len(mean) != 3 or len(std) != 3:
        raise DataError("--mean and --std take three values (R,G,B)")
    if preprocess is not None and (args.mean or args.std):
        raise DataError(f"agent {args.agent!r} brings its own preprocess; --mean / --std apply to the default one")
    custom = preprocess is not None  # the agent's own: avln cannot say what it does
    if preprocess is None and (args.mean or args.std):
        preprocess = functools.partial(default_preprocess, mean=mean, std=std)

    backbone = backbone.to(device) if isinstance(backbone, torch.nn.Module) else backbone
    side = input_side(backbone)
    panorama, input_size, resize = source.panorama, view_size, "none"
    if side is not None and view_size != (side, side):
        panorama = ResizedPanoramas(source, side).panorama
        input_size, resize = (side, side), "bilinear, antialiased (avln.sources.ResizedPanoramas)"
    prep = Preprocessing(view_size, input_size, resize, None if custom else mean, None if custom else std,
                         getattr(preprocess, "__qualname__", type(preprocess).__name__) if custom else None)
    summary = export_features(args.out, backbone, panorama, world / "connectivity", keys, args.method, params,
                              preprocess, prep, provenance, progress=not args.no_progress, group=group,
                              resume=getattr(args, "resume", False))
    if summary is None:  # not the main rank: rank 0 wrote the file
        return 0
    t = summary.totals
    views = t["views_per_viewpoint"]
    print(f"wrote {summary.path} ({summary.viewpoints} viewpoints, (36, {summary.dim}) float32, method {args.method}) "
          f"and {summary.sidecar}: {t['GMACs_per_viewpoint']:.3f} GMACs per viewpoint, views full/exited/masked "
          f"{views['full']:.1f}/{views['exited']:.1f}/{views['masked']:.1f}", file=sys.stderr)
    return 0


def run_diff(args: argparse.Namespace) -> int:
    from ..features_io import diff_feature_files, diff_text

    report = diff_feature_files(args.a, args.b, columns=args.columns, progress=not args.json)
    print(json.dumps(report, indent=2) if args.json else diff_text(report))
    return 0
