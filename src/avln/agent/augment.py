"""Extra training instructions for the train houses, from the world's own instruction generator.

HAMT trains with PREVALENT's augmented (speaker-generated) paths in the training houses; the embedded world
can do the same exactly, since its generator (``avln.world.tasks.sample_tasks``) writes the instructions of
R2R_train in the first place. Only train houses are used and every (start, goal) pair of ``val_seen`` is
excluded, so neither validation split leaks into training.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def augmented_items(world_dir: str | Path, paths_per_house: int, seed: int = 0) -> list:
    """``paths_per_house`` new shortest-path tasks (3 instructions each) in every train house, as NavItems."""
    from ..datasets import NavItem, load_dataset
    from ..world.navgraph import load_built_house
    from ..world.tasks import sample_tasks

    root = Path(world_dir)
    meta = json.loads((root / "world.json").read_text())
    train_scans = list(meta["splits"]["train"])
    held_out = {(it.scan, it.path[0], it.path[-1]) for it in load_dataset("r2r", "val_seen", root)}
    items: list = []
    for h, scan in enumerate(train_scans):
        house, nav = load_built_house(root, scan)
        ids = [v.id for v in nav.viewpoints]
        exclude = {(ids.index(s), ids.index(g)) for sc, s, g in held_out if sc == scan}
        rng = np.random.default_rng([seed, h, 7919])
        tasks = sample_tasks(house, nav, paths_per_house, rng, exclude=exclude)
        for t_i, t in enumerate(tasks):
            path = tuple(t["path"])
            for k, text in enumerate(t["instructions"]):
                items.append(NavItem(instr_id=f"aug_{scan}_{t_i}_{k}", scan=scan, path_id=f"aug_{scan}_{t_i}",
                                     path=path, heading=float(t["heading"]), instruction=text,
                                     distance=float(t["distance"]), instr_index=k, dataset="r2r_aug",
                                     split="train_aug", goal=path[-1]))
    return items


# ------------------------------------------------------------------ extra training worlds
#: scans of an extra training world are renamed "<scan>@<world tag>" so they never collide with WORLD's
WORLD_TAG_SEP = "@"


def world_tag(world_dir: str | Path) -> str:
    """Short name of an extra training world (its directory name), used to rename its scans."""
    tag = Path(world_dir).resolve().name
    if not tag or WORLD_TAG_SEP in tag or "/" in tag:
        raise ValueError(f"cannot derive a tag from {world_dir!r}")
    return tag


def tagged_scan(scan: str, tag: str) -> str:
    return f"{scan}{WORLD_TAG_SEP}{tag}"


def extra_world_items(world_dir: str | Path, extra_dir: str | Path, paths_per_house: int, seed: int = 0) -> list:
    """Every instruction of another embedded world as agent training data: all its splits (none of its
    houses is one of ``world_dir``'s, which is checked) plus ``paths_per_house`` generated paths per train
    house, scans renamed ``<scan>@<tag>``.

    More houses is what VLN agents need most to generalise to unseen ones (the embedded default world
    trains on 18); the instructions come from the same generator, so the language is the same.
    """
    from dataclasses import replace

    from .data import check_no_held_out_houses, load_items

    check_no_held_out_houses(world_dir, extra_dir, "--agent-world")
    tag = world_tag(extra_dir)
    items = [it for split in ("train", "val_seen", "val_unseen") for it in load_items(extra_dir, split)]
    if paths_per_house > 0:
        items += augmented_items(extra_dir, paths_per_house, seed)
    return [replace(it, scan=tagged_scan(it.scan, tag), instr_id=f"{tag}_{it.instr_id}") for it in items]


def merged_connectivity(world_dir: str | Path, extra_dirs: list, out_dir: str | Path) -> Path:
    """One connectivity directory holding ``world_dir``'s graphs and every extra world's, renamed
    ``<scan>@<tag>`` (copies, a few kB each), so environments and graphs need no notion of worlds."""
    import shutil

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    suffix = "_connectivity.json"
    for src in sorted((Path(world_dir) / "connectivity").glob(f"*{suffix}")):
        shutil.copyfile(src, out / src.name)
    for extra in extra_dirs:
        tag = world_tag(extra)
        for src in sorted((Path(extra) / "connectivity").glob(f"*{suffix}")):
            shutil.copyfile(src, out / (tagged_scan(src.name[: -len(suffix)], tag) + suffix))
    return out
