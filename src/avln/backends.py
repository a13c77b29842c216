"""Run a ViT's blocks on another CPU runtime, block by block, so that budgeted-batch exits still work.

The exit loop (:meth:`avln.models.vit.EarlyExitMixin.forward_early_exit`) calls each block on the views
still active, so its batch size changes from block to block and from panorama to panorama. A runtime
that compiles the whole network at one batch size would lose that; here every block (and the patch
embedding) is converted on its own with a *dynamic batch dimension* and wrapped in a small
``nn.Module`` with the block's call signature, ``(N, T, D) -> (N, T, D)``. :func:`apply_backend` returns a
copy of the ViT whose ``blocks`` (and ``patch_embed``) are those wrappers: the exit loop, k-extension,
the LSH cache and the ``vit1`` probe run unchanged on top (the loop is the ViT's own code), and the
original model is left alone (the harness runs the bank and other methods on it).

Backends (:data:`BACKENDS`; ``eager`` is the default and returns the model itself):

* ``int8-dynamic``: ``torch.ao.quantization.quantize_dynamic`` of every ``nn.Linear`` (qint8 weights,
  activations quantized per call).
* ``compile``: ``torch.compile`` (inductor) of each block with a dynamic batch dimension; needs a C
  compiler.
* ``onnxruntime`` / ``onnxruntime-int8``: each block exported to ONNX (TorchScript exporter, batch axis
  dynamic), run by an ONNX Runtime CPU session; ``-int8`` quantizes its MatMuls dynamically
  (``onnxruntime.quantization.quantize_dynamic``).
* ``openvino``: each block converted by ``openvino.convert_model`` with shape ``[-1, T, D]``, compiled for
  the CPU plugin at f32 inference precision (so it never silently runs bf16 where the CPU has AMX).
* ``openvino-int8``: the same, quantized post-training by NNCF (``nncf.quantize``, int8 weights and
  activations) on each block's real inputs from calibration images.

Which one is fastest depends on the CPU (AVX2 / AVX-512 / AMX; :func:`cpu_features` reports it) and the
batch shapes; ``benchmarks/backends.py`` measures them side by side. On an AVX2 EPYC (no VNNI/AMX, one
thread) only int8 was faster than eager fp32: ``onnxruntime-int8`` 1.41-1.48x on the shipped ViT-Tiny/112
(feature cosine 0.9999 mean, 0.998 worst view) and 1.80x on a ViT-B/16 (0.9990 worst); the fp32 runtimes
match eager's features to 1e-6 and its speed (benchmarks/README.md, "CPU backends"). So ``eager`` stays
the default. Each runtime uses
``torch.get_num_threads()`` threads (at the time of :func:`apply_backend`), so ``--threads 1`` means one
thread everywhere. Token merging (ToMe) needs the eager blocks (it rewrites the block's computation) and
does not compose with a runtime backend.
"""

from __future__ import annotations

import copy
import io
import os
import tempfile
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor, nn

from .registry import Registry

#: names accepted by :func:`apply_backend` (and ``avln eval --backend``)
BACKENDS = Registry.of_names("backend", ("eager", "int8-dynamic", "compile", "onnxruntime", "onnxruntime-int8",
                                          "openvino", "openvino-int8"))
DEFAULT_BACKEND = "eager"

#: the pip packages each optional backend needs, and the avln extra that installs them (none pulls torch)
PIP_PACKAGE = {"onnxruntime": "onnxruntime onnx", "onnxruntime-int8": "onnxruntime onnx",
               "openvino": "openvino", "openvino-int8": "openvino nncf"}
EXTRA = {"onnxruntime": "backends", "onnxruntime-int8": "backends", "openvino": "openvino", "openvino-int8": "openvino"}


class BackendUnavailable(RuntimeError):
    """A backend's runtime is not installed (or cannot run here); the message says what to install."""


# ------------------------------------------------------------------ what the CPU can do

_FLAGS = {"avx2": "avx2", "fma": "fma", "avx512f": "avx512f", "avx512_vnni": "avx512_vnni", "avx_vnni": "avx_vnni",
          "avx512_bf16": "avx512_bf16", "amx_tile": "amx_tile", "amx_bf16": "amx_bf16", "amx_int8": "amx_int8",
          "avx512_fp16": "avx512_fp16"}


