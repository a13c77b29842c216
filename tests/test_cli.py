"""``avln``'s error contract: bad input (``DataError``, argparse) is one line on stderr and exit status 2;
any other exception is a bug and propagates with its traceback, whatever its type."""

import json
import subprocess
import sys

import pytest

from avln.cli import main
from avln.graph import DataError, MissingDataError


def _one_line_error(capsys, *words: str) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("avln: error: ") and "\n" not in err and "Traceback" not in err, err
    for w in words:
        assert w in err, (w, err)
    return err


def test_bad_input_is_a_one_line_error_with_status_2(tmp_path, capsys):
    """One bad input per command group, none needing a built world."""
    empty = tmp_path / "empty"
    empty.mkdir()
    (tmp_path / "r2r").mkdir()
    (tmp_path / "r2r" / "R2R_val_unseen.json").write_text("{not json")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file")
    cases = [
        (["stats", "r2r", "--data-dir", str(empty)], ("annotation file not found",)),
        (["stats", "r2r", "--data-dir", str(tmp_path)], ("not valid JSON",)),
        (["eval", "--world", str(tmp_path / "nope")], ("not found", "avln world build")),
        (["eval", "--world", str(empty), "--corruption", "fog"], ("unknown corruption 'fog'",)),
        (["calibrate", "--world", str(tmp_path / "nope"), "--max-sr-drop", "0.05"], ("avln world build",)),
        (["calibrate", "--world", str(empty), "--max-sr-drop", "5"], ("fraction",)),
        (["robustness", "--world", str(empty), "--out", str(tmp_path / "o"), "--k=-1"], ("--k",)),
        (["bench", "encoder", "--model", "vit-tiny", "--weights", str(tmp_path / "missing.pt")], ("weights not found",)),
        (["bench", "encoder", "--model", "vit-tiny", "--weights", str(garbage)], ("not a torch checkpoint",)),
        (["world", "build", "--preset", "tiny", "--houses", "1", "--out", str(tmp_path / "w")], ("at least 2 houses",)),
        (["world", "build", "--preset", "tiny", "--image-size", "0", "--out", str(tmp_path / "w")], ("image_size",)),
        (["world", "map", str(empty), "--scan", "house00", "--out", str(tmp_path / "m.png")], ("unknown scan",)),
        (["eval", "--world", str(empty), "--denoise", "blur9"], ("unknown denoiser 'blur9'",)),
        (["eval", "--world", str(empty), "--agent", "no_such_module_xyz:make"], ("cannot import module",)),
        (["train", "agent", "--world", str(empty), "--out", str(tmp_path / "run")], ("vit.pt not found", "avln train vit")),
    ]
    for argv, words in cases:
        assert main(argv) == 2, argv
        _one_line_error(capsys, *words)
    assert not (tmp_path / "w").exists() and not (tmp_path / "o").exists()


def test_input_errors_are_data_errors_where_they_are_raised(tmp_path):
    """The library raises DataError for what a user names or points at (and stays a ValueError /
    FileNotFoundError for callers that catch those)."""
    from avln.agent.checkpoint import load_reference
    from avln.evaluation import method_mechanisms
    from avln.mechanisms.lsh import LSHConfig
    from avln.robustness import CorruptionConfig

    for bad in ("kext+bogus", "mue+thresholds", ""):
        with pytest.raises(DataError):
            method_mechanisms(bad)
    with pytest.raises(DataError, match="LSH similarity metric"):
        LSHConfig(metric="bogus")
    with pytest.raises(DataError):
        CorruptionConfig("low_lighting", 9)
    with pytest.raises(MissingDataError, match="checkpoint not found") as exc:
        load_reference(tmp_path / "missing.pt")
    assert isinstance(exc.value, FileNotFoundError) and isinstance(exc.value, ValueError)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file")
    with pytest.raises(DataError, match="not a reference checkpoint"):
        load_reference(garbage)


@pytest.mark.parametrize("error", [KeyError("views"), ValueError("deep bug"), FileNotFoundError("cache.npy"),
                                   TypeError("bad operand"), RuntimeError("shape mismatch")])
def test_a_programming_error_propagates(monkeypatch, tmp_path, capsys, error):
    """Not caught, whatever its type: a plain ValueError / FileNotFoundError from deep code is a bug too."""
    import avln.stats

    def broken(*args, **kwargs):
        raise error

    monkeypatch.setattr(avln.stats, "dataset_stats", broken)
    with pytest.raises(type(error)) as exc:
        main(["stats", "r2r", "--data-dir", str(tmp_path)])
    assert exc.value is error and "avln: error" not in capsys.readouterr().err
    # the same place raising a DataError is the user's error
    monkeypatch.setattr(avln.stats, "dataset_stats", lambda *a, **k: (_ for _ in ()).throw(DataError("bad split")))
    assert main(["stats", "r2r", "--data-dir", str(tmp_path)]) == 2
    assert "avln: error: bad split" in capsys.readouterr().err


def test_a_programming_error_prints_its_traceback(tmp_path):
    """End to end in a fresh interpreter: a bug exits 1 with a traceback naming the error; bad input exits 2
    with one line."""
    code = ("import sys, avln.stats\n"
            "def broken(*a, **k):\n"
            "    return {}['missing_key']\n"
            "avln.stats.dataset_stats = broken\n"
            "from avln.cli import main\n"
            "sys.exit(main(sys.argv[1:]))\n")
    bug = subprocess.run([sys.executable, "-c", code, "stats", "r2r", "--data-dir", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert bug.returncode == 1
    assert "Traceback (most recent call last)" in bug.stderr and "KeyError: 'missing_key'" in bug.stderr
    assert "avln: error" not in bug.stderr
    bad = subprocess.run([sys.executable, "-m", "avln.cli", "stats", "r2r", "--data-dir", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.strip().startswith("avln: error: annotation file not found")
    assert "Traceback" not in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_argparse_errors_keep_status_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["stats", "r2r", "--ks", "a,b"])
    assert exc.value.code == 2 and "--ks" in capsys.readouterr().err


def test_demo_evaluates_a_stated_subset_by_default(tmp_path, monkeypatch, capsys):
    """``avln demo`` stays minutes on a fresh machine: the first DEMO_LIMIT instructions, said so; --limit 0
    runs the whole split (what the published tables use)."""
    import avln.commands.eval as eval_cmd
    from avln.cli import build_parser

    (tmp_path / "world.json").write_text("{}")  # an existing world: no build
    seen = []
    monkeypatch.setattr(eval_cmd, "run_eval", lambda a: seen.append(a) or 0)
    for extra, limit in (([], eval_cmd.DEMO_LIMIT), (["--limit", "0"], None), (["--limit", "9"], 9)):
        args = build_parser().parse_args(["demo", "--world", str(tmp_path), "--out", str(tmp_path / "o"), *extra])
        assert args.func(args) == 0
        assert seen[-1].limit == limit and seen[-1].out == str(tmp_path / "o" / "eval.json")
        err = capsys.readouterr().err
        assert (f"the first {limit} val_unseen instructions (a subset" in err) == (limit is not None)


def test_eval_task_is_the_dataset_option():
    from avln.cli import build_parser

    args = build_parser().parse_args(["eval", "--world", "w", "--task", "cvdn"])
    assert args.dataset == "cvdn"
    assert build_parser().parse_args(["eval", "--world", "w", "--dataset", "soon"]).dataset == "soon"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["eval", "--world", "w", "--task", "r2r_front"])
