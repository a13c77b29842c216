"""Redraw the SR-vs-GMACs figure beside each saved report from its JSON, without re-running anything.

    python benchmarks/replot.py [benchmarks/results/*.json]

`avln eval` reports (a ``results`` list of method rows) go through ``avln.evaluation.plot_sr_vs_gmacs``,
`avln calibrate` reports (``records``) through ``avln.calibrate.plot``: the same plot the commands draw,
so a change to the plot reaches the committed figures. Other JSON (benchmarks, the robustness study) is
skipped.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from avln.calibrate import plot as plot_calibration
from avln.evaluation import plot_sr_vs_gmacs

RESULTS = Path(__file__).resolve().parent / "results"


def replot(path: Path) -> Path | None:
    """The figure redrawn for the report at ``path`` (written beside it as .png), None if it has none."""
    report = json.loads(path.read_text())
    png = path.with_suffix(".png")
    if isinstance(report.get("results"), list) and report["results"] and "GMACs" in report["results"][0] \
            and "condition" not in report["results"][0]:
        plot_sr_vs_gmacs(report, png)
    elif "records" in report and "budget" in report:
        plot_calibration(report, png)
    else:
        return None
    return png


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("reports", nargs="*", type=Path, default=sorted(RESULTS.glob("*.json")))
    for path in p.parse_args(argv).reports:
        out = replot(path)
        print(f"{path}: {'-> ' + str(out) if out else 'no SR-vs-GMACs figure'}")


if __name__ == "__main__":
    main()