def cpu_features(cpuinfo: str | None = None) -> dict[str, Any]:
    """What this CPU offers the encoder: ISA flags from ``/proc/cpuinfo``, torch's dispatch level, and whether
    bf16 has hardware support (AMX-BF16 or AVX512-BF16). Without it, bf16 autocast is emulated and runs
    several times *slower* than fp32 (measured 6x on an AVX2 EPYC); without VNNI/AMX int8 GEMMs fall back
    to AVX2 (still measured 1.4-1.5x faster than fp32 here for ONNX Runtime). This only reports: nothing
    here picks bf16 or a backend by default (the default stays ``eager``). ``cpuinfo``: the file's text (tests)."""
    text = cpuinfo
    if text is None:
        try:
            text = Path("/proc/cpuinfo").read_text()
        except OSError:  # not Linux
            text = ""
    flags: set[str] = set()
    model = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key == "flags" and not flags:
            flags = set(value.split())
        elif key == "model name" and not model:
            model = value.strip()
    out: dict[str, Any] = {"model": model or None}
    out.update({name: flag in flags for name, flag in _FLAGS.items()})
    out["bf16_hardware"] = bool(out["amx_bf16"] or out["avx512_bf16"])
    out["int8_dot_product"] = bool(out["avx512_vnni"] or out["avx_vnni"] or out["amx_int8"])
    try:
        out["torch_cpu_capability"] = torch.backends.cpu.get_cpu_capability()
    except (AttributeError, RuntimeError):
        out["torch_cpu_capability"] = None
    out["threads"] = torch.get_num_threads()
    return out


def available_backends() -> dict[str, str | None]:
    """Each backend name -> None if it can run here, else why not (what to install)."""
    out: dict[str, str | None] = {}
    for name in BACKENDS:
        try:
            _require(name)
            out[name] = None
        except BackendUnavailable as exc:
            out[name] = str(exc)
    return out


def _require(name: str) -> None:
    """BackendUnavailable naming the pip package unless ``name``'s runtime imports."""
    import importlib.util
    import shutil

    if name == "compile":
        if not any(shutil.which(c) for c in (os.environ.get("CXX", "g++"), "g++", "c++", "clang++")):
            raise BackendUnavailable("backend 'compile' (torch.compile, inductor) needs a C++ compiler on PATH "
                                     "(e.g. `apt-get install g++`)")
        return
    mods = {"onnxruntime": ("onnxruntime", "onnx"), "onnxruntime-int8": ("onnxruntime", "onnx"),
            "openvino": ("openvino",), "openvino-int8": ("openvino", "nncf")}.get(name, ())
    missing = [m for m in mods if importlib.util.find_spec(m) is None]
    if missing:
        raise BackendUnavailable(f"backend {name!r} needs {', '.join(missing)}: `pip install {PIP_PACKAGE[name]}` "
                                 f"(or `pip install avln[{EXTRA[name]}]`); it does not need another torch")


# ------------------------------------------------------------------ the block wrapper


class RuntimeModule(nn.Module):
    """A block (or patch embedding) run by another runtime: float32 (N, ...) in, float32 (N, ...) out.

    ``run`` maps a C-contiguous float32 numpy array to one; the batch dimension may be anything >= 1.
    Holds no parameters of its own: the weights live inside the runtime's compiled model."""

    def __init__(self, run: Callable[[np.ndarray], np.ndarray], what: str, backend: str):
        super().__init__()
        self._run = run
        self.what = what
        self.backend = backend

    def forward(self, x: Tensor) -> Tensor:
        if x.shape[0] == 0:
            return x.new_zeros(x.shape)  # every block of ours maps (0, T, D) to (0, T, D)
        arr = np.ascontiguousarray(x.detach().to(torch.float32).cpu().numpy())
        return torch.from_numpy(np.asarray(self._run(arr)))

    def extra_repr(self) -> str:
        return f"{self.what} on {self.backend}"


