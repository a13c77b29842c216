"""Old home of the instruction tokenizer, now :mod:`avln.text`; kept so old imports and pickles resolve."""
from ..text import CLS, CLS_ID, PAD, PAD_ID, SEP, SEP_ID, SPECIALS, UNK, UNK_ID, Tokenizer, split_words  # noqa: F401
