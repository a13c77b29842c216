"""What the reference agent reads of a dialog (CVDN's NDH): the target and the most recent turns that fit.

An instruction is cut at ``max_instr_len`` tokens from its end; a dialog history grows with every question,
and its newest answer (the oracle describing the next steps) is what matters most, so a long history
loses its *oldest* turns, whole, instead. When everything fits, the ids are exactly those of the dataset's
instruction text (:func:`avln.datasets.dialog_text`: the target, then every turn as ``role: message``).
Training (:class:`.trainer.Trainer`) and inference (:class:`.adapter.ReferenceAgent`) both read through
:func:`item_ids` / :func:`start_ids`, so they agree.
"""

from __future__ import annotations

from typing import Sequence

from ..text import CLS_ID, SEP_ID, Tokenizer


def _words(tokenizer: Tokenizer, text: str) -> list[int]:
    return tokenizer.encode(text, max_len=1 << 30)[1:-1]


def dialog_ids(tokenizer: Tokenizer, target: str | None, dialog: Sequence[tuple[str, str]], max_len: int) -> list[int]:
    """[CLS] target words, the newest turns that fit (oldest of them first) [SEP]; a newest turn longer than
    the room left is cut at its end."""
    from ..datasets import dialog_text

    head = _words(tokenizer, dialog_text(target or "", []))
    budget = max(0, max_len - 2 - len(head))
    kept: list[int] = []
    for role, message in reversed(list(dialog)):
        ids = _words(tokenizer, f"{role}: {str(message).strip()}")
        if len(ids) > budget:
            if not kept:
                kept = ids[:budget]
            break
        kept = ids + kept
        budget -= len(ids)
    return [CLS_ID, *head[: max_len - 2], *kept, SEP_ID]


def item_ids(tokenizer: Tokenizer, item, max_len: int) -> list[int]:
    """Ids of a dataset item: its dialog (``extra["dialog"]``) if it has one, else its instruction."""
    extra = getattr(item, "extra", None) or {}
    if extra.get("dialog") is not None:
        return dialog_ids(tokenizer, extra.get("target"), extra["dialog"], max_len)
    return tokenizer.encode(item.instruction, max_len)


def start_ids(tokenizer: Tokenizer, start, max_len: int) -> list[int]:
    """Ids of an :class:`avln.interfaces.EpisodeStart`: its dialog if it has one, else its text."""
    if start.dialog is not None:
        return dialog_ids(tokenizer, start.target if isinstance(start.target, str) else None, start.dialog, max_len)
    return tokenizer.encode(start.text, max_len)