class _CheckedPatchEmbed(nn.Module):
    """The patch embedding on a runtime, keeping :class:`avln.models.vit.PatchEmbed`'s size check (a world
    whose views do not fit the model must fail with DataError, not with a runtime shape error)."""

    def __init__(self, inner: nn.Module, img_size: int):
        super().__init__()
        self.inner = inner
        self.img_size = img_size

    def forward(self, x: Tensor) -> Tensor:
        if x.shape[-2:] != (self.img_size, self.img_size):
            from .errors import DataError

            raise DataError(f"expected images of {self.img_size}x{self.img_size}, got {tuple(x.shape[-2:])}")
        return self.inner(x)


def _block_example(vit: nn.Module, batch: int = 2) -> Tensor:
    cfg = vit.cfg
    return torch.randn(batch, cfg.num_tokens, cfg.embed_dim)


def _image_example(vit: nn.Module, batch: int = 2) -> Tensor:
    cfg = vit.cfg
    return torch.randn(batch, cfg.in_chans, cfg.img_size, cfg.img_size)


def _check_vit(vit: nn.Module) -> None:
    from .models.vit import VisionTransformer

    if not isinstance(vit, VisionTransformer):
        raise ValueError(f"backends convert avln's VisionTransformer block by block; got {type(vit).__name__} "
                         "(a timm model: load its weights with avln.models.vit.load_timm_state_dict)")
    if getattr(vit, "backend", DEFAULT_BACKEND) != DEFAULT_BACKEND:
        raise ValueError(f"this ViT already runs on backend {vit.backend!r}; apply a backend to the eager model")


def _with_modules(vit: nn.Module, blocks: list[nn.Module], patch_embed: nn.Module | None, name: str) -> nn.Module:
    """A shallow copy of ``vit`` (same parameters, same config and exit loop) with other blocks."""
    out = copy.copy(vit)
    out._modules = dict(vit._modules)  # copy.copy shares the dict: without this the original would change too
    out.blocks = nn.ModuleList(blocks)
    if patch_embed is not None:
        out.patch_embed = patch_embed
    out.backend = name
    return out.eval()


# ------------------------------------------------------------------ the runtimes


def _threads(threads: int | None) -> int:
    return int(threads or torch.get_num_threads())


def _onnx_bytes(module: nn.Module, example: Tensor) -> bytes:
    """ONNX (opset 17) of ``module`` with a dynamic batch axis, through the TorchScript exporter (torch's
    dynamo exporter needs onnxscript, which nothing else here needs)."""
    buf = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, (example,), buf, input_names=["x"], output_names=["y"], opset_version=17,
                          dynamic_axes={"x": {0: "batch"}, "y": {0: "batch"}}, dynamo=False)
    return buf.getvalue()


def _ort_runner(model: bytes, threads: int, int8: bool) -> Callable[[np.ndarray], np.ndarray]:
    import onnxruntime as ort

    if int8:
        from onnxruntime.quantization import QuantType, quantize_dynamic

        with tempfile.TemporaryDirectory() as tmp:
            src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
            src.write_bytes(model)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul"])
            model = dst.read_bytes()
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    sess = ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])
    return lambda x: sess.run(None, {"x": x})[0]


def _ov_runner(module: nn.Module, example: Tensor, threads: int,
               calibration: list[np.ndarray] | None = None) -> Callable[[np.ndarray], np.ndarray]:
    import openvino as ov

    shape = [-1, *example.shape[1:]]
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        model = ov.convert_model(module, example_input=example, input=[ov.PartialShape(shape)])
    if calibration is not None:
        import nncf

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = nncf.quantize(model, nncf.Dataset(calibration), model_type=nncf.ModelType.TRANSFORMER,
                                  subset_size=len(calibration))
    core = ov.Core()
    compiled = core.compile_model(model, "CPU", {"INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1,
                                                  "PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": "f32"})
    request = compiled.create_infer_request()
    out = compiled.outputs[0]

    def run(x: np.ndarray) -> np.ndarray:
        # copy: the request reuses its output buffer on the next call
        return np.array(request.infer({0: x}, share_inputs=True)[out], copy=True)

    return run


