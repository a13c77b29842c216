"""``avln eval`` / ``avln calibrate`` over several processes (``--procs N``, or torchrun) give the
one-process report: episodes are sharded in a fixed order and gathered back in the items' order, so the
metrics and the paired statistics see the same episodes in the same order."""

import json
import os
import socket
import subprocess
import sys

import pytest

from avln.cli import main
from avln.distributed import Group
from avln.resume import partial_path
from test_resume import episodes, eval_args  # the same runs, compared the same way
from tiny_setup import run_keeping_partial_log

pytest.importorskip("mujoco")



@pytest.fixture(scope="module")
def one_process(tiny_world, walking_checkpoint, tmp_path_factory):
    """The one-process report, its episodes and its whole partial log (kept, as if killed at the end)."""
    out = tmp_path_factory.mktemp("one") / "eval.json"
    run_keeping_partial_log(eval_args(tiny_world, walking_checkpoint, out))
    log = partial_path(out).read_bytes()
    partial_path(out).unlink()
    return json.loads(out.read_text()), episodes(out), log


@pytest.mark.parametrize("world_size", [1, 2, 3])
def test_shards_are_contiguous_blocks_and_unshard_restores_the_order(world_size):
    for n in range(8):
        items = list(range(n))
        parts = [Group(r, world_size).shard(items) for r in range(world_size)]
        assert sum(parts, []) == items  # consecutive blocks, rank by rank (a house's episodes stay together)
        assert max(map(len, parts)) - min(map(len, parts)) <= 1
        assert Group(0, world_size).unshard(parts) == items
    with pytest.raises(ValueError, match="not the blocks"):
        Group(0, 2).unshard([[1], [2, 3, 4]])


def test_two_processes_give_the_one_process_report(tiny_world, walking_checkpoint, one_process, tmp_path):
    out = tmp_path / "eval.json"
    assert main(eval_args(tiny_world, walking_checkpoint, out, "--procs", "2")) == 0
    report, rows, _ = one_process
    got = json.loads(out.read_text())
    assert got == report  # metrics, paired intervals and McNemar, cache stats, bank entries
    assert got["results"][1]["cache"]["hits"] > 0 and got["results"][1]["paired_vs_base"] is not None
    assert episodes(out) == rows  # every record, in the items' order
    assert not list(tmp_path.glob("*.partial*"))


def test_two_processes_resume_a_one_process_log(tiny_world, walking_checkpoint, one_process, tmp_path):
    """A run killed with one process resumed with two: each rank takes its share of what is missing."""
    out = tmp_path / "eval.json"
    lines = one_process[2].split(b"\n")
    assert len(lines) == 1 + 12 + 1
    partial_path(out).write_bytes(b"\n".join(lines[:1 + 5]) + b"\n")  # header + 5 of 12 episodes
    assert main(eval_args(tiny_world, walking_checkpoint, out, "--procs", "2", "--resume")) == 0
    assert json.loads(out.read_text()) == one_process[0] and episodes(out) == one_process[1]
    assert not list(tmp_path.glob("*.partial*"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_torchrun_gives_the_one_process_report(tiny_world, walking_checkpoint, one_process, tmp_path):
    out = tmp_path / "eval.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node", "2",
           "--rdzv_backend", "c10d", "--rdzv_endpoint", f"127.0.0.1:{_free_port()}",
           "-m", "avln", *eval_args(tiny_world, walking_checkpoint, out)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(out.read_text()) == one_process[0] and episodes(out) == one_process[1]


def test_calibrate_on_two_processes_decides_as_one(tiny_world, walking_checkpoint, tmp_path):
    reports = []
    for procs in ("1", "2"):
        out = tmp_path / procs / "cal.json"
        rc = main(["calibrate", "--world", str(tiny_world), "--checkpoint", str(walking_checkpoint), "--limit", "4",
                   "--max-sr-drop", "0.05", "--k-values", "2", "--a-values", "0,0.02", "--lsh-values", "off,0.9",
                   "--no-progress", "--procs", procs, "--json", str(out)])
        report = json.loads(out.read_text())
        report.pop("seconds")
        reports.append((rc, report))
    assert reports[0] == reports[1]
    assert len(reports[0][1]["records"]) >= 3


def test_procs_is_refused_under_torchrun_and_below_one(tiny_world, walking_checkpoint, tmp_path, capsys, monkeypatch):
    out = tmp_path / "eval.json"
    assert main(eval_args(tiny_world, walking_checkpoint, out, "--procs", "0")) == 2
    assert "--procs must be >= 1" in capsys.readouterr().err
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert main(eval_args(tiny_world, walking_checkpoint, out, "--procs", "2")) == 2
    assert "under torchrun leave --procs at 1" in capsys.readouterr().err
