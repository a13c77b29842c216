"""Atomic file writes: a report is either the old file or the whole new one, never half of it.

A temporary file in the same directory (same file system, so the rename is atomic), then ``os.replace``;
a run killed mid-write leaves at most a stray ``.<name>.tmp-<pid>*`` file, never a truncated report.
The world build writes its stores the same way (``avln.features_io``).
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yields a temporary path beside ``path`` (same suffix, so writers that go by it, such as matplotlib,
    keep working); on a clean exit it replaces ``path``, on an error it is removed."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (flushed to disk before the rename)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
    return path
