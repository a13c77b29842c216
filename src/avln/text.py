"""Word-level tokenizer for navigation instructions.

R2R-style instructions use a small vocabulary (a few thousand words), so a lower-cased word/punctuation
split with a count threshold is enough; the vocabulary is built from the training instructions only and
travels inside the agent checkpoint, so inference never needs the training data.

It lives outside ``avln.agent`` because the continuous agent (``avln.continuous``) uses it too and must
not depend on the discrete agent package.
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass, field
from typing import Iterable

PAD, UNK, CLS, SEP = "[PAD]", "[UNK]", "[CLS]", "[SEP]"
SPECIALS = (PAD, UNK, CLS, SEP)
PAD_ID, UNK_ID, CLS_ID, SEP_ID = range(4)

_WORD = re.compile(r"[a-z0-9]+(?:'[a-z]+)?|[^\sa-z0-9]")


def split_words(text: str) -> list[str]:
    """Lower-case and split into words and single punctuation marks ("don't" stays one word)."""
    return _WORD.findall(text.lower())


@dataclass
class Tokenizer:
    """Maps words to ids; ids 0..3 are PAD, UNK, CLS, SEP."""

    words: list[str] = field(default_factory=lambda: list(SPECIALS))

    def __post_init__(self) -> None:
        if tuple(self.words[: len(SPECIALS)]) != SPECIALS:
            raise ValueError(f"vocabulary must start with {SPECIALS}")
        self._index = {w: i for i, w in enumerate(self.words)}

    @classmethod
    def build(cls, texts: Iterable[str], min_count: int = 2, max_size: int | None = None) -> "Tokenizer":
        """Vocabulary of words seen at least ``min_count`` times, most frequent first (ties alphabetical)."""
        counts = Counter(w for t in texts for w in split_words(t))
        ranked = sorted((w for w, c in counts.items() if c >= min_count), key=lambda w: (-counts[w], w))
        if max_size is not None:
            ranked = ranked[: max(0, max_size - len(SPECIALS))]
        return cls(list(SPECIALS) + ranked)

    def __len__(self) -> int:
        return len(self.words)

    def encode(self, text: str, max_len: int = 80) -> list[int]:
        """[CLS] w1 .. wn [SEP], truncated to ``max_len`` ids (SEP kept); unknown words map to UNK."""
        if max_len < 2:
            raise ValueError("max_len must leave room for CLS and SEP")
        ids = [self._index.get(w, UNK_ID) for w in split_words(text)][: max_len - 2]
        return [CLS_ID, *ids, SEP_ID]

    def decode(self, ids: Iterable[int]) -> str:
        """Words of ``ids`` joined by spaces, special tokens other than UNK dropped."""
        out = []
        for i in ids:
            w = self.words[int(i)] if 0 <= int(i) < len(self.words) else UNK
            if w in (PAD, CLS, SEP):
                continue
            out.append(w)
        return " ".join(out)

    def state_dict(self) -> dict:
        return {"words": list(self.words)}

    @classmethod
    def from_state_dict(cls, state: dict) -> "Tokenizer":
        return cls(list(state["words"]))
