"""The run page: ``index.html`` (table, plot, paired differences, discordant lists, episode browser; its
script and style inline, the run's summary as an inline ``<script>``), the episodes as ``data/ep_<k>.js``
chunks loaded when one is opened, thumbnail sprites under ``thumbs/`` and house plans under ``maps/``. It
needs no server and no network: open ``index.html`` from disk."""

from __future__ import annotations

import html
import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from ..errors import DataError
from . import data as D
from .images import THUMB, write_plan, write_sprites

#: Okabe & Ito's colour-blind-safe palette: view statuses, then one colour per method
STATUS_COLOURS = {"full": "#0072B2", "exited": "#E69F00", "cached": "#009E73", "masked": "#555555"}
METHOD_COLOURS = ("#000000", "#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442")
#: episodes per data chunk: one chunk is what opening an episode loads (12 episodes of 8 methods: ~80 KB)
CHUNK = 12


@dataclass
class PageInfo:
    """What :func:`write_page` wrote."""

    index: Path
    episodes: int
    chunks: int
    sprites: int
    plans: int
    notes: list[str]


def _finite(value):
    """``value`` with NaN and infinities as None (JSON has neither)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def _script_string(value) -> str:
    """``value`` as JSON in a JavaScript string literal for ``JSON.parse`` (browsers parse a large JSON
    string faster than the same object literal), safe inside ``<script>`` (no ``</script>`` ends it early)."""
    return json.dumps(json.dumps(_finite(value), separators=(",", ":"), allow_nan=False)).replace("</", "<\\/")


def page_data(index_html: str) -> dict:
    """The data a page's ``index.html`` carries (what :func:`write_page` assembled), read back."""
    literal = index_html.split("window.AVLN_RUN=JSON.parse(", 1)[1].split(");</script>", 1)[0]
    return json.loads(json.loads(literal))


def chunk_data(chunk_js: str) -> tuple[int, dict]:
    """(index, episodes) of a ``data/ep_<k>.js`` chunk, read back."""
    head, rest = chunk_js.split(",JSON.parse(", 1)
    return int(head.removeprefix("AVLN.chunk(")), json.loads(json.loads(rest.rsplit("));", 1)[0]))


def _asset(name: str) -> str:
    return resources.files("avln.report").joinpath(name).read_text()


def default_out(run_json: str | Path) -> Path:
    """``<folder>/<stem>_report`` beside the run's JSON."""
    p = Path(run_json)
    return p.parent / f"{p.stem}_report"


def panorama_source(run: D.Run, world: Path | None):
    """The run's panorama source, or (None, why) where there is none to read thumbnails from."""
    from ..sources import open_source

    cfg = run.report.get("config") or {}
    name = cfg.get("source", "world")
    if world is None:
        return None, "the run's world folder was not found: no thumbnails (pass --world)"
    if name == "none":
        return None, "the run read precomputed features (no panorama source): no thumbnails"
    try:
        src = open_source(name, world, cfg.get("source_options") or {})
    except (DataError, OSError) as exc:
        return None, f"panorama source {name!r} not available ({exc}): no thumbnails"
    return src, None


