"""Resume logs (``avln eval/calibrate/robustness --resume``) and feature-export logs (``avln features export
--resume``) record the log format and the avln version in their header; a log of another format or version,
or one from before versions were recorded, is refused naming both (exit 2 from the command line)."""

from __future__ import annotations

import json

import pytest

import avln
from avln.cli import main
from avln.export_log import MARKER, FeatureLog, log_path
from avln.graph import DataError
from avln.resume import FORMAT, HEADER_KEY, VERSION_KEY, EpisodeLog, partial_path

NOW = avln.__version__


def open_episode_log(out, settings):
    return EpisodeLog(out, settings, resume=True, note=lambda msg: None).open()


def open_feature_log(out, settings):
    return FeatureLog(out, settings, resume=True, note=lambda msg: None).open()


#: (the log's marker, where it lies for a run writing OUT, how a resumed run opens it)
LOGS = {"episode log": (HEADER_KEY, partial_path, open_episode_log),
        "feature export log": (MARKER, log_path, open_feature_log)}


@pytest.mark.parametrize("what", sorted(LOGS))
def test_the_header_records_the_format_and_the_avln_version(tmp_path, what):
    marker, where, _ = LOGS[what]
    out = tmp_path / "out.json"
    log = (EpisodeLog(out, {"a": 1}, note=lambda msg: None) if marker == HEADER_KEY
           else FeatureLog(out, {"a": 1}, note=lambda msg: None))
    log.open()
    log.close()
    header = json.loads(where(out).read_text().splitlines()[0])
    assert header[marker] == FORMAT and header[VERSION_KEY] == NOW and header["settings"] == {"a": 1}


@pytest.mark.parametrize("what", sorted(LOGS))
@pytest.mark.parametrize("header, says", [
    ({VERSION_KEY: "0.0.9"}, f"written by avln 0.0.9, this is avln {NOW}"),
    ({}, f"written by avln before version recording (its header has no {VERSION_KEY}); avln {NOW}"),
    ({"format": 2, VERSION_KEY: "0.2.0"}, f"format 2 (written by avln 0.2.0); avln {NOW} reads format {FORMAT}"),
    ({"format": 2}, f"format 2 (written by an avln from before version recording); avln {NOW} reads format {FORMAT}"),
])
def test_a_log_of_another_version_or_format_is_refused_naming_both(tmp_path, what, header, says):
    marker, where, open_log = LOGS[what]
    out = tmp_path / "out.json"
    line = {marker: header.get("format", FORMAT), "settings": {"a": 1},
            **{k: v for k, v in header.items() if k != "format"}}
    where(out).write_text(json.dumps(line) + "\n")
    before = where(out).read_bytes()
    with pytest.raises(DataError) as err:
        open_log(out, {"a": 1})
    assert str(where(out)) in str(err.value) and what in str(err.value) and says in str(err.value)
    assert where(out).read_bytes() == before  # refused before touching it


@pytest.mark.parametrize("what", sorted(LOGS))
def test_a_log_of_this_version_resumes(tmp_path, what):
    marker, where, open_log = LOGS[what]
    out = tmp_path / "out.json"
    where(out).write_text(json.dumps({marker: FORMAT, VERSION_KEY: NOW, "settings": {"a": 1}}) + "\n")
    log = open_log(out, {"a": 1})
    if isinstance(log, EpisodeLog):
        log.close()


def test_avln_eval_resume_refuses_another_versions_log_with_exit_2(tiny_world, tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "eval.json"
    old = json.dumps({HEADER_KEY: FORMAT, VERSION_KEY: "0.0.9", "settings": {}}) + "\n"
    partial_path(out).write_text(old)
    argv = ["eval", "--world", str(tiny_world), "--checkpoint", str(tiny_checkpoint), "--split", "val_seen",
            "--limit", "1", "--methods", "base", "--threads", "1", "--json", str(out), "--resume"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"written by avln 0.0.9, this is avln {NOW}" in err[0] and str(partial_path(out)) in err[0]
    assert partial_path(out).read_text() == old
