"""The encoder benchmark runs end to end and reports consistent ratios (timings themselves are not tested)."""

import json
from pathlib import Path

import pytest

from avln.bench import BenchConfig, run_bench, sample_navigable_sets
from avln.cli import main
from avln.mechanisms.kext import kext_keep

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def test_bench_ratios_are_consistent():
    res = run_bench(BenchConfig(model="vit-tiny", k=1, panoramas=2, warmup=0, bf16=False, seed=1), progress=False)
    by_name = {m.name: m for m in res.methods}
    base, kext = by_name["base"], by_name["kext(k=1)"]
    assert base.macs_reduction == 1.0 and base.views_encoded_per_panorama == 36
    navsets = sample_navigable_sets(2, 1, None, "val_unseen")
    kept = sum(kext_keep(n, 1).sum() for n in navsets) / 2
    assert kext.views_encoded_per_panorama == kept
    assert kext.macs_reduction == pytest.approx(base.gmacs_per_panorama / kext.gmacs_per_panorama)
    assert kext.macs_reduction > 1.5
    assert kext.wall_speedup == pytest.approx(base.seconds_per_panorama / kext.seconds_per_panorama)


@pytest.mark.skipif(not (DATA / "r2r").is_dir(), reason="shared R2R data absent")
def test_bench_cli_json_with_real_navigable_sets(capsys):
    assert main(["bench", "encoder", "--model", "vit-tiny", "--k", "2", "--panoramas", "2", "--warmup", "0",
                 "--no-bf16", "--data-dir", str(DATA), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["macs_reduction"]) == {"base", "kext(k=2)", "kext(k=2)+thresholds"}
    assert 1.0 <= out["navigable_views_mean"] <= 12
    assert out["macs_reduction"]["kext(k=2)"] > 1.0
