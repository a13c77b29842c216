"""``--device`` (:mod:`avln.device`): ``cpu`` is the default and gives the very same report and features;
``auto`` without a GPU is ``cpu``; asking for CUDA where there is none is a clear error (status 2) from every
command that encodes; runtime backends are refused on a GPU; ranks map to their node's GPUs. On a machine
with CUDA, the encoder (budgeted-batch exits, k-extension, the cache, token merging) and a whole tiny-world
evaluation give the CPU's results."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from avln.cli import main
from avln.device import canonical, check_backend, device_info, module_device, parse_device, resolve_device
from avln.distributed import Group
from avln.graph import DataError

GPU = torch.cuda.is_available()
needs_gpu = pytest.mark.skipif(not GPU, reason="needs a CUDA GPU (torch.cuda.is_available() is False)")
no_gpu = pytest.mark.skipif(GPU, reason="checks what happens on a machine without CUDA")
TIMING = ("encoder_seconds", "agent_seconds", "wall_ms_per_step", "encoder_ms_per_step", "wall_speedup")


def test_device_specs_parse_and_bad_ones_are_refused():
    for spec in ("cpu", "CUDA", "cuda:1", "auto", " cpu "):
        assert parse_device(spec) == spec.strip().lower()
    for bad in ("gpu", "cuda:", "cuda:x", "mps", "cuda:1:2"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected one of cpu, cuda, cuda:N, auto"):
            parse_device(bad)
    with pytest.raises(DataError, match="expected one of"):
        canonical("tpu")  # a config built in code is checked too
    with pytest.raises(SystemExit) as exc:  # argparse's usage error
        main(["bench", "encoder", "--device", "gpu"])
    assert exc.value.code == 2


@no_gpu
def test_auto_is_cpu_without_a_gpu():
    assert canonical("auto") == "cpu" and resolve_device("auto") == torch.device("cpu")
    assert device_info(resolve_device("auto")) == {"device": "cpu"}


@no_gpu
@pytest.mark.parametrize("spec", ["cuda", "cuda:0", "cuda:3"])
def test_cuda_without_a_gpu_is_a_clear_error(spec):
    with pytest.raises(DataError, match=rf"--device {spec}: CUDA is not available here .*use --device cpu"):
        resolve_device(spec)


def test_ranks_take_their_local_gpu(monkeypatch):
    """cuda under torchrun / --procs: LOCAL_RANK (else a --procs group's rank) modulo the GPUs seen."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    monkeypatch.delenv("LOCAL_RANK", raising=False)
    assert resolve_device("cuda") == torch.device("cuda", 0)
    assert resolve_device("cuda", Group(1, 2)) == torch.device("cuda", 1)
    assert resolve_device("auto", Group(3, 4)) == torch.device("cuda", 1)
    monkeypatch.setenv("LOCAL_RANK", "2")
    assert resolve_device("cuda", Group(6, 8)) == torch.device("cuda", 0)  # node-local, not the global rank
    assert resolve_device("cuda:1", Group(0, 2)) == torch.device("cuda", 1)  # an explicit card, for every rank
    assert canonical("auto") == "cuda"
    with pytest.raises(DataError, match="sees 2 GPU"):
        resolve_device("cuda:2")


def test_runtime_backends_are_refused_on_a_gpu():
    check_backend("eager", torch.device("cuda", 0))
    for name in ("onnxruntime", "int8-dynamic", "openvino", "compile"):
        check_backend(name, torch.device("cpu"))
        with pytest.raises(DataError, match=f"--backend {name} is a CPU runtime"):
            check_backend(name, torch.device("cuda", 0))


def test_module_device_follows_the_parameters():
    assert module_device(torch.nn.Linear(2, 2)) == torch.device("cpu")
    assert module_device(object()) == torch.device("cpu")  # a backbone without tensors


# ------------------------------------------------------------------ the tiny world


def eval_args(world, checkpoint, out, *extra) -> list[str]:
    return ["eval", "--world", str(world), "--checkpoint", str(checkpoint), "--split", "val_seen", "--limit", "4",
            "--methods", "base,kext+thresholds,kext+lsh", "--k", "2", "--aggressiveness", "0.05", "--online",
            "--threads", "1", "--json", str(out), *extra]


def report_without_timing(out: Path) -> dict:
    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k not in TIMING}
        return [strip(v) for v in x] if isinstance(x, list) else x

    rows = [json.loads(l) for l in out.with_suffix(".episodes.jsonl").read_text().splitlines()]
    return strip({**json.loads(out.read_text()), "episode_rows": rows})