def write_page(run_json: str | Path, out: str | Path | None = None, episodes: str | None = None,
               thumbnails: bool = True, world: str | Path | None = None, analysis: str | None = None) -> PageInfo:
    """Write the run page of ``run_json`` into ``out`` (default :func:`default_out`); ``episodes``: which
    the browser holds (all; a number N: the first N; or comma-separated ids); ``thumbnails`` False leaves
    the grids as coloured cells (for panoramas whose licence forbids redistributing them); ``analysis``:
    the episodes (same forms; "" = the first 3) of the information-loss analysis (:mod:`.analysis`)."""
    run = D.load_run(run_json)
    out = Path(out) if out is not None else default_out(run_json)
    ids = D.select_episodes(run, episodes)
    world_dir = D.resolve_world(run, world)
    notes: list[str] = []
    if world_dir is None:
        notes.append("the run's world folder was not found: no instructions, map or thumbnails (pass --world)")
    items = D.episode_items(run, world_dir)
    by_ep = run.by_episode()
    scan_of = {}
    for label in run.labels:
        for eid, r in by_ep.get(label, {}).items():
            scan_of.setdefault(eid, r["scan"])
    scans = list(dict.fromkeys(scan_of[e] for e in ids))
    shown = set(ids)
    graphs = D.scan_graphs(world_dir, scans, {k: [r for r in v if r["episode_id"] in shown] for k, v in run.rows.items()})
    node_index = {scan: {v: i for i, v in enumerate(g["ids"])} for scan, g in graphs.items()}
    for d in ("data", "thumbs", "maps"):
        (out / d).mkdir(parents=True, exist_ok=True)

    scan_rows, plans = [], 0
    for si, scan in enumerate(scans):
        g = graphs[scan]
        plan, extent = None, None
        if world_dir is not None and g["xy"] is not None:
            extent = write_plan(world_dir, scan, out / "maps" / f"{si}.png")
            if extent is not None:
                plan, plans = f"maps/{si}.png", plans + 1
        if extent is None and g["xy"]:
            xs, ys = [p[0] for p in g["xy"]], [p[1] for p in g["xy"]]
            extent = [min(xs) - 0.6, min(ys) - 0.6, max(xs) + 0.6, max(ys) + 0.6]
        scan_rows.append({"name": scan, "ids": g["ids"], "xy": g["xy"], "edges": g["edges"], "nav": g["nav"],
                          "plan": plan, "extent": extent})
    scan_idx = {s: i for i, s in enumerate(scans)}

    labels = run.labels
    srs = {label: {eid: r["metrics"].get("SR") for eid, r in by_ep.get(label, {}).items()} for label in labels}
    index, wanted = [], {}
    nchunks = 0
    for k in range(0, len(ids), CHUNK):
        chunk_ids = ids[k: k + CHUNK]
        payload = {}
        for eid in chunk_ids:
            p = D.episode_payload(run, eid, items, node_index)
            payload[eid] = p
            si = scan_idx[p["scan"]]
            sr = "".join("-" if srs[l].get(eid) is None else ("1" if srs[l][eid] >= 0.5 else "0") for l in labels)
            index.append([eid, si, nchunks, sr])
            for label, rr in p["runs"].items():
                for n in rr["obs"]:
                    if n >= 0:
                        wanted[(si, n)] = None
        (out / "data" / f"ep_{nchunks}.js").write_text(f"AVLN.chunk({nchunks},JSON.parse({_script_string(payload)}));\n")
        nchunks += 1

    sprites = 0
    use_thumbs = False
    if thumbnails:
        src, why = panorama_source(run, world_dir)
        if src is None:
            notes.append(why)
        else:
            jobs = [(scans[si], scan_rows[si]["ids"][n], out / "thumbs" / str(si) / f"{n}.jpg") for si, n in wanted]
            sprites = write_sprites(src.panorama, jobs)
            use_thumbs = True
    else:
        notes.append("written with --no-thumbnails: the grids show statuses only")

    analysed: dict = {}
    if analysis is not None:
        from .analysis import analyse

        wanted_ids = [e for e in D.select_episodes(run, analysis or "3") if e in set(ids)]
        analysed, why = analyse(run, wanted_ids, world_dir, out)
        notes += why

    base = run.base
    discord = {label: D.discordant(run, base, label) for label in labels if base is not None and label != base}
    cfg = run.report.get("config") or {}
    agent = run.report.get("agent") or {}
    meta = {"run": str(run.path), "dataset": cfg.get("dataset"), "split": cfg.get("split"),
            "world": cfg.get("world_dir"), "agent": agent.get("name") or cfg.get("agent"),
            "episodes": len(ids), "methods": len(labels)}
    if any(D.decode_steps(r) is None for rows in run.rows.values() for r in rows[:1]):
        notes.append("some methods' episode rows carry no per-step view statuses (written by an older avln)")
    page = {"title": f"avln run: {cfg.get('dataset', '?')} {cfg.get('split', '?')}", "meta": meta,
            "labels": labels, "base": base, "table": D.run_table(run), "plot": D.plot_points(run),
            "paired": D.paired_rows(run), "discordant": discord, "episodes": index, "scans": scan_rows,
            "thumbs": use_thumbs, "thumb": THUMB, "notes": notes, "analysis": analysed,
            "palette": {"status": STATUS_COLOURS, "methods": list(METHOD_COLOURS)}}
    index_path = out / "index.html"
    index_path.write_text(render_html(page))
    return PageInfo(index_path, len(ids), nchunks, sprites, plans, notes)


def render_html(page: dict) -> str:
    """The page's HTML around its data (``page``: what :func:`write_page` assembles)."""
    meta = page["meta"]
    summary = ", ".join(f"{k} {html.escape(str(v))}" for k, v in meta.items() if v is not None)
    notes = "".join(f"<p class='note'>{html.escape(n)}</p>" for n in page["notes"])
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(page['title'])}</title>
<style>{_asset('page.css')}</style></head>
<body>
<h1>{html.escape(page['title'])}</h1><div class="meta">{summary}</div>{notes}
<h2>Methods</h2><table class="data" id="runtable"></table>
<div class="row"><div><h2>SR vs compute</h2><svg id="plot"></svg>
<div class="meta">filled: on the Pareto frontier (dashed); bars: 95% interval, paired against base where measured</div></div>
<div><h2>Paired differences against base (points)</h2><table class="data" id="pairedtable"></table>
<h2>Episodes lost / gained against base (McNemar's discordant pairs, SR)</h2><div id="discordant"></div></div></div>
<h2>Episodes</h2>
<div id="browser"><div id="eplist-wrap">
<label>show <select id="filter"><option value="all">all</option><option value="lost">lost vs base</option>
<option value="gained">gained vs base</option><option value="differ">SR differs</option></select></label>
<div class="meta">&#9679; success / &#9675; failure per method, in table order</div><div id="eplist"></div></div>
<div id="episode"><h3 id="ep-title"></h3>
<label>compare base with <select id="method"></select></label>
<div id="instruction"></div>
<div class="row"><div id="mapbox"></div>
<div><div class="steps" id="steps"></div><div class="legend" id="status-legend"></div>
<div class="cols" id="cols"></div></div></div>
<div id="analysis"></div></div></div>
<script>window.AVLN_RUN=JSON.parse({_script_string(page)});</script>
<script>{_asset('page.js')}</script>
</body></html>
"""

