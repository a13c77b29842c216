"""``avln world {build,show,map}``: build the embedded world and look at it."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from ..registry import Registry


def _build(args: argparse.Namespace) -> int:
    from avln.world.build import WorldConfig, build_world

    cfg = WorldConfig.from_preset(args.preset, seed=args.seed, image_size=args.image_size,
                                  workers=args.workers)
    if args.houses is not None:
        cfg = cfg.with_houses(args.houses)
    t0 = time.perf_counter()
    meta = build_world(cfg, args.out, progress=not args.quiet, force=not args.keep)
    c = meta["counts"]
    per = meta["render_seconds_per_panorama"]
    reused = sum(bool(h.get("reused")) for h in meta["houses"].values())
    print(f"built {c['houses']} houses ({reused} stores kept), {c['viewpoints']} viewpoints, instructions "
          f"{c['instructions']} in {time.perf_counter() - t0:.1f} s"
          + (f" ({per:.3f} s per panorama incl. labels)" if per is not None else "") + f" -> {args.out}")
    return 0


def _objects(args: argparse.Namespace) -> int:
    from avln.world.objects import write_objects

    t0 = time.perf_counter()
    counts = write_objects(args.world, args.scan or None)
    print(f"wrote object sidecars of {len(counts)} houses ({sum(counts.values())} sightings) in "
          f"{time.perf_counter() - t0:.1f} s -> {Path(args.world) / 'objects'}")
    return 0


#: ``avln world tasks --kind``: which generator writes each kind (module:function(world_dir) -> counts)
TASK_KINDS: Registry[str] = Registry("task kind", {"reverie": "avln.world.object_tasks:write_reverie",
                                                   "soon": "avln.world.object_tasks:write_soon",
                                                   "cvdn": "avln.world.dialog:write_ndh"})


def _tasks(args: argparse.Namespace) -> int:
    import importlib

    from avln.graph import DataError

    if args.out is not None and args.format != "public":
        raise DataError("--out is for --format public (avln-layout files are written into the world)")
    t0 = time.perf_counter()
    for kind in args.kind:
        module, _, func = TASK_KINDS.get(kind).partition(":")
        public = kind == "soon" and args.format == "public"  # reverie / cvdn files are in public layouts anyway
        options = {"layout": "public", "out_dir": args.out} if public else {}
        counts = getattr(importlib.import_module(module), func)(args.world, **options)
        where = Path(args.out or args.world) / kind / ("bert_enc" if public else "")
        print(f"{kind}: instructions {counts} in {time.perf_counter() - t0:.1f} s -> {where}")
    return 0


def _show(args: argparse.Namespace) -> int:
    from avln.world.store import PanoramaStore
    from avln.world.viz import panorama_montage, save_png

    with PanoramaStore(args.dir) as store:
        pano = store.panorama(args.scan, args.viewpoint)
    save_png(panorama_montage(pano), args.out)
    print(f"wrote {args.out} (3 rows x 12 views; top row +30 deg, columns heading 0..330 deg clockwise from +y)")
    return 0


def _map(args: argparse.Namespace) -> int:
    from avln.graph import DataError, load_graph
    from avln.world.house import load_house
    from avln.world.viz import draw_map

    root = Path(args.dir)
    graph = load_graph(root / "connectivity", args.scan)
    house = load_house(root / "houses" / f"{args.scan}.json")
    path, title = [], args.scan
    if args.path_id is not None:
        for split in ("train", "val_seen", "val_unseen"):
            f = root / "r2r" / f"R2R_{split}.json"
            for item in json.loads(f.read_text()) if f.is_file() else []:
                if item["path_id"] == args.path_id:
                    if item["scan"] != args.scan:
                        raise DataError(f"path {args.path_id} is in scan {item['scan']!r}, not {args.scan!r}")
                    path, title = item["path"], f"{args.scan} path {args.path_id}: {item['instructions'][0]}"
        if not path:
            raise DataError(f"no path with path_id {args.path_id} in {root / 'r2r'}")
    positions = {v: graph.position(v) for v in graph.viewpoints}
    edges = [(a, b) for a in graph.viewpoints for b in graph.neighbours(a) if a < b]
    draw_map(house, positions, edges, path, args.out, title=title[:140])
    print(f"wrote {args.out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from ..world.build import PRESETS  # light: no MuJoCo import

    parser = sub.add_parser("world", help="build / inspect the embedded MuJoCo world")
    wsub = parser.add_subparsers(dest="world_command", required=True)
    b = wsub.add_parser("build", help="build houses, graphs, panoramas and R2R tasks")
    b.add_argument("--out", required=True, help="output directory")
    b.add_argument("--preset", default="default", choices=list(PRESETS))
    b.add_argument("--houses", type=int, default=None,
                   help="number of houses (a quarter held out as val_unseen; all of them for calib and test)")
    b.add_argument("--seed", type=int, default=None, help="world seed (default: the preset's, 0 for most)")
    b.add_argument("--image-size", type=int, default=None, help="view size in pixels (preset: default 112, tiny 32)")
    b.add_argument("--workers", type=int, default=None, help="render processes (default: min(2, cores))")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.add_argument("--keep", action="store_true",
                   help="keep panorama stores whose house layout and sizes are unchanged (re-writes graphs/tasks)")
    b.set_defaults(func=_build)
    o = wsub.add_parser("objects", help="per-view object instances (ids, 2D boxes, distances) from the house layouts "
                                        "and the stores' class maps, into <world>/objects/ (no re-rendering)")
    o.add_argument("--world", required=True, help="world directory (avln world build)")
    o.add_argument("--scan", action="append", default=None, help="only this house (repeatable)")
    o.set_defaults(func=_objects)
    t = wsub.add_parser("tasks", help="generate task files of other kinds from an existing world (deterministic "
                                      "from its seed; the panorama stores are only read)")
    t.add_argument("--world", required=True, help="world directory (avln world build)")
    t.add_argument("--kind", action="append", required=True, choices=sorted(TASK_KINDS),
                   help="reverie (needs `avln world objects` first), soon (likewise), cvdn (dialog games towards a "
                        "room, NDH format); repeatable")
    t.add_argument("--format", choices=("avln", "public"), default="avln",
                   help="soon's file layout: avln (soon/SOON_<split>.json, the default) or public (the SOON release's "
                        "as DUET reads it: soon/bert_enc/<split>_enc.jsonl, without BERT encodings; the avln files "
                        "are left as they are). reverie and cvdn are always written in their public layouts")
    t.add_argument("--out", default=None,
                   help="with --format public: data directory to write under (default: the world); avln reads it "
                        "as --world once it also has the world's connectivity/")
    t.set_defaults(func=_tasks)
    s = wsub.add_parser("show", help="write one panorama as a 3x12 image")
    s.add_argument("dir")
    s.add_argument("--scan", required=True)
    s.add_argument("--viewpoint", required=True)
    s.add_argument("--out", required=True)
    s.set_defaults(func=_show)
    m = wsub.add_parser("map", help="top-down map of a house with its graph and a path")
    m.add_argument("dir")
    m.add_argument("--scan", required=True)
    m.add_argument("--path-id", type=int, default=None)
    m.add_argument("--out", required=True)
    m.set_defaults(func=_map)