def test_cpu_is_the_default_and_gives_the_same_report(tiny_world, walking_checkpoint, tmp_path):
    default, cpu, auto = tmp_path / "default.json", tmp_path / "cpu.json", tmp_path / "auto.json"
    assert main(eval_args(tiny_world, walking_checkpoint, default)) == 0
    assert main(eval_args(tiny_world, walking_checkpoint, cpu, "--device", "cpu")) == 0
    a, b = report_without_timing(default), report_without_timing(cpu)
    assert a == b
    assert a["config"]["device"] == "cpu" and a["device"] == {"device": "cpu"}  # the report says where it ran
    if not GPU:  # auto on a CPU-only machine is cpu: the same report again
        assert main(eval_args(tiny_world, walking_checkpoint, auto, "--device", "auto")) == 0
        assert report_without_timing(auto) == a


def test_cpu_export_is_the_default_export(tiny_world, walking_checkpoint, tmp_path):
    files = {}
    for name, extra in (("default", []), ("cpu", ["--device", "cpu"])):
        files[name] = tmp_path / f"{name}.hdf5"
        assert main(["features", "export", "--world", str(tiny_world), "--checkpoint", str(walking_checkpoint),
                     "--method", "kext+thresholds", "--k", "2", "--aggressiveness", "0.05", "--limit", "5",
                     "--threads", "1", "--no-progress", "--out", str(files[name]), *extra]) == 0
    with h5py.File(files["default"], "r") as a, h5py.File(files["cpu"], "r") as b:
        assert list(a) == list(b) and all(np.array_equal(a[k][...], b[k][...]) for k in a)
        assert a.attrs["device"] == b.attrs["device"] == "cpu"


@no_gpu
def test_every_encoding_command_refuses_cuda_without_a_gpu(tiny_world, walking_checkpoint, tmp_path, capsys):
    common = ["--world", str(tiny_world), "--checkpoint", str(walking_checkpoint), "--device", "cuda"]
    commands = [
        ["eval", *common, "--split", "val_seen", "--limit", "1", "--methods", "base", "--json", str(tmp_path / "e.json")],
        ["eval", *common, "--split", "val_seen", "--limit", "1", "--methods", "base", "--procs", "2"],
        ["calibrate", *common, "--split", "val_seen", "--limit", "1", "--max-sr-drop", "0.05"],
        ["robustness", *common, "--split", "val_seen", "--limit", "1", "--out", str(tmp_path / "rob")],
        ["features", "export", *common, "--limit", "1", "--out", str(tmp_path / "f.hdf5")],
        ["bench", "encoder", "--model", "vit-tiny", "--panoramas", "1", "--device", "cuda"],
    ]
    for argv in commands:
        assert main(argv) == 2, argv
        assert "--device cuda: CUDA is not available here" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # refused before anything was written


# ------------------------------------------------------------------ on a GPU


def _encoders(vit, config):
    import copy

    from avln.encoder import AdaptivePanoramaEncoder

    gpu = copy.deepcopy(vit).to("cuda")
    return AdaptivePanoramaEncoder(vit, config), AdaptivePanoramaEncoder(gpu, config)


@needs_gpu
@pytest.mark.parametrize("method", ["base", "kext", "mue", "kext+thresholds", "all", "kext+tome"])
def test_the_encoder_on_cuda_gives_the_cpus_output(method):
    """Budgeted-batch exits included: the same views exit after the same blocks (a wide margin of threshold
    keeps float differences from flipping one), and features agree to 1e-4; MACs are the CPU's."""
    from avln.encoder import ViewStatus
    from avln.evaluation import MethodParams, method_config
    from avln.models.vit import vit_tiny

    torch.manual_seed(0)
    vit = vit_tiny(img_size=32).eval()
    params = MethodParams(k=2, aggressiveness=0.05, mue_threshold=0.9, lsh_metric="vit1" if method == "all" else None)
    cpu, gpu = _encoders(vit, method_config(method, params))
    assert gpu.device.type == "cuda"
    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, (36, 32, 32, 3), dtype=np.uint8)
    for step in range(3):  # the cache sees repeats from step 2 on
        images = base if step else rng.integers(0, 256, (36, 32, 32, 3), dtype=np.uint8)
        nav = [13, 17, 20 + step]
        a, b = cpu.encode(images, nav), gpu.encode(images, nav)
        assert b.features.device.type == "cpu"  # results come back to the CPU
        assert np.array_equal(a.status, b.status) and np.array_equal(a.layers, b.layers)
        assert a.block_rows == b.block_rows
        assert torch.allclose(a.features, b.features, atol=1e-4, rtol=0)
        assert cpu.macs(a) == gpu.macs(b) and a.overhead_macs == b.overhead_macs
        if method in ("mue", "kext+thresholds"):
            assert (a.status == ViewStatus.EXITED).any()  # exits were exercised


