"""What the loader fuzz suite (tests/test_fuzz_*.py) shares: its hypothesis settings, the check every
malformed input must pass, and a count of the generated inputs each loader was given.

Settings: a fixed number of examples per test, derandomised (the same inputs on every run, in CI and
here), no deadline (the machine is shared), no example database, and hypothesis's own cache in the temporary
directory (nothing written into the repository).
``AVLN_FUZZ_EXAMPLES=N`` multiplies every test's examples by N for a longer local search; it is then
randomised too (``derandomize`` off), so each long run tries new inputs.

Counts: each test calls :func:`given` once per generated input; when a fuzz module's tests end, the
totals so far are written to ``.pytest_cache/d/avln_fuzz/counts.json`` (loader -> {"valid": n,
"malformed": m}), which the README's reliability paragraph quotes from a run of the whole suite.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections import defaultdict
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings
from hypothesis.configuration import set_hypothesis_home_dir
from hypothesis import strategies as st

from avln.graph import DataError

#: a longer local search: every test's examples times this (randomised then)
SCALE = int(os.environ.get("AVLN_FUZZ_EXAMPLES", "1") or 1)

# hypothesis keeps a cache (constants, unicode tables) even without a database: outside the repository
set_hypothesis_home_dir(Path(tempfile.gettempdir()) / "avln-hypothesis")
settings.register_profile(
    "avln-fuzz", derandomize=SCALE == 1, deadline=None, database=None, print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])


def fuzz(examples: int):
    """The suite's settings with ``examples`` generated inputs per test (times :data:`SCALE`)."""
    return settings(settings.get_profile("avln-fuzz"), max_examples=examples * SCALE)


#: loader -> {"valid": inputs, "malformed": inputs} given so far in this process
COUNTS: dict[str, dict[str, int]] = defaultdict(lambda: {"valid": 0, "malformed": 0})


def given(loader: str, kind: str) -> None:
    """Count one generated input of ``kind`` ("valid" or "malformed") given to ``loader``."""
    COUNTS[loader][kind] += 1


@pytest.fixture(scope="module", autouse=True)
def fuzz_counts(request):
    """Writes :data:`COUNTS` (cumulative over the modules run so far) when a fuzz module ends."""
    yield
    if getattr(request.config, "cache", None) is None:  # run with -p no:cacheprovider: nowhere to write
        return
    folder = Path(request.config.cache.mkdir("avln_fuzz"))
    (folder / "counts.json").write_text(json.dumps(dict(sorted(COUNTS.items())), indent=1) + "\n")


def refused(call, path: Path | str) -> DataError:
    """``call()`` must raise :class:`DataError` (no other exception, no result): its message one line that
    names the file ``path`` and says more than that. Returns the error."""
    try:
        result = call()
    except DataError as exc:
        message = str(exc)
        assert "\n" not in message and "\r" not in message, f"a message of several lines: {message!r}"
        assert str(path) in message, f"the message does not name {path}: {message!r}"
        assert len(message) > len(str(path)) + 10, f"the message names the file only: {message!r}"
        return exc
    raise AssertionError(f"accepted, gave {result!r}"[:300])


@st.composite
def broken_bytes(draw, data: bytes, lines: bool = False) -> bytes:
    """A JSON file's bytes damaged: cut short, not UTF-8, not a list of items, nested past any limit. JSON
    lines are cut inside a line (a file cut at a line's end is a shorter file, which no reader can tell)."""
    how = draw(st.sampled_from(["cut", "binary", "not a list", "deep"]))
    if how == "cut" and lines:
        ends = [i for i, b in enumerate(data) if b == ord("\n")]
        end = draw(st.sampled_from(ends))
        start = max([e + 1 for e in ends if e < end], default=0)
        return data[:draw(st.integers(start + 1, end - 1))]
    if how == "cut":
        return data[:draw(st.integers(0, len(data) - 1))]
    if how == "binary":
        return data[:draw(st.integers(0, len(data)))] + b"\xff\xfe\x00"
    if how == "not a list":
        return json.dumps(draw(st.sampled_from([{}, {"items": []}, 3, "x", None]))).encode()
    return b"[" * 200_000
