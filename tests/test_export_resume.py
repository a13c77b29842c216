"""A killed ``avln features export`` loses nothing: every viewpoint is logged as it is encoded and
``--resume`` encodes only the rest, writing the file (and sidecar) an uninterrupted export writes; a
cut-short last line is encoded again, a damaged line before it and a log of other settings are refused;
on two processes a resumed export still writes the one-process file."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

import avln.episodes as episodes
from avln.cli import main
from avln.export_log import FeatureLog, log_path, read
from tiny_setup import assert_resume_refused, sigkill_when_logged, with_settings

pytest.importorskip("mujoco")


def export_args(world, checkpoint, out, *extra) -> list[str]:
    # rank thresholds that make the untrained tiny ViT exit views, so exit-layer features are logged too
    return ["features", "export", "--world", str(world), "--checkpoint", str(checkpoint), "--method",
            "kext+thresholds", "--k", "2", "--aggressiveness", "0.05", "--threads", "1", "--no-progress",
            "--out", str(out), *extra]


def contents(path: Path) -> tuple[dict, dict, dict]:
    """(datasets with their attributes, file attributes, sidecar) of an export, creation time left out."""
    with h5py.File(path, "r") as f:
        data = {k: (f[k][...], dict(f[k].attrs)) for k in f}
        attrs = {k: v for k, v in f.attrs.items() if k != "created_utc"}
    sidecar = json.loads(Path(str(path) + ".json").read_text())
    sidecar["attrs"].pop("created_utc")
    return data, attrs, sidecar


def assert_same_export(a: Path, b: Path) -> None:
    (da, aa, sa), (db, ab, sb) = contents(a), contents(b)
    assert list(da) == list(db)
    for key in da:
        assert np.array_equal(da[key][0], db[key][0]) and da[key][0].dtype == db[key][0].dtype
        assert da[key][1] == db[key][1]
    assert set(aa) == set(ab) and all(np.array_equal(aa[k], ab[k]) for k in aa)
    assert sa == sb and list(sa["viewpoints"]) == list(sb["viewpoints"])


@pytest.fixture(scope="module")
def reference(tiny_world, tiny_checkpoint, tmp_path_factory):
    """An uninterrupted export, and its whole progress log (kept, as if killed just before the file)."""
    out = tmp_path_factory.mktemp("ref") / "f.hdf5"
    mp = pytest.MonkeyPatch()
    mp.setattr(FeatureLog, "finish", lambda self: None)
    try:
        assert main(export_args(tiny_world, tiny_checkpoint, out)) == 0
    finally:
        mp.undo()
    log = log_path(out).read_bytes()
    log_path(out).unlink()
    with h5py.File(out, "r") as f:
        n = len(f)
    sidecar = json.loads(Path(str(out) + ".json").read_text())
    assert any(v["views"]["exited"] for v in sidecar["viewpoints"].values())  # exits happened
    assert n >= 10 and log.count(b"\n") == 1 + n
    return out, log, n


def counting_encodes(monkeypatch) -> list[int]:
    """Spy on the observer the export encodes through: one entry per viewpoint encoded."""
    seen: list[int] = []
    real = episodes.EncoderObserver.observe

    def spy(self, ep):
        seen.append(1)
        return real(self, ep)

    monkeypatch.setattr(episodes.EncoderObserver, "observe", spy)
    return seen


def test_uninterrupted_export_leaves_no_log(tiny_world, tiny_checkpoint, tmp_path):
    out = tmp_path / "f.hdf5"
    assert main(export_args(tiny_world, tiny_checkpoint, out, "--limit", "3")) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.hdf5", "f.hdf5.json"]


def test_sigkilled_export_resumes_to_the_uninterrupted_file(tiny_world, tiny_checkpoint, reference, tmp_path, capsys,
                                                            monkeypatch):
    ref, _, n = reference
    out = tmp_path / "f.hdf5"
    log = log_path(out)
    sigkill_when_logged(export_args(tiny_world, tiny_checkpoint, out), log, 1 + 3, 120)  # header + 3 viewpoints
    assert not out.exists()
    kept = read(log)
    assert 3 <= len(kept.rows) < n  # killed part way
    seen = counting_encodes(monkeypatch)
    assert main(export_args(tiny_world, tiny_checkpoint, out, "--resume")) == 0
    assert f"resuming: {len(kept.rows)} viewpoint(s)" in capsys.readouterr().err
    assert len(seen) == n - len(kept.rows)  # only what the log lacked was encoded
    assert_same_export(ref, out)
    assert not log.exists()


def test_a_cut_short_last_line_is_encoded_again(tiny_world, tiny_checkpoint, reference, tmp_path, capsys, monkeypatch):
    ref, full, n = reference
    lines = full.split(b"\n")
    out = tmp_path / "f.hdf5"
    log_path(out).write_bytes(b"\n".join(lines[:5]) + b"\n" + lines[5][: len(lines[5]) // 2])  # 4 whole + half
    seen = counting_encodes(monkeypatch)
    assert main(export_args(tiny_world, tiny_checkpoint, out, "--resume")) == 0
    err = capsys.readouterr().err
    assert "resuming: 4 viewpoint(s)" in err and "1 line(s) cut short or unreadable, encoded again" in err
    assert len(seen) == n - 4
    assert_same_export(ref, out)


def test_a_damaged_line_before_the_last_is_refused(tiny_world, tiny_checkpoint, reference, tmp_path, capsys):
    _, full, _ = reference
    lines = full.split(b"\n")
    lines[2] = lines[2][:100] + b"#" + lines[2][101:]  # not a cut: a changed byte mid-file
    out = tmp_path / "f.hdf5"
    log_path(out).write_bytes(b"\n".join(lines))
    assert main(export_args(tiny_world, tiny_checkpoint, out, "--resume")) == 2
    assert "line 3 is unreadable but not the last one" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("change, expect", [
    (["--k", "3"], "attrs.settings: "),
    (["--method", "kext"], "attrs.method: 'kext+thresholds' in the log, 'kext' now"),
    (["--limit", "4"], "viewpoints_sha256"),
])
def test_resume_with_other_settings_is_refused(tiny_world, tiny_checkpoint, reference, tmp_path, capsys, change,
                                               expect):
    out = tmp_path / "f.hdf5"
    args = with_settings(export_args(tiny_world, tiny_checkpoint, out, "--resume"), change)
    assert_resume_refused(args, log_path(out), reference[1], capsys, "was written by an export with other settings",
                          expect)
    assert not out.exists()


def test_without_resume_an_old_log_is_started_afresh(tiny_world, tiny_checkpoint, reference, tmp_path, monkeypatch):
    ref, full, n = reference
    out = tmp_path / "f.hdf5"
    log_path(out).write_bytes(full[: len(full) // 2])
    seen = counting_encodes(monkeypatch)
    assert main(export_args(tiny_world, tiny_checkpoint, out)) == 0
    assert len(seen) == n
    assert_same_export(ref, out)


def test_two_processes_resume_a_one_process_log(tiny_world, tiny_checkpoint, reference, tmp_path, monkeypatch):
    """Rank 0 reads the log and tells the others what is done; each encodes its block of the rest."""
    ref, full, n = reference
    out = tmp_path / "f.hdf5"
    lines = full.split(b"\n")
    log_path(out).write_bytes(b"\n".join(lines[:4]) + b"\n")  # header + 3 viewpoints
    monkeypatch.setenv("AVLN_EXPORT_CHUNK", "2")
    assert main(export_args(tiny_world, tiny_checkpoint, out, "--resume", "--procs", "2")) == 0
    assert_same_export(ref, out)
    assert not log_path(out).exists()
