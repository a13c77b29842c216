"""The decision protocol (avln.protocol): ``avln calibrate --json C.json`` writes the chosen setting with
what it was chosen on; ``avln eval --chosen C.json`` runs it as the row labelled calibrated on another split,
and refuses the split it was chosen on and another checkpoint; a report split cannot be calibrated on."""

import json
import shutil

import pytest

from avln.cli import main
from avln.protocol import CHOSEN_FORMAT, split_fingerprint, split_role, world_fingerprint

#: k = 35 with exits and cache off encodes what base does: always within any budget (one run to search)
SMALL = ["--k-values", "35", "--a-values", "0", "--lsh-values", "off", "--limit", "3", "--no-progress"]


@pytest.fixture(scope="module")
def chosen(one_thread, tiny_world, tiny_checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("protocol") / "C.json"
    assert main(["calibrate", "--world", str(tiny_world), "--checkpoint", str(tiny_checkpoint), "--split", "val_seen",
                 "--max-sr-drop", "0.05", "--json", str(out), *SMALL]) == 0
    return out


def test_calibrate_writes_the_setting_grid_split_and_fingerprints(chosen, tiny_world, tiny_checkpoint):
    from avln.resume import file_sha256

    proto = json.loads(chosen.read_text())["protocol"]
    assert proto["format"] == CHOSEN_FORMAT and proto["avln_version"]
    assert proto["searched"] == {"world": str(tiny_world), "dataset": "r2r", "split": "val_seen", "role": "development",
                                 "world_fingerprint": world_fingerprint(tiny_world),
                                 "split_fingerprint": split_fingerprint(tiny_world, "r2r", "val_seen")}
    assert proto["agent"]["checkpoint_sha256"] == file_sha256(tiny_checkpoint)
    assert proto["grid"]["k"] == [35] and proto["grid"]["lsh_threshold"] == [None]
    assert proto["setting"]["label"] == "k=35,A=0,lsh=off" and proto["setting"]["params"]["k"] == 35


def test_eval_runs_the_chosen_setting_as_calibrated_on_another_split(chosen, tiny_world, tiny_checkpoint, tmp_path):
    out = tmp_path / "eval.json"
    assert main(["eval", "--world", str(tiny_world), "--checkpoint", str(tiny_checkpoint), "--split", "val_unseen",
                 "--methods", "base,kext", "--k", "2", "--limit", "3", "--chosen", str(chosen), "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    rows = {r["label"]: r for r in report["results"]}
    assert [r["calibrated"] for r in report["results"]] == [False, False, True]
    cal = rows["calibrated"]
    assert cal["method"] == "kext" and cal["params"]["k"] == 35 and rows["kext"]["params"]["k"] == 2
    # k = 35 encodes every view base does: the calibrated row is base's, paired on the same episodes
    assert (cal["SR"], cal["GMACs"]) == (rows["base"]["SR"], rows["base"]["GMACs"])
    assert report["chosen"]["file"] == str(chosen) and report["chosen"]["searched"]["split"] == "val_seen"
    assert len(report["chosen"]["sha256"]) == 64


def test_eval_refuses_the_split_it_was_chosen_on_and_another_checkpoint(chosen, tiny_world, tiny_checkpoint, tmp_path,
                                                                     capsys):
    common = ["eval", "--world", str(tiny_world), "--methods", "base", "--limit", "3", "--chosen", str(chosen)]
    assert main(common + ["--checkpoint", str(tiny_checkpoint), "--split", "val_seen"]) == 2
    assert "the split this run reports on" in capsys.readouterr().err
    other = tmp_path / "other.pt"
    other.write_bytes(tiny_checkpoint.read_bytes() + b"\0")  # other bytes: another checkpoint by its hash
    assert main(common + ["--checkpoint", str(other), "--split", "val_unseen"]) == 2
    assert "was chosen for the checkpoint" in capsys.readouterr().err
    # the same houses copied elsewhere are the same world: still refused on the searched split
    copy = tmp_path / "copy"
    shutil.copytree(tiny_world / "connectivity", copy / "connectivity")
    shutil.copytree(tiny_world / "r2r", copy / "r2r")
    assert world_fingerprint(copy) == world_fingerprint(tiny_world)
    assert main(["eval", "--world", str(copy), "--methods", "base", "--chosen", str(chosen), "--checkpoint",
                 str(tiny_checkpoint), "--split", "val_seen", "--source", "none"]) == 2
    err = capsys.readouterr().err.strip()
    assert "the split this run reports on" in err and len(err.splitlines()) == 1


def test_a_file_without_a_chosen_setting_is_refused(tiny_world, tiny_checkpoint, tmp_path, capsys):
    bad = tmp_path / "old.json"
    bad.write_text(json.dumps({"chosen": {"label": "k=2"}}))  # a calibration report from before the protocol
    assert main(["eval", "--world", str(tiny_world), "--checkpoint", str(tiny_checkpoint), "--methods", "base",
                 "--chosen", str(bad)]) == 2
    assert "no chosen setting" in capsys.readouterr().err


def test_calibrate_refuses_a_report_split(one_thread, tiny_world, tiny_checkpoint, tmp_path, capsys):
    world = tmp_path / "w"
    world.mkdir()
    for sub in ("connectivity", "r2r"):
        shutil.copytree(tiny_world / sub, world / sub)
    meta = json.loads((tiny_world / "world.json").read_text())
    assert split_role(tiny_world, "val_unseen") == "development"
    (world / "world.json").write_text(json.dumps({**meta, "split_roles": {"val_unseen": "report"}}))
    assert split_role(world, "val_unseen") == "report"
    assert main(["calibrate", "--world", str(world), "--checkpoint", str(tiny_checkpoint), "--split", "val_unseen",
                 "--max-sr-drop", "0.05", *SMALL]) == 2
    assert "is a report split" in capsys.readouterr().err
