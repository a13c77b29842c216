"""benchmarks/sweeps.py: runs share one bank when their backbones are the same weights (whatever checkpoint
file holds them), and ``--bank`` carries it across processes, refusing another backbone's."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import h5py
import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("sweeps", ROOT / "benchmarks" / "sweeps.py")
sweeps = importlib.util.module_from_spec(spec)
spec.loader.exec_module(sweeps)


def _rows(path: Path) -> dict:
    return {r["label"]: (r["SR"], r["GMACs"], r["episodes"]) for r in json.loads(path.read_text())["results"]}


def test_a_bank_is_shared_across_checkpoints_and_processes(tiny_world, tiny_checkpoint, tmp_path, capsys):
    twin = tmp_path / "twin.pt"  # another file, the same weights
    shutil.copyfile(tiny_checkpoint, twin)
    bank = tmp_path / "bank.h5"
    common = f"--world {tiny_world} --limit 3 --methods base,kext --k 1"
    assert sweeps.main(["--bank", str(bank), f"{common} --checkpoint {tiny_checkpoint} --json {tmp_path}/a.json",
                        f"{common} --checkpoint {twin} --json {tmp_path}/b.json"]) == 0
    assert _rows(tmp_path / "a.json") == _rows(tmp_path / "b.json")
    with h5py.File(bank, "r") as f:
        keys = sorted(f["keys"][()])
        assert keys and f.attrs["source"]
    capsys.readouterr()
    # a second process starts from the saved bank and encodes nothing new for the same episodes
    assert sweeps.main(["--bank", str(bank), f"{common} --checkpoint {twin} --json {tmp_path}/c.json"]) == 0
    assert f"loaded {len(keys)} viewpoints" in capsys.readouterr().err
    assert _rows(tmp_path / "c.json") == _rows(tmp_path / "a.json")
    with h5py.File(bank, "r") as f:
        assert sorted(f["keys"][()]) == keys
    with h5py.File(bank, "r+") as f:
        f.attrs["source"] = "another-backbone"
    with pytest.raises(SystemExit, match="made by another backbone"):
        sweeps.main(["--bank", str(bank), f"{common} --checkpoint {twin} --json {tmp_path}/d.json"])
