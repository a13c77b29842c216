"""``avln report``: the per-step view statuses, exit layers and cache-hit origins survive into
``episodes.jsonl`` (and the resume log), the page's data is extracted from them, and the page shows them in a
real browser (headless Chromium): the coloured cells per status equal the record's counts."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from avln.cli import main
from avln.episodes import EpisodeRecord, record_from_row, record_to_row
from avln.evaluation import episode_row
from avln.report import data as D
from avln.report.page import chunk_data, page_data, write_page

STATUS = ("full", "exited", "cached", "masked")


def _record(status: list[list[int]], exits: list[int], sources: list[list[int]], fid: list[float]) -> EpisodeRecord:
    counts = {n: sum(row.count(i) for row in status) for i, n in enumerate(STATUS)}
    return EpisodeRecord("e1", "s", 0, ["a", "b"], ["move:0", "stop"], None, {"SR": 1.0}, 1, 1, 1, 1, len(status),
                         counts, status, exits, 0.0, 0.0, fid, ["other"] * len(fid), ["a", "b"], None, sources)


def test_rows_pack_statuses_and_read_back_equal():
    step0 = [0] * 30 + [1, 1, 3, 3, 3, 0]
    step1 = [0] * 10 + [2, 2] + [1] * 4 + [3] * 20
    rec = _record([step0, step1], [5, 7, 2, 3, 4, 6], [[0, 10], [0, 11]], [0.91, 0.5])
    row = json.loads(json.dumps(episode_row(rec)))
    assert row["view_status"] == ["".join(map(str, step0)), "".join(map(str, step1))]  # one string per step
    assert row["hit_sources"] == [[0, 10], [0, 11]]
    assert record_from_row(row) == rec
    assert record_from_row(json.loads(json.dumps(record_to_row(rec)))) == rec  # the resume log's form
    steps = D.decode_steps(row)
    assert [s["x"] for s in steps] == [[5, 7], [2, 3, 4, 6]]
    assert steps[1]["h"] == [[10, 0, 10, 0.91], [11, 0, 11, 0.5]]
    assert D.status_counts(steps[1]) == {"full": 10, "exited": 4, "cached": 2, "masked": 20}


def test_resume_log_carries_hit_sources(tmp_path):
    from avln.resume import EpisodeLog

    rec = _record([[0] * 34 + [2, 2]], [], [[0, 3], [-1, -1]], [0.99, 0.2])
    settings = {"command": "test"}
    log = EpisodeLog(tmp_path / "r.json", settings).open()
    log.append("k", "m", rec, None)
    log.close()
    back = EpisodeLog(tmp_path / "r.json", settings, resume=True).open()
    assert back.done("k")["e1"] == rec
    back.close()


def test_old_rows_and_feature_rows_decode():
    old = {"episode_id": "x", "panoramas": 2, "views": {"full": 72}}  # written before view statuses were kept
    assert D.decode_steps(old) is None
    features = {"episode_id": "y", "panoramas": 2, "views": {"full": 72}, "view_status": []}
    assert [s["s"] for s in D.decode_steps(features)] == ["0" * 36] * 2


def test_first_difference_and_discordant():
    a = {"viewpoints": ["p", "q", "r"], "actions": ["move:0", "move:1", "stop"]}
    assert D.first_difference(a, dict(a)) is None
    assert D.first_difference(a, {"viewpoints": ["p", "q", "s"], "actions": ["move:0", "move:2", "stop"]}) == 1
    assert D.first_difference(a, {"viewpoints": ["p", "q"], "actions": ["move:0", "move:1"]}) == 2
    rows = lambda srs: [{"episode_id": str(i), "metrics": {"SR": s}} for i, s in enumerate(srs)]
    run = D.Run(Path("r.json"), {"results": [{"label": "base"}, {"label": "m"}]},
                {"base": rows([1, 1, 0, 0, 1]), "m": rows([1, 0, 1, 0, 0])})
    assert D.discordant(run, "base", "m") == {"lost": ["1", "4"], "gained": ["2"]}


@pytest.fixture(scope="module")
def tiny_run(tiny_world, walking_checkpoint, tmp_path_factory) -> Path:
    """base and kext+lsh+mue on the tiny world (all four view statuses occur, and the two differ)."""
    out = tmp_path_factory.mktemp("report_run") / "eval.json"
    assert main(["eval", "--world", str(tiny_world), "--checkpoint", str(walking_checkpoint), "--split", "val_seen",
                 "--limit", "4", "--methods", "base,kext+lsh+mue", "--k", "2", "--mue-threshold", "0.99",
                 "--threads", "1", "--json", str(out), "--report"]) == 0
    return out


def _rows(run_json: Path) -> dict[str, dict[str, dict]]:
    out: dict[str, dict[str, dict]] = {}
    for line in run_json.with_suffix(".episodes.jsonl").read_text().splitlines():
        r = json.loads(line)
        out.setdefault(r["label"], {})[r["episode_id"]] = r
    return out


def test_hit_sources_name_earlier_steps(tiny_run):
    rows = _rows(tiny_run)["kext+lsh+mue"]
    hits = 0
    for r in rows.values():
        steps = D.decode_steps(r)
        assert len(r["hit_sources"]) == sum(s["s"].count("2") for s in steps) == len(r["hit_provenance"])
        assert sum(len(s["x"]) for s in steps) == len(r["exit_layers"])
        k = 0
        for i, s in enumerate(steps):
            for view, src_step, src_view, _ in s["h"]:
                assert 0 <= src_step < i and 0 <= src_view < 36  # served from an earlier panorama of the episode
                assert steps[src_step]["s"][src_view] in "01"  # which was encoded there, not served
                if r["hit_provenance"][k] == "same_view_revisit":
                    assert (r["viewpoints"][src_step], src_view) == (r["viewpoints"][i], view)
                k += 1
                hits += 1
    assert hits > 0


def test_page_files_and_data(tiny_run, tmp_path):
    page = tiny_run.parent / "eval_report" / "index.html"  # written by avln eval --report
    assert page.is_file()
    rows = _rows(tiny_run)
    info = write_page(tiny_run, tmp_path / "p", episodes="2")
    assert info.episodes == 2 and info.chunks == 1 and info.plans == 1 and not info.notes
    first2 = list(rows["base"])[:2]
    observed = {(r["scan"], v) for label in rows for e, r in rows[label].items() if e in first2 for v in r["viewpoints"]}
    assert info.sprites == len(observed) == len(list((tmp_path / "p" / "thumbs").rglob("*.jpg")))
    k, payload = chunk_data((tmp_path / "p" / "data" / "ep_0.js").read_text())
    assert k == 0 and list(payload) == first2
    for eid, ep in payload.items():
        for label, run in ep["runs"].items():
            assert [s["s"] for s in run["steps"]] == rows[label][eid]["view_status"]
    bare = write_page(tiny_run, tmp_path / "bare", thumbnails=False)
    assert bare.sprites == 0 and not list((tmp_path / "bare" / "thumbs").rglob("*.jpg")) and bare.notes


def test_old_episode_rows_still_make_a_page(tiny_run, tmp_path, capsys):
    old = tmp_path / "old.json"
    shutil.copy(tiny_run, old)
    lines = []
    for line in tiny_run.with_suffix(".episodes.jsonl").read_text().splitlines():
        r = json.loads(line)
        for k in ("view_status", "hit_sources"):
            r.pop(k)
        lines.append(json.dumps(r))
    old.with_suffix(".episodes.jsonl").write_text("\n".join(lines) + "\n")
    assert main(["report", str(old), "--out", str(tmp_path / "op"), "--no-thumbnails"]) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "op" / "index.html")
    _, payload = chunk_data((tmp_path / "op" / "data" / "ep_0.js").read_text())
    assert all(run["steps"] is None for ep in payload.values() for run in ep["runs"].values())
    assert main(["report", str(tmp_path / "missing.json")]) == 2
    assert "not found" in capsys.readouterr().err


# ---------------------------------------------------------------- in a real browser


def _browser():
    """A headless Chromium driven by Selenium, or a skip saying what is missing."""
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium not installed (pip install avln[test])")
    from selenium.webdriver.chrome.service import Service

    binary = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
    driver = shutil.which("chromedriver")
    if binary is None or driver is None:
        pytest.skip("no Chromium found (Debian: apt-get install chromium chromium-driver; scripts/setup.sh does)")
    opts = webdriver.ChromeOptions()
    opts.binary_location = binary
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1300,1500"):
        opts.add_argument(a)
    return webdriver.Chrome(options=opts, service=Service(driver))


#: per grid: its method and step, and how many cells carry each status colour (computed style) and the
#: navigable mark
COUNT_CELLS = """
const hex = h => { const n = parseInt(h.slice(1), 16); return `rgb(${n >> 16}, ${(n >> 8) & 255}, ${n & 255})`; };
const byColour = {};
for (const [s, c] of Object.entries(window.AVLN_RUN.palette.status)) byColour[hex(c)] = s;
return [...document.querySelectorAll('.grid')].map(g => {
  const counts = {full: 0, exited: 0, cached: 0, masked: 0, other: 0};
  g.querySelectorAll('.cell').forEach(c => counts[byColour[getComputedStyle(c).borderTopColor] || 'other']++);
  return {method: g.dataset.method, step: +g.dataset.step, counts, nav: g.querySelectorAll('.cell.nav').length,
          cells: g.querySelectorAll('.cell').length,
          cached: [...g.querySelectorAll('.cell.st-cached')].map(c => [+c.dataset.view, c.title])};
});
"""


def test_page_in_headless_chromium(tiny_run, tiny_world, tmp_path):
    from avln.graph import load_graph
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select, WebDriverWait

    rows = _rows(tiny_run)
    method = "kext+lsh+mue"
    # the episode and step of the method showing the most statuses at once (cached views first)
    eid, step = max(((e, i) for e, r in rows[method].items() for i in range(len(r["view_status"]))),
                    key=lambda k: (len(set(rows[method][k[0]]["view_status"][k[1]])),
                                   rows[method][k[0]]["view_status"][k[1]].count("2")))
    assert set(rows[method][eid]["view_status"][step]) == set("0123")
    browser = _browser()
    try:
        browser.get((tiny_run.parent / "eval_report" / "index.html").resolve().as_uri())
        WebDriverWait(browser, 20).until(lambda b: b.execute_script("return document.body.dataset.loaded") == "1")
        assert browser.find_elements(By.CSS_SELECTOR, "#runtable tr")[1:] and \
            len(browser.find_elements(By.CSS_SELECTOR, "#plot g.point")) == 2
        Select(browser.find_element(By.ID, "method")).select_by_value(method)
        browser.find_element(By.CSS_SELECTOR, f'#eplist a.ep-link[data-ep="{eid}"]').click()
        ready = lambda s: lambda b: b.execute_script("return document.getElementById('episode').dataset.ready") == s
        WebDriverWait(browser, 20).until(ready(f"{eid}|{method}|0"))
        browser.find_element(By.CSS_SELECTOR, f'#steps button.step[data-step="{step}"]').click()
        WebDriverWait(browser, 20).until(ready(f"{eid}|{method}|{step}"))
        grids = browser.execute_script(COUNT_CELLS)
        assert [g["method"] for g in grids] == ["base", method]
        for g in grids:
            r = rows[g["method"]][eid]
            assert g["step"] == step and g["cells"] == 36
            want = {name: r["view_status"][step].count(str(i)) for i, name in enumerate(STATUS)}
            assert g["counts"] == {**want, "other": 0}
            nav = load_graph(Path(tiny_world) / "connectivity", r["scan"]).navigable_views(r["viewpoints"][step])
            assert g["nav"] == len(nav)
            # each cached cell names the step, viewpoint and view it was served from (the record's hit_sources)
            before = sum(st.count("2") for st in r["view_status"][:step])
            sources = r["hit_sources"][before: before + want["cached"]]
            cached = sorted(g["cached"])  # the grid lists the top row (views 24..35) first
            assert [v for v, _ in cached] == [v for v, s in enumerate(r["view_status"][step]) if s == "2"]
            for (_, title), (src_step, src_view) in zip(cached, sources):
                assert f"served from step {src_step} (viewpoint {r['viewpoints'][src_step]}) view {src_view}," in title
        a, b = rows["base"][eid], rows[method][eid]
        differ = next((i for i in range(len(a["actions"])) if a["viewpoints"][i:i + 1] != b["viewpoints"][i:i + 1]
                       or a["actions"][i] != b["actions"][i]), None)
        marked = [int(e.get_attribute("data-step")) for e in browser.find_elements(By.CSS_SELECTOR, "#steps .diverge")]
        assert marked == ([] if differ is None else [differ])
        trajectories = browser.find_elements(By.CSS_SELECTOR, "#map polyline.traj")
        assert len(trajectories) == 2 and browser.find_elements(By.CSS_SELECTOR, "#map polygon.goal")
        browser.execute_script("document.getElementById('ep-title').scrollIntoView()")
        shot = tmp_path / "report.png"
        browser.save_screenshot(str(shot))
        print(f"screenshot: {shot}")
        assert shot.stat().st_size > 10_000
        assert not [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    finally:
        browser.quit()


# ---------------------------------------------------------------- information-loss analysis


def test_cls_attention_reads_the_blocks_without_changing_them():
    import torch

    from avln.models.vit import ViTConfig, VisionTransformer
    from avln.report.analysis import cls_attention

    torch.manual_seed(0)
    vit = VisionTransformer(ViTConfig(img_size=32, patch_size=8, embed_dim=48, depth=3, num_heads=3)).eval()
    x = torch.randn(1, 3, 32, 32)
    before = vit.forward_features(x)
    maps = cls_attention(vit, x)
    assert maps.shape == (3, 4, 4) and (maps >= 0).all()
    # what the CLS token gives the patches: its softmax row minus what it gives itself, so below 1
    assert ((maps.sum((1, 2)) > 0) & (maps.sum((1, 2)) < 1)).all()
    assert torch.equal(vit.forward_features(x), before)  # the hooks are gone and changed nothing


def test_analysis_of_the_first_step(tiny_run, tiny_world, tmp_path):
    rows = _rows(tiny_run)
    method = "kext+lsh+mue"
    eid = next(e for e, r in rows[method].items() if "1" in r["view_status"][0])  # exits at its first step
    info = write_page(tiny_run, tmp_path / "a", episodes=eid, thumbnails=False, world=tiny_world, analysis=eid)
    html = (tmp_path / "a" / "index.html").read_text()
    page = page_data(html)
    a = page["analysis"][eid]
    (d,) = a["deltas"]
    assert d["label"] == method and d["visual"] > 0 and d["language"] == 0.0  # k-extension zeroes views
    first = rows[method][eid]["view_status"][0]
    exited = [v for v, s in enumerate(first) if s == "1"]
    assert a["attention"] and {x["view"] for x in a["attention"]} <= set(exited)
    layers = dict(zip(exited, rows[method][eid]["exit_layers"]))
    for x in a["attention"]:
        assert x["layer"] == layers[x["view"]] < x["depth"] and (tmp_path / "a" / x["img"]).is_file()
