"""Argument pieces every avln command shares: the default world, list and key=value parsers.

Kept apart from ``avln.commands`` so that ``avln.agent``, ``avln.continuous`` and the benchmarks can
use them without importing the command modules.
"""

from __future__ import annotations

import argparse

# the --device pieces live with the device code; re-exported for the commands that import them from here
from .device import DEFAULT_DEVICE, DEVICE_CHOICES, add_device_argument, parse_device  # noqa: F401

#: where ``avln world build`` / ``avln demo`` put the embedded world, and where every command looks
DEFAULT_WORLD = "worlds/default"


def add_world_argument(p: argparse.ArgumentParser, help: str = "embedded world directory (avln world build)") -> None:
    p.add_argument("--world", default=DEFAULT_WORLD, help=help)


def floats(text: str) -> tuple[float, ...]:
    """``0.7,0.8`` -> (0.7, 0.8)."""
    return tuple(float(v) for v in text.split(",") if v.strip())


def ints(text: str) -> tuple[int, ...]:
    """``1,3`` or ranges ``1..6`` (inclusive) -> a tuple of ints."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if ".." in part:
            lo, hi = part.split("..")
            out += list(range(int(lo), int(hi) + 1))
        elif part:
            out.append(int(part))
    return tuple(out)


def strs(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(",") if v.strip())


def key_value(text: str) -> tuple[str, str]:
    """``key=value`` (for repeatable ``--*-option`` flags)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected key=value, got {text!r}")
    return key.strip(), value.strip()


def add_trust_argument(p: argparse.ArgumentParser) -> None:
    """``--trust-checkpoint``: the one opt-in to a full unpickle of a ``.pt`` file the user names (see
    :mod:`avln.weights_io`); without it a pickle that names Python objects beyond tensors is refused."""
    p.add_argument("--trust-checkpoint", action="store_true",
                   help="load a .pt file that holds Python objects beyond tensors (e.g. HAMT's training args) with a "
                        "full unpickle, which can run code from the file: only for files whose source you trust "
                        "(or convert it once: avln features convert-weights IN.pt --out OUT.safetensors)")


def add_agent_choice(p: argparse.ArgumentParser) -> None:
    """``--agent`` / ``--agent-option``: which agent runs (every command that runs one: eval, calibrate,
    robustness), and ``--device``: where it and the encoder run."""
    p.add_argument("--agent", default="reference",
                   help="agent: 'reference' (the shipped one), 'duet', or package.module:factory, a callable taking an "
                        "avln.interfaces.AgentContext and returning an AgentBundle (agent + backbone or features)")
    p.add_argument("--agent-option", action="append", type=key_value, default=[], metavar="KEY=VALUE",
                   help="passed to the agent factory as ctx.options (repeatable)")
    add_device_argument(p)


def add_agent_arguments(p: argparse.ArgumentParser) -> None:
    """:func:`add_agent_choice` plus ``--source`` / ``--source-option`` / ``--features`` / ``--features-columns``:
    which agent runs and what feeds it, the same for ``avln eval`` and ``avln calibrate``."""
    from .sources import SOURCES

    add_agent_choice(p)
    p.add_argument("--source", default="world", choices=list(SOURCES),
                   help="where panoramas come from (see avln.sources.open_source); none: no pixels, for "
                        "--features runs on real R2R data without images")
    p.add_argument("--source-option", action="append", type=key_value, default=[], metavar="KEY=VALUE",
                   help="e.g. mp3d_dir=DIR for mattersim, scenes_dir=DIR for habitat, size=224 (repeatable)")
    p.add_argument("--features", default=None, metavar="FILE.hdf5",
                   help="feed the agent from a HAMT/DUET-layout feature file (<scan>_<viewpoint> -> (36, D)) instead of "
                        "its backbone: base and kext only (see avln features export and docs/INTEROP.md)")
    p.add_argument("--features-columns", type=int, default=None, metavar="N",
                   help="--features: keep the first N columns (HAMT files saved with image logits)")
    p.add_argument("--cost-model", default=None, choices=["vit-b16", "vit-tiny"],
                   help="--features: price each kept view as one full pass of this backbone (vit-b16: ViT-B/16 at 224 "
                        "px, HAMT's and DUET's features; vit-tiny: the reference ViT-Tiny/16 at 112 px) when the file "
                        "does not record its backbone (avln features export files do)")


def resolve_agent(args: argparse.Namespace, methods) -> tuple[str, dict[str, str]]:
    """(agent spec, agent options) of :func:`add_agent_arguments`' flags: with ``--features``, the named agent
    wrapped to read the file (``avln.features_io.features_factory``; ``methods`` it cannot give are refused)."""
    agent, options = args.agent, dict(args.agent_option)
    if getattr(args, "cost_model", None) and not getattr(args, "features", None):
        from .errors import DataError

        raise DataError("--cost-model prices the views of a --features file; without one the backbone is priced itself")
    if getattr(args, "features", None):
        from .features_io import imported_agent

        agent, options = imported_agent(agent, options, args.features, args.features_columns, list(methods),
                                        getattr(args, "cost_model", None))
    return agent, options