def _calibration_inputs(vit: nn.Module, images: Tensor | None, views: int = 32) -> list[list[np.ndarray]]:
    """Each block's real inputs (one array of a few views per calibration sample) for post-training
    quantization; ``images``: preprocessed views (N, 3, H, W) (default: smooth random images, which give
    activation ranges close enough for a smoke test but not for a measured result)."""
    if images is None:
        g = torch.Generator().manual_seed(0)
        cfg = vit.cfg
        low = torch.rand(views, cfg.in_chans, cfg.img_size // 16, cfg.img_size // 16, generator=g)
        images = (torch.nn.functional.interpolate(low, size=(cfg.img_size, cfg.img_size)) - 0.45) / 0.225
    per_block: list[list[np.ndarray]] = [[] for _ in vit.blocks]
    with torch.no_grad():
        for chunk in images.split(4):
            h = vit.embed(chunk.float())
            for i, blk in enumerate(vit.blocks):
                per_block[i].append(h.numpy().copy())
                h = blk(h)
    return per_block


def apply_backend(vit: nn.Module, name: str = DEFAULT_BACKEND, threads: int | None = None,
                  calibration: Tensor | None = None) -> nn.Module:
    """``vit`` with its blocks (and patch embedding) on backend ``name``, same interface: ``forward_features``,
    ``forward_early_exit`` (budgeted batches: each block takes any batch size), ``first_layer_states``,
    ``embed_dim``/``depth``/``cfg``. ``eager`` returns ``vit`` itself (a no-op, bit for bit); every other
    backend returns a converted copy and leaves ``vit`` alone. ``threads``: the runtime's threads (default
    ``torch.get_num_threads()``). ``calibration``: preprocessed images (N, 3, H, W) for ``openvino-int8``.

    DataError (a ValueError) for an unknown name, ValueError for a model that is not avln's ViT; :class:`BackendUnavailable` (naming
    the pip package) when the runtime is not installed."""
    BACKENDS.check(name)
    if name == DEFAULT_BACKEND:
        return vit
    _check_vit(vit)
    _require(name)
    vit = vit.eval()
    n = _threads(threads)
    if name == "int8-dynamic":
        qblocks = [torch.ao.quantization.quantize_dynamic(copy.deepcopy(b), {nn.Linear}, dtype=torch.qint8)
                   for b in vit.blocks]
        return _with_modules(vit, qblocks, None, name)
    if name == "compile":
        # dynamic=True: one graph for every batch size the exit loop hands a block (else it recompiles per
        # size); blocks share code, and dynamo treats their parameters as inputs, so one compile serves all
        cblocks = [torch.compile(b, dynamic=True, fullgraph=True) for b in vit.blocks]
        return _with_modules(vit, cblocks, None, name)
    ex_tokens, ex_image = _block_example(vit), _image_example(vit)
    runners: list[Callable[[np.ndarray], np.ndarray]]
    if name.startswith("onnxruntime"):
        int8 = name.endswith("int8")
        runners = [_ort_runner(_onnx_bytes(b, ex_tokens), n, int8) for b in vit.blocks]
        embed_run = _ort_runner(_onnx_bytes(_PatchTokens(vit), ex_image), n, False)
    else:
        calib = _calibration_inputs(vit, calibration) if name == "openvino-int8" else None
        runners = [_ov_runner(b, ex_tokens, n, None if calib is None else calib[i]) for i, b in enumerate(vit.blocks)]
        embed_run = _ov_runner(_PatchTokens(vit), ex_image, n)
    blocks = [RuntimeModule(r, f"block {i + 1}", name) for i, r in enumerate(runners)]
    embed = _CheckedPatchEmbed(RuntimeModule(embed_run, "patch embedding", name), vit.cfg.img_size)
    return _with_modules(vit, blocks, embed, name)


class _PatchTokens(nn.Module):
    """The patch embedding without its size check (what gets exported): images -> (N, P, D) tokens."""

    def __init__(self, vit: nn.Module):
        super().__init__()
        self.proj = vit.patch_embed.proj

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


def backend_name(vit: nn.Module) -> str:
    """The backend a (possibly converted) ViT runs on."""
    return getattr(vit, "backend", DEFAULT_BACKEND)
