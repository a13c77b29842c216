"""Growing a trained reference agent for longer episodes and new words, without changing what it does.

The agent embeds history step t with ``hist_pos`` row ``min(t, max_history)``: trained with
``max_history`` 16 (R2R's 15 steps), every step past 16 of a 30-step task (R2R-Back, CVDN) shares row 16.
:func:`extend_history` adds rows 17..N as copies of row 16, so the grown agent computes *exactly* what the
clamped one did at every length (bit-identical logits, tested) and a fine-tune can then learn the new rows
(a checkpoint filter, as DUET/HAMT extend position tables when loading; a sinusoidal fallback would change
the agent before any training). :func:`extend_vocabulary` appends words a new task uses (dialog words) as
new embedding rows initialised to the UNK row, which is what those words read as before: old ids keep
their rows, so instructions made only of old words encode as before. It grows any policy built as
``Policy(cfg, tokenizer)`` with a ``cfg.vocab_size`` and a ``word_embed`` table (the DUET-like one too,
whose step table grows through :func:`extend_position_rows`: :func:`avln.duet.finetune.extend_steps`).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Iterable, TypeVar

import torch

from ..text import UNK_ID, Tokenizer, split_words
from .model import NavAgent

P = TypeVar("P", bound=torch.nn.Module)


def extend_history(agent: NavAgent, max_history: int) -> NavAgent:
    """A copy of ``agent`` with ``max_history`` history positions (rows past the old last row copy it)."""
    old = agent.cfg.max_history
    if max_history < old:
        raise ValueError(f"max_history {max_history} < the agent's {old}: shrinking would change its outputs")
    state = {k: v.clone() for k, v in agent.state_dict().items()}
    state["hist_pos.weight"] = extend_position_rows(state["hist_pos.weight"], max_history + 1)
    grown = NavAgent(replace(agent.cfg, max_history=max_history), agent.tokenizer)
    grown.load_state_dict(state)
    return grown.train(agent.training)


def extend_position_rows(weight: torch.Tensor, rows: int) -> torch.Tensor:
    """``weight`` (R, H) grown to (rows, H) by repeating its last row (the row the clamp used)."""
    if rows < weight.shape[0]:
        raise ValueError(f"cannot shrink a position table of {weight.shape[0]} rows to {rows}")
    extra = weight[-1:].expand(rows - weight.shape[0], -1)
    return torch.cat([weight, extra], dim=0)


def extend_vocabulary(agent: P, texts: Iterable[str], min_count: int = 2) -> tuple[P, int]:
    """A copy of ``agent`` (the reference or the DUET-like policy) whose vocabulary also holds the words of
    ``texts`` seen ``min_count`` times (new rows = the UNK row); returns it and the number of words added."""
    from collections import Counter

    counts = Counter(w for t in texts for w in split_words(t))
    known = set(agent.tokenizer.words)
    new = sorted((w for w, c in counts.items() if c >= min_count and w not in known), key=lambda w: (-counts[w], w))
    if not new:
        return agent, 0
    tok = Tokenizer(list(agent.tokenizer.words) + new)
    state = {k: v.clone() for k, v in agent.state_dict().items()}
    emb = state["word_embed.weight"]
    state["word_embed.weight"] = torch.cat([emb, emb[UNK_ID:UNK_ID + 1].expand(len(new), -1)], dim=0)
    grown = type(agent)(replace(agent.cfg, vocab_size=len(tok)), tok)
    grown.load_state_dict(state)
    return grown.train(agent.training), len(new)
