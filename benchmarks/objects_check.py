"""How well the projected object instances (``avln world objects``) match real instance segmentation.

The sidecars are made without rendering (house boxes projected into each view, kept where the store's
class map shows their category). Here MuJoCo renders the true per-pixel object ids of the same views at the
label size, and every (view, object) with at least ``MIN_PIXELS`` pixels is compared with the sidecar:
precision / recall of the visible sets and the IoU of the 2D boxes of objects both list.

    python benchmarks/objects_check.py --world worlds/default --scans house00,house20 --viewpoints 6
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from avln.geometry import NUM_VIEWS, view_elevation, view_heading
from avln.world.objects import MIN_PIXELS, ObjectIndex


def box_iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0])) * max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    area = lambda r: (r[2] - r[0]) * (r[3] - r[1])  # noqa: E731
    return ix / (area(a) + area(b) - ix)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--world", default="worlds/default")
    p.add_argument("--scans", default="house00,house20")
    p.add_argument("--viewpoints", type=int, default=6, help="first N viewpoints of each scan")
    p.add_argument("--out", default="benchmarks/results/tasks/objects_check.json")
    args = p.parse_args()
    from avln.world.house import load_house
    from avln.world.render import Scene

    root = Path(args.world)
    index = ObjectIndex(root)
    tp = fp = fn = 0
    ious: list[float] = []
    size = None
    for scan in args.scans.split(","):
        layout = json.loads((root / "houses" / f"{scan}.json").read_text())
        scene = Scene(load_house(root / "houses" / f"{scan}.json"))
        size = json.loads((root / "objects" / f"{scan}.json").read_text())["label_size"]
        for vp in layout["viewpoints"][: args.viewpoints]:
            cam = np.array([vp["x"], vp["y"], 1.5])
            rows = index.sightings(scan, vp["id"])
            for v in range(NUM_VIEWS):
                seg = scene.segment(cam, view_heading(v), view_elevation(v), (size, size))["object"]
                ids, counts = np.unique(seg[seg >= 0], return_counts=True)
                truth = {int(i) for i, c in zip(ids, counts) if c >= MIN_PIXELS}
                pred = {s.object_id: s for s in rows if s.view == v}
                tp += len(truth & set(pred))
                fp += len(set(pred) - truth)
                fn += len(truth - set(pred))
                for oid in truth & set(pred):
                    rr, cc = np.nonzero(seg == oid)
                    ious.append(box_iou((cc.min() / size, rr.min() / size, (cc.max() + 1) / size, (rr.max() + 1) / size),
                                        pred[oid].box))
        scene.close()
    out = {"world": args.world, "scans": args.scans.split(","), "viewpoints_per_scan": args.viewpoints,
           "label_size": size, "min_pixels": MIN_PIXELS, "true_positive": tp, "false_positive": fp,
           "false_negative": fn, "precision": tp / max(1, tp + fp), "recall": tp / max(1, tp + fn),
           "box_iou_median": float(np.median(ious)), "box_iou_mean": float(np.mean(ious)),
           "box_iou_ge_0.5": float(np.mean(np.array(ious) >= 0.5))}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
