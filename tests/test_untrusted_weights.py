"""Files a user names never run code: a malicious pickle is refused without ``--trust-checkpoint``,
``.safetensors`` weights load wherever ``.pt`` weights do, and every shipped checkpoint loads weights-only."""

from __future__ import annotations

import argparse
import glob
import os
import subprocess
import sys
from importlib import resources
from pathlib import Path

import pytest
import torch

from avln.cli import main
from avln.graph import DataError
from avln.models.vit import vit_tiny
from avln.weights_io import (UntrustedCheckpointError, convert_to_safetensors, load_torch_file, save_safetensors)


class _RunsCode:
    """Unpickling this writes a marker file: what a crafted checkpoint's payload would do."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (Path(self.marker), "pwned"))


def _evil_checkpoint(tmp_path: Path, state: dict | None = None) -> tuple[Path, Path]:
    """A torch checkpoint whose unpickling creates ``marker``, with real ViT weights beside the payload."""
    marker = tmp_path / "ran.txt"
    path = tmp_path / "evil.pt"
    payload = dict(state or {})
    payload["args"] = _RunsCode(str(marker))
    torch.save(payload, path)
    assert not marker.exists()
    return path, marker


def _tiny_state() -> dict:
    torch.manual_seed(0)
    return vit_tiny(img_size=32).state_dict()


def _one_line_error(capsys, *words: str) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    return err


def test_a_malicious_pickle_is_refused_and_its_code_never_runs(tmp_path):
    path, marker = _evil_checkpoint(tmp_path, _tiny_state())
    with pytest.raises(UntrustedCheckpointError, match="--trust-checkpoint") as exc:
        load_torch_file(path, what="weights")
    assert isinstance(exc.value, DataError)
    assert "Python objects beyond tensors" in str(exc.value) and "(getattr)" in str(exc.value)
    assert not marker.exists()
    # the opt-in is explicit and does what it says (here: runs the payload)
    state = load_torch_file(path, trust=True, what="weights")
    assert marker.read_text() == "pwned" and "patch_embed.proj.weight" in state


def test_cli_refuses_a_malicious_weights_file_without_running_it(tmp_path, capsys, tiny_world):
    """``avln features export --weights`` and ``avln bench encoder --weights``: exit 2, one line, no code run."""
    path, marker = _evil_checkpoint(tmp_path, _tiny_state())
    for argv in (["bench", "encoder", "--model", "vit-tiny", "--weights", str(path), "--panoramas", "1"],
                 ["features", "export", "--world", str(tiny_world), "--weights", str(path), "--limit", "1",
                  "--no-progress", "--out", str(tmp_path / "f.hdf5")]):
        assert main(argv) == 2, argv
        _one_line_error(capsys, str(path), "--trust-checkpoint", "convert-weights")
        assert not marker.exists(), argv


def test_a_malicious_pickle_in_a_fresh_process(tmp_path):
    """The same through the installed entry point, as a user runs it (no in-process state)."""
    path, marker = _evil_checkpoint(tmp_path, _tiny_state())
    proc = subprocess.run([sys.executable, "-m", "avln", "bench", "encoder", "--model", "vit-tiny", "--weights", str(path)],
                          capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "--trust-checkpoint" in proc.stderr and not marker.exists()


def test_safetensors_weights_load_where_pt_weights_do(tmp_path):
    from avln.bench import load_weights
    from avln.features_io import backbone_from_weights

    state = _tiny_state()
    pt, st = tmp_path / "vit.pt", tmp_path / "vit.safetensors"
    torch.save(state, pt)
    save_safetensors(state, st)
    a, b = backbone_from_weights(pt), backbone_from_weights(st)
    x = torch.randn(2, 3, 32, 32)
    assert torch.equal(a.forward_features(x), b.forward_features(x))
    model = vit_tiny(img_size=32)
    load_weights(model, str(st))
    assert all(torch.equal(model.state_dict()[k], v) for k, v in state.items())
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00" * 20)
    with pytest.raises(DataError, match="safetensors"):
        load_torch_file(bad)


def test_convert_weights_once_then_no_trust_needed(tmp_path, capsys):
    """HAMT-style file (wrapper prefixes + training args that need a full unpickle) -> .safetensors."""
    torch.manual_seed(1)
    vit = vit_tiny(img_size=32)
    wrapped = {"vln_bert.vision_backbone." + k: v for k, v in vit.state_dict().items()}
    wrapped["vln_bert.lang.weight"] = torch.zeros(3)
    path = tmp_path / "vit_step_22000.pt"
    torch.save({"state_dict": wrapped, "args": argparse.Namespace(lr=1e-5)}, path)
    out = tmp_path / "vit.safetensors"
    assert main(["features", "convert-weights", str(path), "--out", str(out)]) == 2
    _one_line_error(capsys, "argparse.Namespace", "--trust-checkpoint")
    assert main(["features", "convert-weights", str(path), "--out", str(out), "--trust-checkpoint"]) == 0
    assert "wrote" in capsys.readouterr().out
    loaded = load_torch_file(out)
    assert set(loaded) == set(vit.state_dict())
    assert all(torch.equal(loaded[k], v) for k, v in vit.state_dict().items())
    assert main(["features", "convert-weights", str(path), "--out", str(tmp_path / "x.pt"), "--trust-checkpoint"]) == 2
    _one_line_error(capsys, ".safetensors")
    flat = tmp_path / "flat.pt"
    torch.save({"a": torch.ones(2), "epoch": 3}, flat)
    out_flat, n_flat = convert_to_safetensors(flat, tmp_path / "flat.safetensors", vit_only=False)
    assert n_flat == 1 and torch.equal(load_torch_file(out_flat)["a"], torch.ones(2))


def test_flat_conversion_of_a_nested_state_is_refused(tmp_path):
    path = tmp_path / "nested.pt"
    torch.save({"state_dict": {"a": torch.zeros(1)}}, path)
    with pytest.raises(DataError, match="holds no tensors"):
        convert_to_safetensors(path, tmp_path / "o.safetensors", vit_only=False)


def test_truncated_and_foreign_files_are_data_errors(tmp_path):
    good = tmp_path / "good.pt"
    torch.save(_tiny_state(), good)
    cut = tmp_path / "cut.pt"
    cut.write_bytes(good.read_bytes()[: 2000])
    for path in (cut, tmp_path / "text.pt"):
        if path.name == "text.pt":
            path.write_text("hello")
        with pytest.raises(DataError, match="not a torch checkpoint"):
            load_torch_file(path)
    with pytest.raises(DataError, match="not found"):
        load_torch_file(tmp_path / "missing.pt", what="weights")


def test_every_shipped_checkpoint_loads_without_a_full_unpickle():
    shipped = sorted(glob.glob(str(resources.files("avln") / "checkpoints" / "*.pt")))
    assert len(shipped) >= 5
    for path in shipped:
        state = load_torch_file(path)  # trust=False
        assert isinstance(state, dict) and state, path


def test_no_full_unpickle_outside_the_opt_in():
    """``weights_only=False`` appears once in the package: the ``trust`` branch of load_torch_file."""
    root = Path(resources.files("avln"))
    hits = [(p, n) for p in root.rglob("*.py") for n, line in enumerate(p.read_text().splitlines(), 1)
            if "weights_only=False" in line and not line.lstrip().startswith(("#", "``", "-"))]
    assert {p.name for p, _ in hits} == {"weights_io.py"}, hits
    plain = [(p.name, n) for p in root.rglob("*.py") for n, line in enumerate(p.read_text().splitlines(), 1)
             if "torch.load(" in line and p.name != "weights_io.py" and not line.lstrip().startswith("#")
             and "``" not in line]
    assert plain == [], plain
