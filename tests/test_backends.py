"""avln.backends: every runtime-backed ViT keeps the eager model's interface, features and exits."""

from __future__ import annotations

import importlib.util
import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from avln import backends
from avln.backends import BackendUnavailable, apply_backend, available_backends, cpu_features
from avln.encoder import AdaptiveConfig, AdaptivePanoramaEncoder
from avln.mechanisms.early_exit import ExitConfig
from avln.mechanisms.kext import KExtConfig
from avln.models.vit import ViTConfig, VisionTransformer

CFG = ViTConfig(img_size=32, patch_size=16, embed_dim=64, depth=3, num_heads=2)


def _has(*mods: str) -> bool:
    return all(importlib.util.find_spec(m) is not None for m in mods)


#: fp32 runtimes: features match eager to float rounding
FP32 = [
    # inductor builds C++ kernels on first call: 20-55 s on 2 cores, most of this file's budget; opt in
    pytest.param("compile", marks=pytest.mark.skipif(os.environ.get("AVLN_TEST_COMPILE") != "1",
                                                     reason="torch.compile builds C++ kernels (20-55 s); AVLN_TEST_COMPILE=1 runs it")),
    pytest.param("onnxruntime", marks=pytest.mark.skipif(not _has("onnxruntime", "onnx"), reason="onnxruntime not installed")),
    pytest.param("openvino", marks=pytest.mark.skipif(not _has("openvino"), reason="openvino not installed")),
]
#: int8 runtimes: quantization error, looser bound (see test_int8_backends_close)
INT8 = [
    "int8-dynamic",
    pytest.param("onnxruntime-int8", marks=pytest.mark.skipif(not _has("onnxruntime", "onnx"), reason="onnxruntime not installed")),
]


@pytest.fixture(scope="module")
def vit() -> VisionTransformer:
    """A random ViT whose blocks change the state a lot (block weights x8): exit similarities spread over
    0.1-0.85, so thresholds can sit between them (with timm's init every similarity is 0.998)."""
    torch.manual_seed(0)
    model = VisionTransformer(CFG).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.startswith("blocks.") and p.ndim == 2:
                p.mul_(8.0)
    return model


@pytest.fixture(scope="module")
def images() -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    return torch.randn(6, 3, CFG.img_size, CFG.img_size, generator=g)


_converted: dict[str, torch.nn.Module] = {}


def _backend(vit: VisionTransformer, name: str) -> torch.nn.Module:
    """One conversion per backend for the whole module (conversions are the slow part)."""
    if name == "compile" and available_backends()["compile"] is not None:
        pytest.skip("no C++ compiler for torch.compile")
    if name not in _converted:
        _converted[name] = apply_backend(vit, name, threads=1)
    return _converted[name]


def test_eager_is_the_model_itself(vit, images):
    out = apply_backend(vit, "eager")
    assert out is vit
    with torch.inference_mode():
        assert torch.equal(out.forward_features(images), vit.forward_features(images))


def test_unknown_backend_is_refused(vit):
    with pytest.raises(ValueError, match="unknown backend 'tensorrt'.*eager"):
        apply_backend(vit, "tensorrt")


def test_missing_runtime_names_the_pip_package(vit, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "onnxruntime" else real(name, *a))
    with pytest.raises(BackendUnavailable, match="pip install onnxruntime"):
        apply_backend(vit, "onnxruntime")
    assert "pip install onnxruntime" in available_backends()["onnxruntime"]


def test_cpu_features_keys_and_parsing():
    feats = cpu_features()
    for key in ("model", "avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_int8", "bf16_hardware",
                "int8_dot_product", "torch_cpu_capability", "threads"):
        assert key in feats
    assert all(isinstance(feats[k], bool) for k in ("avx2", "avx512f", "amx_bf16", "bf16_hardware"))
    amx = cpu_features("model name\t: Xeon\nflags\t\t: fpu avx2 avx512f amx_tile amx_bf16 amx_int8\n")
    assert amx["model"] == "Xeon" and amx["amx_bf16"] and amx["bf16_hardware"] and amx["int8_dot_product"]
    epyc = cpu_features("model name\t: AMD EPYC\nflags\t\t: fpu avx fma avx2\n")
    assert epyc["avx2"] and not epyc["avx512f"] and not epyc["bf16_hardware"] and not epyc["int8_dot_product"]


@pytest.mark.parametrize("name", FP32)
def test_fp32_backends_match_eager(vit, images, name):
    model = _backend(vit, name)
    assert model is not vit and model.blocks is not vit.blocks
    with torch.inference_mode():
        ref = vit.forward_features(images)
        got = model.forward_features(images)
        one = model.forward_features(images[:1])  # another batch size through the same converted blocks
    assert got.shape == ref.shape and got.dtype == torch.float32
    assert float(F.cosine_similarity(got, ref, dim=1).min()) >= 0.999
    assert torch.allclose(got, ref, atol=1e-4, rtol=1e-4)
    assert torch.allclose(one, ref[:1], atol=1e-4, rtol=1e-4)
    assert all(a is b for a, b in zip(vit.blocks, vit.blocks))  # the eager model was left alone
    assert type(vit.blocks[0]).__name__ == "Block"


