"""Which agent ``avln eval --agent NAME`` runs: a small registry plus ``package.module:factory``.

A factory is any callable ``factory(ctx: AgentContext) -> AgentBundle``. It receives where the data is
(``ctx.world_dir``), the ``--checkpoint`` path, the panorama source's image size ``(H, W)`` and the
``--agent-option key=value`` pairs; it returns the agent and *what feeds it*: either a backbone the
adaptive encoder runs (any width and depth; early exit needs ``forward_early_exit``) or a feature source
of precomputed features. The harness never assumes the reference ViT.
"""

from __future__ import annotations

import importlib
from typing import Callable

from .errors import DataError
from .interfaces import AgentBundle, AgentContext
from .registry import Registry

AgentFactory = Callable[[AgentContext], AgentBundle]

#: built-in agents by name (module:function, imported only when chosen)
REGISTRY: Registry[str] = Registry("agent", {
    "reference": "avln.agent.adapter:reference_factory",
    "duet": "avln.duet.agent:duet_factory",
}, hint="or package.module:factory")


def resolve_factory(spec: str) -> AgentFactory:
    """A registry name or ``package.module:factory`` -> the factory callable."""
    target = REGISTRY.get(spec, spec)
    if ":" not in target:
        raise REGISTRY.unknown(spec)
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and module_name.startswith(exc.name):
            raise DataError(f"agent {spec!r}: cannot import module {module_name!r} (is it on PYTHONPATH?)") from exc
        raise
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise DataError(f"agent {spec!r}: {module_name} has no callable {attr!r}")
    return factory


def load_agent(spec: str, ctx: AgentContext) -> AgentBundle:
    """Build the agent ``spec`` names; checks that the factory kept its contract."""
    bundle = resolve_factory(spec)(ctx)
    if not isinstance(bundle, AgentBundle):
        raise TypeError(f"agent factory {spec!r} returned {type(bundle).__name__}, not avln.interfaces.AgentBundle")
    bundle.meta = {**(bundle.meta or {}), "agent_spec": spec}
    return bundle
