"""The per-episode log that makes a long run resumable (``avln eval --json OUT.json [--resume]``, and
``avln calibrate`` / ``avln robustness``, which log every episode of their runs the same way).

While a run goes, every finished episode of every method is appended, one JSON line each, to
``OUT.partial.jsonl`` beside the report (rank R of a distributed run: ``OUT.partial.rank<R>.jsonl``, one
writer per file). Line 1 is a header with the run's settings and their fingerprint. Once the report is
written (atomically: ``OUT.json``, ``.md``, ``.episodes.jsonl``, ``.png``), the partial logs are removed:
the report's ``OUT.episodes.jsonl`` holds the same episodes.

``--resume`` reads every partial log of OUT (whatever number of ranks wrote them), refuses them if they
were written with other settings, and runs only the (method, episode) pairs they lack. A line is trusted
only if it is complete (ends in a newline) and parses as a whole record; a last line cut short (a kill
mid-write) or unreadable is dropped, so that episode runs again. An unreadable line *before* the last one
means the file was damaged some other way: refused, never guessed around.

Episodes are seeded per episode (:func:`avln.episodes.episode_seed`) and each keeps its own LSH cache,
so an episode run on resume gives the record it would have given in the first run.

The header records the log format (:data:`FORMAT`) and the avln version that wrote it (``avln_version``).
``--resume`` refuses a log of another format or another avln version, naming both: a record's fields and
what they mean may change between versions, and a report that mixes episodes of two versions would measure
neither. A header without ``avln_version`` was written by an avln from before versions were recorded; it
is refused the same way (named as such), since nothing tells which version's episodes it holds.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import sys
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from . import __version__
from .episodes import EpisodeRecord, record_from_row, record_to_row
from .errors import DataError

if TYPE_CHECKING:
    from .distributed import Group

#: the header's marker and format version
HEADER_KEY = "avln_episode_log"
FORMAT = 1
#: the header's key for the avln version that wrote the log
VERSION_KEY = "avln_version"
#: a row's key for what a command measured per episode beside the record (ignored by record_from_row)
EXTRA_KEY = "extra"


def normalise(settings: dict) -> dict:
    """Settings as their JSON reads them back (tuples -> lists, objects -> str), so a header compares equal."""
    return json.loads(json.dumps(settings, sort_keys=True, default=str))


def fingerprint(settings: dict) -> str:
    return hashlib.sha256(json.dumps(normalise(settings), sort_keys=True).encode()).hexdigest()


def file_sha256(path: str | Path | None) -> str | None:
    """SHA-256 of a file (a checkpoint, a world's manifest), None if there is none."""
    if path is None or not Path(path).is_file():
        return None
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def evaluator_settings(evaluator) -> dict:
    """What an :class:`avln.evaluation.Evaluator`'s episodes depend on, for a log's header: its config, the
    agent's metadata, the SHA-256 of the checkpoint, of the world's manifest and of the episode ids (a
    changed dataset file). Commands add their own (the image condition, a calibration's search)."""
    from dataclasses import asdict

    cfg = evaluator.cfg
    ids = "\n".join(evaluator.task.start(it).episode_id for it in evaluator.items)
    return {
        "config": {**asdict(cfg), "params": asdict(cfg.params)},
        "agent": evaluator.meta,
        "checkpoint_sha256": file_sha256(cfg.checkpoint),
        "world_manifest_sha256": file_sha256(Path(cfg.world_dir) / "world.json"),
        "episodes_sha256": hashlib.sha256(ids.encode()).hexdigest(),
    }


#: settings added after logs were first written, with the value every older log ran with: a header that
#: lacks one is read with it (so a CPU run's log from before ``--device`` existed still resumes on the CPU)
LEGACY_DEFAULTS: dict[tuple[str, str], object] = {
    ("config", "device"): "cpu", ("calibration", "device"): "cpu", ("study", "device"): "cpu",
}


def with_legacy_defaults(settings: dict) -> dict:
    """``settings`` with every :data:`LEGACY_DEFAULTS` entry its section lacks filled in."""
    out = dict(settings)
    for (section, key), value in LEGACY_DEFAULTS.items():
        if isinstance(out.get(section), dict) and key not in out[section]:
            out[section] = {**out[section], key: value}
    return out


def partial_path(out_json: str | Path, rank: int = 0, world: int = 1) -> Path:
    """Where rank ``rank`` of ``world`` logs the episodes of the report ``out_json``."""
    suffix = ".partial.jsonl" if world <= 1 else f".partial.rank{rank}.jsonl"
    return Path(out_json).with_suffix(suffix)


def partial_paths(out_json: str | Path) -> list[Path]:
    """Every partial log of ``out_json`` on disk (one process's and any rank's)."""
    base = Path(out_json).with_suffix("")
    pattern = re.compile(re.escape(base.name) + r"\.partial(\.rank\d+)?\.jsonl$")
    if not base.parent.is_dir():
        return []
    return sorted(p for p in base.parent.iterdir() if pattern.fullmatch(p.name))


def _short(value, width: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= width else text[: width - 3] + "..."


def _text(value) -> str:
    """A version or format as a message shows it: plain if it is a short printable string, else its repr."""
    return value if isinstance(value, str) and value.isprintable() and 0 < len(value) <= 30 else _short(value, 30)


def _differences(old, new, prefix: str = "") -> list[str]:
    """``path: old in the log, new now`` for each setting that differs (nested dicts by dotted path)."""
    if isinstance(old, dict) and isinstance(new, dict):
        out: list[str] = []
        for k in sorted(set(old) | set(new)):
            out += _differences(old.get(k), new.get(k), f"{prefix}{k}.")
        return out
    return [] if old == new else [f"{prefix[:-1]}: {_short(old)} in the log, {_short(new)} now"]


@dataclass
class LogContents:
    """What one partial log holds: its header's settings, the trusted rows, and where they end."""

    settings: dict | None
    rows: list[dict] = field(default_factory=list)
    valid_bytes: int = 0  # length of the header and the trusted lines (what a repair truncates to)
    dropped: int = 0  # lines not trusted (a last line cut short or unreadable)


def log_header(marker: str, settings: dict) -> dict:
    """Line 1 of a log: its marker with the format, the avln version writing it, the settings' fingerprint."""
    return {marker: FORMAT, VERSION_KEY: __version__, "fingerprint": fingerprint(settings), "settings": settings}


def _check_header(path: Path, line: bytes, marker: str, what: str) -> dict:
    """The header of line 1, or a DataError naming the file and why it cannot be resumed (not a header, another
    log format, another avln version or none recorded)."""
    try:
        header = json.loads(line)
    except (ValueError, RecursionError):
        header = None
    if not isinstance(header, dict) or marker not in header:
        raise DataError(f"{path}: line 1 is not an avln {what} header; delete the file to start afresh")
    version = header.get(VERSION_KEY)
    if type(header[marker]) is not int or header[marker] != FORMAT:
        by = f"avln {_text(version)}" if version is not None else "an avln from before version recording"
        raise DataError(f"{path}: {what} format {_text(header[marker])} (written by {by}); avln {__version__} "
                        f"reads format {FORMAT}: delete the file (or run without --resume) to start afresh")
    if version is None:
        raise DataError(f"{path}: {what} written by avln before version recording (its header has no "
                        f"{VERSION_KEY}); avln {__version__} resumes only its own logs: delete the file (or run "
                        "without --resume) to start afresh")
    if version != __version__:
        raise DataError(f"{path}: {what} written by avln {_text(version)}, this is avln {__version__}: a "
                        "resumed run keeps one version's episodes; delete the file (or run without --resume) "
                        "to start afresh")
    if not isinstance(header.get("settings"), dict):
        raise DataError(f"{path}: line 1 is not an avln {what} header (no settings object); delete the file to "
                        "start afresh")
    return header


def read_log(path: Path, parse: "Callable[[bytes], dict | None] | None" = None, marker: str = HEADER_KEY,
             what: str = "episode log") -> LogContents:
    """Parse a partial log. A header cut short counts as an empty log; see the module doc for lines and for
    the header's format and version (another one is refused).
    ``parse`` / ``marker`` / ``what``: another append-only log with the same rules (the header's marker,
    a line's parser returning its row or None; ``avln.export_log`` keeps a feature export's progress so)."""
    parse = parse or _parse_row
    data = path.read_bytes()
    lines = data.split(b"\n")
    tail = lines.pop()  # after the last newline: b"" if the file ends cleanly, else a line cut short
    if not lines:
        return LogContents(None, dropped=int(bool(tail)))
    header = _check_header(path, lines[0], marker, what)
    out = LogContents(header["settings"], valid_bytes=len(lines[0]) + 1)
    for n, line in enumerate(lines[1:], start=2):
        row = parse(line)
        if row is None:
            if n < len(lines) or tail:
                raise DataError(f"{path}: line {n} is unreadable but not the last one: the file was damaged, not "
                                "cut short by a kill; delete it to start afresh (or run without --resume)")
            out.dropped += 1
            continue
        out.rows.append(row)
        out.valid_bytes += len(line) + 1
    out.dropped += int(bool(tail))
    return out


def _parse_row(line: bytes) -> dict | None:
    """A line's row if it is a whole episode record of the right types (see :func:`_typed`), else None."""
    try:
        row = json.loads(line)
        if not isinstance(row, dict) or not isinstance(row.get("key"), str):
            return None
        if not all(_typed(row[name], hint) for name, hint in _record_types().items() if name in row):
            return None
        record_from_row(row)  # every field of a record present
        return row
    except (ValueError, TypeError, RecursionError):
        return None


@functools.lru_cache(maxsize=1)
def _record_types() -> dict:
    """Field name -> type of :class:`EpisodeRecord` (resolved once)."""
    return typing.get_type_hints(EpisodeRecord)


def _typed(value, hint) -> bool:
    """Whether a JSON value is of the record field type ``hint``: str, int, float, bool, None, list / tuple
    (a JSON list), dict[str, ...] and unions of them. A float field takes an int too (a whole metric may be
    written as one); bools are not numbers here; a type this does not know is not checked."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_typed(value, a) for a in args)
    if hint is type(None):
        return value is None
    if origin in (list, tuple):
        item = args[0] if args else typing.Any
        return isinstance(value, list) and all(_typed(v, item) for v in value)
    if origin is dict:
        return isinstance(value, dict) and all(isinstance(k, str) and _typed(v, args[1]) for k, v in value.items())
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint in (str, bool):
        return isinstance(value, hint)
    return True


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class EpisodeLog:
    """The partial log of one run (this rank's file), and what earlier runs of it left (``resume``).

    Rows are keyed by a run key (method, parameters, bank or online: see
    :func:`avln.evaluation.run_key`) and the episode id. :meth:`open` must be called by every rank of
    ``group`` together (it synchronises them: all read before any file is repaired or replaced)."""

    def __init__(self, out_json: str | Path, settings: dict, resume: bool = False, group: "Group | None" = None,
                 note: Callable[[str], None] = _stderr):
        self.out_json, self.resume, self.group, self.note = Path(out_json), resume, group, note
        self.settings = normalise(settings)
        rank, world = (0, 1) if group is None else (group.rank, group.world)
        self.path = partial_path(out_json, rank, world)
        self._done: dict[str, dict[str, dict]] = {}
        self._file = None

    @property
    def is_main(self) -> bool:
        return self.group is None or self.group.is_main

    def open(self) -> "EpisodeLog":
        own: LogContents | None = None
        if self.resume:
            found = partial_paths(self.out_json)
            total = dropped = 0
            for path in found:
                contents = read_log(path)
                if contents.settings is not None:
                    contents.settings = with_legacy_defaults(contents.settings)
                if contents.settings is not None and contents.settings != self.settings:
                    diff = _differences(contents.settings, self.settings)
                    raise DataError(f"--resume: {path} was written by a run with other settings ("
                                    + "; ".join(diff[:6]) + (" ..." if len(diff) > 6 else "")
                                    + "); resume with the same settings, or run without --resume to start afresh")
                for row in contents.rows:
                    self._done.setdefault(row["key"], {}).setdefault(row["episode_id"], row)
                total += len(contents.rows)
                dropped += contents.dropped
                if path == self.path:
                    own = contents
            if self.is_main:
                if found:
                    self.note(f"resuming: {total} episode records from {', '.join(p.name for p in found)}"
                              + (f"; {dropped} line(s) cut short or unreadable, run again" if dropped else ""))
                else:
                    self.note(f"--resume: no partial log of {self.out_json} found; starting from the beginning")
        self._barrier()  # every rank has read every log before any is repaired or replaced
        if not self.resume:
            if self.is_main:
                for path in partial_paths(self.out_json):
                    path.unlink()
            self._barrier()
        self.out_json.parent.mkdir(parents=True, exist_ok=True)
        if own is not None and own.settings is not None:  # keep the trusted part, drop a cut-short tail
            os.truncate(self.path, own.valid_bytes)
            self._file = open(self.path, "ab", buffering=0)
        else:
            self._file = open(self.path, "wb", buffering=0)
            self._write(json.dumps(log_header(HEADER_KEY, self.settings), sort_keys=True))
        return self

    def done(self, key: str) -> dict[str, EpisodeRecord]:
        """Episode id -> record of the episodes earlier runs finished under ``key``."""
        return {eid: record_from_row(row) for eid, row in self._done.get(key, {}).items()}

    def done_extras(self, key: str) -> dict[str, dict]:
        """Episode id -> the ``extra`` measurements logged with each episode :meth:`done` returns ({} where
        none were): what a command measures per episode outside the record (the robustness study's pixel
        shift under a corruption), so a resumed run can report it without re-running the episode."""
        return {eid: dict(row.get(EXTRA_KEY) or {}) for eid, row in self._done.get(key, {}).items()}

    def append(self, key: str, label: str, record: EpisodeRecord, extra: dict | None = None) -> None:
        """Log one finished episode (one unbuffered write: a kill leaves a whole line or a cut-short one);
        ``extra``: JSON-ready measurements kept beside the record (see :meth:`done_extras`)."""
        row = {"key": key, "label": label, **record_to_row(record)}
        if extra is not None:
            row[EXTRA_KEY] = extra
        self._write(json.dumps(row))

    def _write(self, line: str) -> None:
        data = (line + "\n").encode()
        while data:
            data = data[self._file.write(data):]

    def _barrier(self) -> None:
        if self.group is not None:
            self.group.barrier()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def finish(self) -> None:
        """The report is written: remove the partial logs (every rank its own; the main rank any left by
        runs with another number of ranks). Call on every rank after the report is on disk."""
        self.close()
        self._barrier()
        for path in partial_paths(self.out_json) if self.is_main else [self.path]:
            path.unlink(missing_ok=True)
