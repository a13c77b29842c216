"""Size and load time of a run page (``avln report``) in headless Chromium.

    python benchmarks/report_load.py runs/report_check/eval_report [--repeats 3]

Size: every file of the page's folder (index.html, data chunks, thumbnail sprites, house plans). Load time,
per fresh browser: from navigation start to the first episode drawn (table, plot, lists, the episode's map
and both view grids, its thumbnails requested), read off the page's ``AVLN_FIRST_MS`` (performance.now()
when the first episode is drawn); then the time to open the last episode (another data chunk) by its hash.
Interleaved with each page load, a blank page's (one line of text and the same marker) gives what the
browser itself takes on this machine, so the page's own share is the difference of the two.
Needs selenium and Debian's chromium + chromium-driver (scripts/setup.sh).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import time
from pathlib import Path


def folder_size(root: Path) -> tuple[int, int, dict[str, int]]:
    """(bytes, files, bytes per top-level part) of a page folder."""
    parts: dict[str, int] = {}
    total = files = 0
    for p in root.rglob("*"):
        if p.is_file():
            n = p.stat().st_size
            total, files = total + n, files + 1
            key = p.relative_to(root).parts[0]
            parts[key] = parts.get(key, 0) + n
    return total, files, parts


BLANK = "<html><body><p>blank</p><script>window.AVLN_FIRST_MS = performance.now()</script></body></html>"


def measure(index: Path, repeats: int) -> dict:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.support.ui import WebDriverWait

    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium") or shutil.which("google-chrome") or ""
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1300,1400"):
        opts.add_argument(a)
    first, other, blank = [], [], []
    blank_page = index.parent / "blank_measure.html"
    blank_page.write_text(BLANK)
    for _ in range(repeats):
        browser = webdriver.Chrome(options=opts, service=Service(shutil.which("chromedriver")))
        try:
            browser.get(blank_page.resolve().as_uri())
            WebDriverWait(browser, 60).until(lambda b: b.execute_script("return window.AVLN_FIRST_MS") is not None)
            blank.append(browser.execute_script("return window.AVLN_FIRST_MS") / 1000.0)
        finally:
            browser.quit()
        browser = webdriver.Chrome(options=opts, service=Service(shutil.which("chromedriver")))
        try:
            browser.get(index.resolve().as_uri())
            WebDriverWait(browser, 60).until(lambda b: b.execute_script("return window.AVLN_FIRST_MS") is not None)
            first.append(browser.execute_script("return window.AVLN_FIRST_MS") / 1000.0)
            last = browser.execute_script("return window.AVLN_RUN.episodes.at(-1)[0]")
            t0 = time.perf_counter()
            browser.execute_script("location.hash = 'ep=' + encodeURIComponent(arguments[0]) + '&step=0'", last)
            WebDriverWait(browser, 60).until(lambda b: b.execute_script(
                "return document.getElementById('episode').dataset.ready || ''").startswith(last + "|"))
            other.append(time.perf_counter() - t0)
        finally:
            browser.quit()
    blank_page.unlink()
    return {"blank_page_s": blank, "blank_page_s_median": statistics.median(blank), "first_episode_s": first, "first_episode_s_median": statistics.median(first),
            "open_last_episode_s": other, "open_last_episode_s_median": statistics.median(other)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("page", help="the page's folder (holding index.html)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    root = Path(args.page)
    total, files, parts = folder_size(root)
    from avln.report.page import page_data

    run = page_data((root / "index.html").read_text())
    import os

    out = {"page": str(root), "load_average_1min": round(os.getloadavg()[0], 2), "episodes": len(run["episodes"]), "methods": len(run["labels"]),
           "bytes": total, "MB": round(total / 1e6, 2), "files": files,
           "MB_by_part": {k: round(v / 1e6, 2) for k, v in sorted(parts.items())},
           **measure(root / "index.html", args.repeats)}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
