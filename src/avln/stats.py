"""Dataset statistics that bound what spatial locality can save.

Averages are over panorama visits along the ground-truth paths: each annotated trajectory counts once
(not once per instruction), and each viewpoint of it counts once per trajectory. That is the set of
panoramas an agent following the ground truth would encode, so ``kept_fraction`` at k is the fraction of the
36 views k-extension would still send through the visual encoder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from .datasets import NavItem, default_data_dir, load_dataset
from .geometry import NUM_VIEWS
from .graph import NavGraph, load_graph
from .mechanisms.kext import kext_keep

KEXT_MODES = ("index", "angular")
DEFAULT_KS = tuple(range(7))


def unique_paths(items: Iterable[NavItem]) -> list[NavItem]:
    """First item of every annotated trajectory (items sharing ``path_id`` share the path)."""
    seen: dict[int | str, NavItem] = {}
    for it in items:
        seen.setdefault(it.path_id, it)
    return list(seen.values())


def _mean(values: list[float] | list[int]) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def panorama_stats(graphs: dict[str, NavGraph], visits: list[tuple[str, str]], ks: Iterable[int]) -> dict:
    """Neighbour / navigable-view counts and k-extension kept fractions averaged over ``visits``
    ((scan, viewpoint) pairs, repeats allowed)."""
    ks = list(ks)
    cache: dict[tuple[str, str], tuple[int, tuple[int, ...]]] = {}
    kept_cache: dict[tuple[int, ...], dict[str, list[float]]] = {}
    neighbours, nav_counts = [], []
    kept = {mode: {k: [] for k in ks} for mode in KEXT_MODES}
    for scan, vp in visits:
        key = (scan, vp)
        if key not in cache:
            graph = graphs[scan]
            cache[key] = (len(graph.neighbours(vp)), tuple(graph.navigable_views(vp)))
        n_nb, nav = cache[key]
        neighbours.append(n_nb)
        nav_counts.append(len(nav))
        if nav not in kept_cache:
            kept_cache[nav] = {
                mode: [float(kext_keep(nav, k, mode).sum()) / NUM_VIEWS for k in ks] for mode in KEXT_MODES
            }
        for mode in KEXT_MODES:
            for k, frac in zip(ks, kept_cache[nav][mode]):
                kept[mode][k].append(frac)
    return {
        "neighbours_per_panorama": _mean(neighbours),
        "navigable_views_per_panorama": _mean(nav_counts),
        "kept_fraction": {mode: {str(k): _mean(v) for k, v in kept[mode].items()} for mode in KEXT_MODES},
    }


def dataset_stats(
    name: str,
    split: str,
    data_dir: str | Path | None = None,
    ks: Iterable[int] = DEFAULT_KS,
) -> dict:
    """Statistics of ``name``/``split``: sizes, path lengths, navigable views and k-extension savings."""
    data_dir = Path(data_dir) if data_dir is not None else default_data_dir()
    items = load_dataset(name, split, data_dir, validate=True)
    paths = unique_paths(items)
    conn_dir = data_dir / "connectivity"
    graphs = {scan: load_graph(conn_dir, scan) for scan in sorted({it.scan for it in paths})}
    visits = [(it.scan, vp) for it in paths for vp in it.path]
    # annotated lengths where the file has them (R2R, REVERIE); graph lengths otherwise (CVDN's NDH has none)
    lengths = [it.distance if it.distance is not None else graphs[it.scan].path_length(it.path)
               for it in paths if it.distance is not None or len(it.path) > 1]
    out = {
        "dataset": name,
        "split": split,
        "data_dir": str(data_dir),
        "instructions": len(items),
        "paths": len(paths),
        "scans": len(graphs),
        "words_per_instruction": float(np.mean([len(it.instruction.split()) for it in items])) if items else 0.0,
        "path_length_m": float(np.mean(lengths)) if lengths else None,
        "panoramas_per_path": float(np.mean([len(it.path) for it in paths])) if paths else 0.0,
        "unique_panoramas": len(set(visits)),
    }
    out.update(panorama_stats(graphs, visits, ks))
    if name == "cvdn":  # NDH: the planner path above; what the navigator walked, and the dialog, here
        players = [it for it in paths if it.extra.get("player_path")]
        walked = [(it.scan, vp) for it in players for vp in it.extra["player_path"]]
        out["dialog_turns_per_item"] = float(np.mean([len(it.extra["dialog_history"]) for it in items]))
        out["player_path"] = {
            "paths": len(players),
            "path_length_m": _mean([graphs[it.scan].path_length(it.extra["player_path"]) for it in players]),
            "panoramas_per_path": _mean([len(it.extra["player_path"]) for it in players]),
            "unique_panoramas": len(set(walked)),
            **panorama_stats(graphs, walked, ks),
        }
    return out


def format_stats(stats: dict) -> str:
    """Readable multi-line table of :func:`dataset_stats` output."""
    lines = [f"{stats['dataset']} / {stats['split']}  ({stats['data_dir']})"]
    rows = [
        ("instructions", stats["instructions"]),
        ("paths", stats["paths"]),
        ("scans", stats["scans"]),
        ("words per instruction", stats["words_per_instruction"]),
        ("path length (m)", stats["path_length_m"]),
        ("panoramas per path", stats["panoramas_per_path"]),
        ("unique panoramas", stats["unique_panoramas"]),
        ("neighbours per panorama", stats["neighbours_per_panorama"]),
        ("navigable views per panorama", stats["navigable_views_per_panorama"]),
    ]
    for label, value in rows:
        shown = "-" if value is None else (f"{value:.3f}" if isinstance(value, float) else str(value))
        lines.append(f"  {label:<30}{shown:>10}")
    if "dialog_turns_per_item" in stats:
        lines.append(f"  {'dialog turns per item':<30}{stats['dialog_turns_per_item']:>10.3f}")
    lines += _kept_lines(stats["kept_fraction"])
    player = stats.get("player_path")
    if player:
        lines.append("  player path (what the navigator walked)")
        for label, key in (("paths", "paths"), ("path length (m)", "path_length_m"),
                           ("panoramas per path", "panoramas_per_path"), ("unique panoramas", "unique_panoramas"),
                           ("navigable views per panorama", "navigable_views_per_panorama")):
            value = player[key]
            shown = f"{value:.3f}" if isinstance(value, float) else str(value)
            lines.append(f"  {label:<30}{shown:>10}")
        lines += _kept_lines(player["kept_fraction"])
    return "\n".join(lines)


def _kept_lines(kept: dict) -> list[str]:
    ks = list(next(iter(kept.values())).keys())
    lines = ["  k-extension kept fraction of 36 views", "  " + f"{'k':<10}" + "".join(f"{k:>8}" for k in ks)]
    for mode, by_k in kept.items():
        lines.append("  " + f"{mode:<10}" + "".join(f"{by_k[k]:>8.3f}" for k in ks))
    return lines