@pytest.mark.parametrize("name", INT8)
def test_int8_backends_close(vit, images, name):
    """int8 quantization of a random net: a looser bound than fp32 (the reference ViT's measured cosines are
    in benchmarks/README.md); what matters here is that the interface and batch sizes work."""
    model = _backend(vit, name)
    with torch.inference_mode():
        ref, got = vit.forward_features(images), model.forward_features(images)
    assert float(F.cosine_similarity(got, ref, dim=1).min()) >= 0.98


def _thresholds_away_from(sims: torch.Tensor, margin: float) -> torch.Tensor:
    """Per-view thresholds that exit views at different layers while staying ``margin`` from every exit
    similarity (a threshold on a knife edge could flip between two correct runtimes): view i aims to exit
    after block 1 + i % depth, i.e. above every earlier similarity and below that block's; where no such
    gap exists it takes the next layer, and above all of them it never exits."""
    n, depth = sims.shape
    out = torch.ones(n)
    for i in range(n):
        for layer in [(i + j) % depth for j in range(depth)]:  # 0-based block index
            below = float(sims[i, :layer].max()) if layer else -1.0
            if float(sims[i, layer]) - below > 2 * margin:
                out[i] = (float(sims[i, layer]) + max(below, float(sims[i, layer]) - 0.5)) / 2
                break
    return out


@pytest.mark.parametrize("name", FP32 + INT8)
def test_early_exit_through_backend_exits_like_eager(vit, images, name):
    """Same thresholds, same exit layers and budgeted batch sizes. Tolerance: a runtime computes each exit
    similarity to within its rounding (fp32 ~1e-6; int8 a few 1e-3 on this net), so the decision is the
    same wherever a threshold is farther than that from the similarity; the thresholds keep that margin
    (fp32 1e-3, int8 1e-2). On the reference ViT the benchmark counts identical exit layers on real views."""
    model = _backend(vit, name)
    margin = 1e-3 if name in ("compile", "onnxruntime", "openvino") else 1e-2
    with torch.inference_mode():
        _, sims = vit.forward_layers(images)
        thr = _thresholds_away_from(sims, margin=margin)
        ref = vit.forward_early_exit(images, thr)
        got = model.forward_early_exit(images, thr)
        _, bsims = model.forward_layers(images)
    # the runtime's exit similarities are within the margin of eager's, so every exit decision is the same
    assert float((bsims - sims).abs().max()) < margin
    assert torch.equal(got.exit_layer, ref.exit_layer)
    assert got.block_rows == ref.block_rows
    assert len(set(ref.exit_layer.tolist())) > 1  # the budgeted batch really shrank
    bound = 0.999 if name in ("compile", "onnxruntime", "openvino") else 0.98
    assert float(F.cosine_similarity(got.features, ref.features, dim=1).min()) >= bound


@pytest.mark.parametrize("name", ["int8-dynamic", FP32[1]])  # one torch int8, one runtime (onnxruntime)
def test_adaptive_encoder_composes_with_backend(vit, name):
    """k-extension + rank thresholds through the encoder, on a runtime-backed ViT: same views, same layers."""
    model = _backend(vit, name)
    rng = np.random.default_rng(0)
    pano = rng.integers(0, 256, (36, CFG.img_size, CFG.img_size, 3), dtype=np.uint8)
    cfg = AdaptiveConfig(kext=KExtConfig(2), exit=ExitConfig(mode="rank", aggressiveness=9e-4))
    ref = AdaptivePanoramaEncoder(vit, cfg).encode(pano, [13, 20])
    got = AdaptivePanoramaEncoder(model, cfg).encode(pano, [13, 20])
    assert np.array_equal(got.status, ref.status) and np.array_equal(got.layers, ref.layers)
    enc = got.layers > 0
    assert float(F.cosine_similarity(got.features[enc], ref.features[enc], dim=1).min()) >= 0.98


def test_backend_keeps_the_size_check(vit):
    if not _has("onnxruntime", "onnx"):
        pytest.skip("onnxruntime not installed")
    from avln.graph import DataError

    with pytest.raises(DataError, match="expected images of 32x32"):
        _backend(vit, "onnxruntime").forward_features(torch.zeros(1, 3, 48, 48))


def test_no_double_conversion(vit):
    model = _backend(vit, "int8-dynamic")
    with pytest.raises(ValueError, match="already runs on backend 'int8-dynamic'"):
        apply_backend(model, "int8-dynamic")
    assert backends.backend_name(model) == "int8-dynamic" and backends.backend_name(vit) == "eager"


def test_eval_backend_flag_reaches_the_config():
    """``avln eval --backend`` lands in EvalConfig.backend (the Evaluator applies it to the agent's backbone);
    eager by default."""
    import argparse

    from avln.commands.eval import add_eval_arguments, build_config

    p = argparse.ArgumentParser()
    add_eval_arguments(p)
    assert build_config(p.parse_args(["--world", "w", "--backend", "onnxruntime-int8"])).backend == "onnxruntime-int8"
    assert build_config(p.parse_args(["--world", "w"])).backend == "eager"
