"""Every trainer ends through avln.agent.checkpoint.publish: the full trainers (reference, DUET-like) write
their card as ``meta`` alone and install it as the shipped default, the fine-tunes stamp file name, sha256 and
size first. The cards' bytes are the ones the trainers' own writers produced (their expressions are kept here)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from avln.agent import checkpoint
from avln.agent.model import AgentConfig, NavAgent
from avln.duet.model import DuetConfig, DuetPolicy
from avln.models.vit import VisionTransformer, ViTConfig

META = {"trained_with": "avln train agent", "command": None, "seed": 0, "threads": 1, "fp16_weights": True,
        "features": {"layers": [4, 6], "viewpoints": 12, "wall_s": 1.5},
        "sr": {"val_seen": 0.25, "val_unseen": 0.125}}


@pytest.fixture
def installed(tmp_path, monkeypatch) -> Path:
    """avln/checkpoints stand-in: installs land here, not in the package."""
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    monkeypatch.setattr(checkpoint, "default_checkpoint_path", lambda: folder / checkpoint.CHECKPOINT_NAME)
    return folder


def _vit() -> VisionTransformer:
    return VisionTransformer(ViTConfig(img_size=32, embed_dim=16, depth=1, num_heads=2))


@pytest.mark.parametrize("which", ["reference", "duet"])
def test_full_trainers_write_meta_alone_and_install_as_the_default(which, tmp_path, installed, capsys):
    out = tmp_path / "run"
    if which == "reference":
        from avln.agent.pipeline import _save

        _save(out, _vit(), NavAgent(AgentConfig(vocab_size=10, img_dim=16, hidden=16, heads=2, lang_layers=1,
                                                xmodal_layers=1)), META, install=True)
        ckpt, card = out / "reference.pt", out / "reference.json"
    else:
        from avln.duet.train import save

        ckpt = save(out, _vit(), DuetPolicy(DuetConfig(vocab_size=10, img_dim=16, hidden=16, heads=2, lang_layers=1,
                                                       local_layers=1, global_layers=1)), META, install=True)
        assert ckpt == out / "duet.pt"
        card = out / "duet.json"
    assert card.read_text() == json.dumps(META, indent=2) + "\n"  # the trainers' card as they wrote it
    assert (installed / ckpt.name).read_bytes() == ckpt.read_bytes()
    assert (installed / card.name).read_bytes() == card.read_bytes()
    assert f"installed as {installed / ckpt.name}" in capsys.readouterr().out


def test_fine_tune_cards_stamp_the_file_first(tmp_path, installed, capsys):
    ckpt = tmp_path / "reference_cvdn.pt"
    ckpt.write_bytes(b"weights")
    meta = {**META, "paired_vs_base": {"val_unseen": {"SR": {"base": 12.5, "finetuned": 25.0}}}}
    card = checkpoint.publish(ckpt, meta, install_it=True, usage="avln eval --checkpoint {stem}")
    expected = json.dumps({"file": ckpt.name, "sha256": hashlib.sha256(b"weights").hexdigest(),
                           "size_mb": round(len(b"weights") / 1e6, 2), **meta}, indent=2, default=float) + "\n"
    assert card == tmp_path / "reference_cvdn.json" and card.read_text() == expected
    assert (installed / "reference_cvdn.json").read_text() == expected
    assert (installed / "reference_cvdn.pt").read_bytes() == b"weights"
    assert "(avln eval --checkpoint reference_cvdn)" in capsys.readouterr().out
