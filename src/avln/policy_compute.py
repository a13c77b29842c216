"""MACs of an agent's own policy (everything it runs but the visual backbone), in the encoder's ``paper``
convention (:mod:`avln.compute`): thop's module-hook rules, so the two add up.

Counted per module call from the tensor shapes (weights' values and timing play no part), with thop's
rules: ``nn.Linear`` in x out per row (no bias), convolutions output elements x in-channels / groups x
kernel (no bias), affine ``LayerNorm`` / ``BatchNorm`` 2 per element (1 without affine), embeddings and
activations 0; ``nn.TransformerEncoderLayer`` and ``nn.MultiheadAttention`` by their projections and
feed-forward (whichever kernel PyTorch picks for them). Attention's two matrix products (q k^T, attn v)
are functional calls thop does not see: not in the count, as for the encoder; ``attention=True`` counts them
separately (every ``scaled_dot_product_attention`` call and the transformer layers' own), which is the
``full`` convention's extra.

Relation with ``torch.utils.flop_counter.FlopCounterMode`` on the same calls (tests/test_policy_compute.py):
its FLOPs = 2 x (``linear`` + ``attention``) exactly; norms are not in it.

Counting per call (rather than a closed form per agent) follows each policy's real shapes: the reference
agent's history grows by one token a step, DUET's map by the nodes it has seen, the language is encoded
once per episode; a closed form per architecture would drift from the code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import torch
from torch import Tensor, nn
from torch.overrides import TorchFunctionMode


@dataclass
class MACs:
    """MACs by kind: ``linear`` (linear and conv layers), ``norm`` (LayerNorm / BatchNorm), ``attention``
    (the two attention products; only counted with ``attention=True``)."""

    linear: int = 0
    norm: int = 0
    attention: int = 0

    @property
    def paper(self) -> int:
        """thop's count: linear + norm (the encoder's ``paper`` GMACs convention)."""
        return self.linear + self.norm

    @property
    def full(self) -> int:
        return self.paper + self.attention


def _rows(x: Tensor, last: int) -> int:
    return x.numel() // max(last, 1)


def _tel_macs(layer: nn.TransformerEncoderLayer, x: Tensor) -> MACs:
    """One ``nn.TransformerEncoderLayer`` call on ``x``: q/k/v/out projections, the feed-forward, 2 norms."""
    d = layer.self_attn.embed_dim
    tokens = _rows(x, d)
    ff = layer.linear1.out_features
    norms = sum((2 if n.elementwise_affine else 1) * tokens * d for n in (layer.norm1, layer.norm2))
    batch = x.shape[0] if layer.self_attn.batch_first or x.dim() == 2 else x.shape[1]
    length = tokens // max(batch, 1)
    return MACs(linear=tokens * (4 * d * d + 2 * d * ff), norm=norms, attention=2 * batch * length * length * d)


def _mha_macs(m: nn.MultiheadAttention, q: Tensor, k: Tensor) -> MACs:
    """A standalone ``nn.MultiheadAttention`` call: projections of queries and keys/values, output."""
    e = m.embed_dim
    nq, nk = _rows(q, q.shape[-1]), _rows(k, k.shape[-1])
    batch = q.shape[0] if m.batch_first or q.dim() == 2 else q.shape[1]
    lq, lk = nq // max(batch, 1), nk // max(batch, 1)
    return MACs(linear=nq * e * e + nk * (m.kdim + m.vdim) * e + nq * e * e, attention=2 * batch * lq * lk * e)


def module_macs(m: nn.Module, inputs: tuple, output) -> MACs | None:
    """MACs of one call of ``m`` by the rules above (None: a module counted through its children)."""
    x = inputs[0] if inputs and isinstance(inputs[0], Tensor) else None
    if isinstance(m, nn.TransformerEncoderLayer):
        return _tel_macs(m, x)
    if isinstance(m, nn.MultiheadAttention):
        return _mha_macs(m, inputs[0], inputs[1])
    if isinstance(m, nn.Linear):
        return MACs(linear=_rows(output, m.out_features) * m.in_features * m.out_features)
    if isinstance(m, nn.modules.conv._ConvNd):
        kernel = 1
        for s in m.kernel_size:
            kernel *= s
        return MACs(linear=output.numel() * (m.in_channels // m.groups) * kernel)
    if isinstance(m, nn.LayerNorm):
        return MACs(norm=(2 if m.elementwise_affine else 1) * x.numel())
    if isinstance(m, nn.modules.batchnorm._BatchNorm):
        return MACs(norm=(2 if m.affine else 1) * x.numel())
    return None


def _counted_modules(roots: Iterable[nn.Module], exclude: Iterable[nn.Module] = ()) -> list[nn.Module]:
    """Modules a hook goes on: every counted kind, but none inside a transformer layer or a multi-head
    attention (counted as a whole, since their fused kernels call no child module), nor inside ``exclude``."""
    out: list[nn.Module] = []
    seen: set[int] = {id(e) for e in exclude}

    def visit(m: nn.Module) -> None:
        if id(m) in seen:
            return
        seen.add(id(m))
        if isinstance(m, (nn.TransformerEncoderLayer, nn.MultiheadAttention, nn.Linear, nn.modules.conv._ConvNd,
                          nn.LayerNorm, nn.modules.batchnorm._BatchNorm)):
            out.append(m)
            if isinstance(m, (nn.TransformerEncoderLayer, nn.MultiheadAttention)):
                return
        for child in m.children():
            visit(child)

    for root in roots:
        visit(root)
    return out


class _SDPA(TorchFunctionMode):
    """Counts the two products of every ``scaled_dot_product_attention`` call: 2 x (queries x keys x dim)."""

    def __init__(self, counter: "PolicyCounter"):
        super().__init__()
        self.counter = counter

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if func is torch.nn.functional.scaled_dot_product_attention or getattr(func, "__name__", "") == \
                "scaled_dot_product_attention":
            q, k = args[0], args[1]
            if self.counter._inside == 0:  # a transformer layer's own attention is counted with the layer
                self.counter.total.attention += 2 * (q.numel() // q.shape[-1]) * k.shape[-2] * q.shape[-1]
        return func(*args, **(kwargs or {}))


class PolicyCounter:
    """Hooks on a policy's modules that add up their MACs (:class:`MACs`) while active.

    ``with PolicyCounter([policy]) as c: ...`` counts every call in the block; :meth:`take` returns the
    total so far and starts again (per episode). ``attention=True`` also counts attention's products (a
    torch function mode: slower, for tests and reference columns, not for evaluation runs)."""

    def __init__(self, roots: Iterable[nn.Module], attention: bool = False, exclude: Iterable[nn.Module] = ()):
        self.modules = _counted_modules(roots, exclude)
        self.attention = attention
        self.total = MACs()
        self._handles: list = []
        self._mode: _SDPA | None = None
        self._inside = 0

    def _hook(self, m: nn.Module, inputs: tuple, output) -> None:
        if isinstance(m, (nn.TransformerEncoderLayer, nn.MultiheadAttention)):
            self._inside -= 1
        got = module_macs(m, inputs, output)
        if got is None or self._inside > 0:
            return
        self.total.linear += got.linear
        self.total.norm += got.norm
        if self.attention and isinstance(m, (nn.TransformerEncoderLayer, nn.MultiheadAttention)):
            self.total.attention += got.attention

    def _pre(self, m: nn.Module, inputs: tuple) -> None:
        self._inside += 1

    def __enter__(self) -> "PolicyCounter":
        for m in self.modules:
            if isinstance(m, (nn.TransformerEncoderLayer, nn.MultiheadAttention)):
                self._handles.append(m.register_forward_pre_hook(self._pre))
            self._handles.append(m.register_forward_hook(self._hook))
        if self.attention:
            self._mode = _SDPA(self)
            self._mode.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self._mode is not None:
            self._mode.__exit__(*exc)
            self._mode = None
        for h in self._handles:
            h.remove()
        self._handles.clear()

    def take(self) -> MACs:
        """The MACs counted since the last take (or the start)."""
        out, self.total = self.total, MACs()
        return out


def policy_modules(agent, exclude: Iterable[nn.Module] = ()) -> list[nn.Module]:
    """The torch modules an agent runs (itself, or the modules among its attributes and theirs, two levels
    down: an adapter's ``model``, a wrapper's inner agent), less ``exclude`` (the visual backbone)."""
    skip = {id(m) for e in exclude if isinstance(e, nn.Module) for m in e.modules()}
    found: list[nn.Module] = []

    def visit(obj, depth: int) -> None:
        if isinstance(obj, nn.Module):
            if id(obj) not in skip and all(obj is not f for f in found):
                found.append(obj)
            return
        if depth == 0 or not hasattr(obj, "__dict__"):
            return
        for value in vars(obj).values():
            visit(value, depth - 1)

    visit(agent, 2)
    return found
