"""Where the encoder, the feature bank and the agents run: ``--device cpu|cuda|cuda:N|auto``.

One parser and one resolver for every command that encodes (``avln eval``, ``calibrate``, ``robustness``,
``bench encoder``, ``features export``), so that they all mean the same by a device and refuse the same
bad requests the same way (a :class:`~avln.graph.DataError`, exit status 2):

* ``cpu`` (the default): what every published number ran on;
* ``cuda``: the current CUDA device, or under ``torchrun`` / ``--procs`` rank ``LOCAL_RANK``'s own GPU
  (local rank modulo the GPUs this process sees), so each rank of a node runs on its own card;
* ``cuda:N``: that GPU, for every rank;
* ``auto``: ``cuda`` when ``torch.cuda.is_available()``, else ``cpu``.

The models live on the device; what the rest of the harness reads (features, exit layers, cache probes,
bank entries) comes back to the CPU, so accounting, records and reports are the same code on either. MACs
are analytic (:mod:`avln.compute`), so they never depend on the device.

Configs record the *resolved kind* (:func:`canonical`: ``cpu``, ``cuda`` or ``cuda:N``, the same on every
rank); the report's ``device`` entry (:func:`device_info`) names the card rank 0 ran on.
"""

from __future__ import annotations

import argparse
import os
from typing import TYPE_CHECKING, Any

import torch

from .errors import DataError

if TYPE_CHECKING:
    from .distributed import Group

__all__ = ["DEFAULT_DEVICE", "DEVICE_CHOICES", "add_device_argument", "parse_device", "canonical", "resolve_device",
           "module_device", "check_backend", "device_info", "to_cpu", "local_rank"]


#: what ``--device`` accepts (``cuda:N`` for any N); resolved by :func:`avln.device.resolve_device`
DEVICE_CHOICES = ("cpu", "cuda", "cuda:N", "auto")
DEFAULT_DEVICE = "cpu"


def parse_device(text: str) -> str:
    """argparse type of ``--device``: the spec, lower-cased, if it is one of :data:`DEVICE_CHOICES`."""
    spec = str(text).strip().lower()
    head, sep, index = spec.partition(":")
    if not (spec in ("cpu", "cuda", "auto") or (head == "cuda" and sep and index.isdigit())):
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(DEVICE_CHOICES)}, got {text!r}")
    return spec


def add_device_argument(p: argparse.ArgumentParser) -> None:
    """``--device``, the same for every command that runs the encoder: eval, calibrate and robustness
    (through :func:`avln.cli_common.add_agent_choice`), bench encoder, features export."""
    p.add_argument("--device", type=parse_device, default=DEFAULT_DEVICE, metavar="{cpu,cuda,cuda:N,auto}",
                   help="where the encoder, feature bank and agent run (default cpu; auto: cuda if available; under "
                        "torchrun / --procs, cuda is each rank's LOCAL_RANK GPU); results come back to the CPU and "
                        "MACs do not depend on it")


def _no_cuda(spec: str) -> DataError:
    built = f"torch {torch.__version__} " + (f"built with CUDA {torch.version.cuda}" if torch.version.cuda
                                               else "built without CUDA (a CPU-only wheel)")
    return DataError(f"--device {spec}: CUDA is not available here (torch.cuda.is_available() is False; {built}); "
                     "use --device cpu, or --device auto to take a GPU only where there is one")


def canonical(spec: str | None) -> str:
    """``auto`` resolved to ``cuda`` or ``cpu``; ``cuda`` / ``cuda:N`` checked against the GPUs present
    (DataError when CUDA is missing or N is out of range). What configs and resume headers record."""
    try:
        spec = parse_device(spec or DEFAULT_DEVICE)
    except argparse.ArgumentTypeError as exc:  # a config built in code, not through the parser
        raise DataError(f"device: {exc}") from None
    if spec == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if spec == "cpu":
        return spec
    if not torch.cuda.is_available():
        raise _no_cuda(spec)
    if ":" in spec:
        index, count = int(spec.split(":")[1]), torch.cuda.device_count()
        if index >= count:
            raise DataError(f"--device {spec}: this process sees {count} GPU(s) (cuda:0..cuda:{count - 1}; "
                            "CUDA_VISIBLE_DEVICES narrows them)")
    return spec


def local_rank(group: "Group | None" = None) -> int | None:
    """This process's rank on its node: torchrun's ``LOCAL_RANK``, else the rank of a ``--procs`` group
    (all on one machine), None when the process runs alone."""
    env = os.environ.get("LOCAL_RANK")
    if env not in (None, ""):
        return int(env)
    return None if group is None else group.rank


def resolve_device(spec: str | None, group: "Group | None" = None) -> torch.device:
    """The ``torch.device`` this process runs on for ``spec`` (see the module doc)."""
    kind = canonical(spec)
    if kind == "cpu":
        return torch.device("cpu")
    if ":" in kind:
        return torch.device(kind)
    rank = local_rank(group)
    index = torch.cuda.current_device() if rank is None else rank % torch.cuda.device_count()
    return torch.device("cuda", index)


def module_device(module: Any) -> torch.device:
    """Where a model's parameters (else buffers) are; CPU for anything without tensors (a runtime backend)."""
    for get in ("parameters", "buffers"):
        try:
            return next(iter(getattr(module, get)())).device
        except (AttributeError, StopIteration, TypeError):
            continue
    return torch.device("cpu")


def check_backend(backend: str, device: torch.device) -> None:
    """The runtime backends (:mod:`avln.backends`: int8-dynamic, compile, ONNX Runtime, OpenVINO) are CPU
    runtimes here: refused on a GPU rather than silently run on the CPU beside it."""
    if backend != "eager" and device.type != "cpu":
        raise DataError(f"--backend {backend} is a CPU runtime (avln.backends converts the blocks for CPU execution "
                        f"only); on --device {device} run the eager PyTorch blocks (--backend eager), or use "
                        "--device cpu")


def device_info(device: torch.device) -> dict[str, Any]:
    """What a report records about where it ran: the device and, on a GPU, its name and CUDA version."""
    if device.type != "cuda":
        return {"device": str(device)}
    index = device.index if device.index is not None else torch.cuda.current_device()
    return {"device": f"cuda:{index}", "name": torch.cuda.get_device_name(index), "cuda": torch.version.cuda}


def to_cpu(x: torch.Tensor) -> torch.Tensor:
    """A result tensor on the CPU (a no-op there: no copy, the same tensor)."""
    return x if x.device.type == "cpu" else x.cpu()