@needs_gpu
def test_the_feature_bank_on_cuda_replays_the_cpus_exits():
    from avln.bank import encode_layers
    from avln.models.vit import vit_tiny

    torch.manual_seed(0)
    vit = vit_tiny(img_size=32).eval()
    images = np.random.default_rng(1).integers(0, 256, (36, 32, 32, 3), dtype=np.uint8)
    a = encode_layers(vit, images)
    b = encode_layers(vit.to("cuda"), images)
    assert b.features.device.type == "cpu"
    assert torch.allclose(a.features, b.features, atol=1e-4) and torch.allclose(a.similarities, b.similarities, atol=1e-5)


def untrained_duet(world: Path, path: Path) -> Path:
    """An untrained DUET-like agent for the tiny world (a 32 px ViT-Tiny, as the reference checkpoint's)."""
    from avln.datasets import load_dataset
    from avln.duet.agent import save_duet
    from avln.duet.model import DuetConfig, DuetPolicy
    from avln.models.vit import vit_tiny
    from avln.text import Tokenizer

    torch.manual_seed(0)
    vit = vit_tiny(img_size=32)
    tok = Tokenizer.build([i.instruction for i in load_dataset("r2r", "train", world)], min_count=1)
    cfg = DuetConfig(vocab_size=len(tok), img_dim=192, hidden=32, heads=2, lang_layers=1, local_layers=1,
                     global_layers=1)
    return save_duet(path, vit, DuetPolicy(cfg, tok).eval(), {"note": "untrained, for tests"}, fp16=False)


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == pytest.approx(b, rel=1e-6, abs=1e-9)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return a == b


@needs_gpu
@pytest.mark.parametrize("agent", ["reference", "duet"])
def test_a_tiny_world_eval_on_cuda_gives_the_cpus_metrics(tiny_world, walking_checkpoint, tmp_path, agent):
    """The whole harness on the GPU (encoder, online exits, the cache, the agent) walks the CPU's episodes."""
    ckpt = walking_checkpoint if agent == "reference" else untrained_duet(tiny_world, tmp_path / "duet.pt")
    reports = {}
    for device in ("cpu", "cuda"):
        out = tmp_path / f"{device}.json"
        assert main(eval_args(tiny_world, ckpt, out, "--agent", agent, "--device", device)) == 0
        reports[device] = report_without_timing(out)
    cpu, gpu = reports["cpu"], reports["cuda"]
    assert gpu["device"]["device"].startswith("cuda:") and gpu["config"]["device"] == "cuda"
    assert [r["trajectory"] for r in cpu["episode_rows"]] == [r["trajectory"] for r in gpu["episode_rows"]]
    assert [r["macs_paper"] for r in cpu["episode_rows"]] == [r["macs_paper"] for r in gpu["episode_rows"]]
    for a, b in zip(cpu["results"], gpu["results"], strict=True):
        for k in ("SR", "SPL", "nDTW", "GMACs", "GMACs_full", "views_per_step", "mean_exit_layer", "cache"):
            assert _same(a[k], b[k]), (a["label"], k, a[k], b[k])


def test_a_log_from_before_device_existed_resumes_on_the_cpu_only(tmp_path):
    """Partial logs written before ``--device`` ran on the CPU: their header lacks the setting and is read
    as cpu, so such a run resumes with --device cpu and is refused with cuda, naming it."""
    from avln import __version__
    from avln.resume import FORMAT, HEADER_KEY, VERSION_KEY, EpisodeLog, partial_path

    out = tmp_path / "eval.json"
    old = {"command": "avln eval", "config": {"world_dir": "w", "split": "val_seen"}}
    header = {HEADER_KEY: FORMAT, VERSION_KEY: __version__, "settings": old}  # this version's header, no device
    partial_path(out).write_text(json.dumps(header) + "\n")
    now = lambda device: {"command": "avln eval", "config": {"world_dir": "w", "split": "val_seen", "device": device}}
    log = EpisodeLog(out, now("cpu"), resume=True, note=lambda msg: None).open()
    log.close()
    with pytest.raises(DataError, match="config.device: 'cpu' in the log, 'cuda' now"):
        EpisodeLog(out, now("cuda"), resume=True, note=lambda msg: None).open()
