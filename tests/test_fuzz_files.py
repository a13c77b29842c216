"""Fuzzed data files other than annotations: connectivity graphs (:func:`avln.graph.load_graph`), HAMT/DUET
feature files (:class:`avln.features_io.HDF5Features`), panorama stores (:class:`avln.world.store.PanoramaStore`),
resume logs (:func:`avln.resume.read_log`, :class:`avln.resume.EpisodeLog`), feature-export logs
(:mod:`avln.export_log`) and chosen-setting files (:func:`avln.protocol.chosen_for_eval`, ``avln eval --chosen``). Generated valid files read back to exactly what was written; generated malformed
ones are refused with a one-line DataError naming the file (:func:`fuzz_support.refused`), never another
exception, a default or part of the file.

Agent cards (``src/avln/checkpoints/*.json``) are written by :func:`avln.agent.finetune.write_card` and read
by no avln code, so they have no loader to fuzz; their writer's round trip is checked here instead."""

from __future__ import annotations

import json
import math
import tempfile
from dataclasses import fields
from pathlib import Path
from typing import get_type_hints

import h5py
import numpy as np
import pytest
from hypothesis import given as hypothesis_given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from avln.episodes import EpisodeRecord, record_from_row, record_to_row
from avln.export_log import FeatureLog, log_path, read
from avln.features_io import FORMAT, HDF5Features, feature_key
from avln.graph import load_graph
from avln.resume import EpisodeLog, normalise, partial_path, read_log
from fuzz_support import broken_bytes, fuzz, fuzz_counts, given, refused  # noqa: F401  (fuzz_counts: the module's counter)


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz_files")


def fresh(scratch: Path) -> tempfile.TemporaryDirectory:
    """A new folder for one generated input (each gets its own: ``load_graph`` caches per path)."""
    return tempfile.TemporaryDirectory(dir=scratch)


finite = st.floats(-1e6, 1e6)

# ------------------------------------------------------------------ connectivity graphs


@st.composite
def connectivity(draw) -> list[dict]:
    n = draw(st.integers(1, 6))
    ids = draw(st.lists(st.text(min_size=1, max_size=8), min_size=n, max_size=n, unique=True))
    links = {(i, j) for i in range(n) for j in range(i + 1, n) if draw(st.booleans())}
    items = []
    for i, vid in enumerate(ids):
        item = {"image_id": vid, "pose": draw(st.lists(finite, min_size=16, max_size=16)),
                "included": draw(st.booleans()), "unobstructed": [(min(i, j), max(i, j)) in links for j in range(n)],
                "visible": [draw(st.booleans()) for _ in range(n)]}
        if draw(st.booleans()):
            item["height"] = draw(st.one_of(finite, st.integers(-5, 5)))
        items.append(item)
    return items


@fuzz(100)
@hypothesis_given(items=connectivity())
def test_valid_connectivity_files_load_to_their_graph(scratch, items):
    given("connectivity", "valid")
    with fresh(scratch) as tmp:
        Path(tmp, "x_connectivity.json").write_text(json.dumps(items))
        graph = load_graph(tmp, "x")
    kept = [it for it in items if it["included"]]
    assert list(graph.viewpoints) == [it["image_id"] for it in kept]
    position = {it["image_id"]: np.array(it["pose"], dtype=np.float64).reshape(4, 4)[:3, 3] for it in kept}
    for it in kept:
        vp = graph.viewpoints[it["image_id"]]
        assert np.array_equal(vp.position, position[it["image_id"]]) and vp.height == it.get("height", 1.5)
    ids = [it["image_id"] for it in items]
    edges = {(u["image_id"], ids[j]) for u in kept for j, ok in enumerate(u["unobstructed"])
             if ok and ids[j] in position and ids[j] != u["image_id"]}
    assert {(u, v) for u, out in graph.edges.items() for v in out} == edges
    assert all(w == float(np.linalg.norm(position[u] - position[v])) for u, out in graph.edges.items()
               for v, w in out.items())


#: key -> values that are wrong there
GRAPH_BAD = {
    "image_id": st.sampled_from([None, 5, "", ["a"], {}]),
    "pose": st.one_of(st.lists(finite, max_size=15), st.lists(finite, min_size=17, max_size=20),
                      st.lists(finite, min_size=16, max_size=16).flatmap(
                          lambda p: st.tuples(st.integers(0, 15), st.sampled_from(
                              [math.nan, math.inf, -math.inf, "1", None, True, [1.0]])).map(
                              lambda b: p[:b[0]] + [b[1]] + p[b[0] + 1:])),
                      st.sampled_from([None, "pose", 16, {}, [[1.0] * 4] * 4])),
    "included": st.sampled_from([None, "true", "false", 1, 0, []]),
    "height": st.sampled_from([math.nan, math.inf, "1.5", None, True, []]),
    "unobstructed": st.sampled_from([None, "ttt", 3, {}, [1], [None]]),
}


@st.composite
def broken_connectivity(draw) -> bytes:
    items = [dict(it) for it in draw(connectivity())]
    i = draw(st.integers(0, len(items) - 1))
    how = draw(st.sampled_from(["not square", "named twice", "drop", "bad", "bad", "not an object", "file"]))
    if how == "named twice" and len(items) < 2:
        how = "not square"
    if how == "not square":  # a row longer or shorter than the file has viewpoints
        row = items[i]["unobstructed"]
        items[i]["unobstructed"] = row[:-1] if draw(st.booleans()) else row + [draw(st.booleans())]
    elif how == "named twice":
        j = draw(st.sampled_from([j for j in range(len(items)) if j != i]))
        items[i]["image_id"] = items[j]["image_id"]
    elif how == "drop":
        del items[i][draw(st.sampled_from(["image_id", "pose", "included", "unobstructed"]))]
    elif how == "bad":
        key = draw(st.sampled_from(sorted(GRAPH_BAD)))
        items[i][key] = draw(GRAPH_BAD[key])
    elif how == "not an object":
        items[i] = draw(st.sampled_from([None, 1, "vp", []]))
    else:
        return draw(st.one_of(broken_bytes(json.dumps(items).encode()), st.just(b"[]")))
    return json.dumps(items).encode()


@fuzz(150)
@hypothesis_given(data=broken_connectivity())
def test_malformed_connectivity_files_are_refused(scratch, data):
    given("connectivity", "malformed")
    with fresh(scratch) as tmp:
        path = Path(tmp, "x_connectivity.json")
        path.write_bytes(data)
        refused(lambda: load_graph(tmp, "x"), path)


# ------------------------------------------------------------------ HAMT/DUET feature files

FLOATS = {"float16": st.floats(-1e3, 1e3, width=16), "float32": st.floats(-1e6, 1e6, width=32),
          "float64": st.floats(-1e6, 1e6)}


@st.composite
def feature_file(draw) -> tuple[dict[str, np.ndarray], dict]:
    """Datasets (name -> (36, D) array of one float dtype) and file attributes (avln's, or none as HAMT's)."""
    width, dtype = draw(st.integers(1, 6)), draw(st.sampled_from(sorted(FLOATS)))
    vps = draw(st.lists(st.text(alphabet="abcdef0123456789", min_size=1, max_size=6), min_size=1, max_size=4,
                        unique=True))
    arrays = {feature_key("s", vp): draw(hnp.arrays(dtype, (36, width), elements=FLOATS[dtype])) for vp in vps}
    attrs = {"avln_format": FORMAT, "viewpoints": len(arrays), "feature_dim": width, "method": "base"} \
        if draw(st.booleans()) else {}
    return arrays, attrs


def write_h5(path: Path, arrays: dict, attrs: dict) -> None:
    with h5py.File(path, "w") as f:
        for name, arr in arrays.items():
            f.create_dataset(name, data=arr)
        f.attrs.update(attrs)


def read_all(path: Path) -> dict[str, np.ndarray]:
    """Every dataset through HDF5Features (what an evaluation reads, viewpoint by viewpoint)."""
    src = HDF5Features(path)
    try:
        return {k: src(*k.split("_", 1)) for k in sorted(src.keys)}
    finally:
        src.close()


@fuzz(60)
@hypothesis_given(file=feature_file())
def test_valid_feature_files_read_back_exactly(scratch, file):
    arrays, attrs = file
    given("hdf5 features", "valid")
    with fresh(scratch) as tmp:
        path = Path(tmp, "f.hdf5")
        write_h5(path, arrays, attrs)
        got = read_all(path)
        src = HDF5Features(path)
        assert src.attrs == attrs and src.dim == next(iter(arrays.values())).shape[1]
        src.close()
    assert sorted(got) == sorted(arrays)
    for k, arr in arrays.items():
        assert got[k].dtype == np.float32 and np.array_equal(got[k], arr.astype(np.float32))


@st.composite
def broken_feature_file(draw, path: Path) -> None:
    """Writes a feature file broken one way to ``path``."""
    arrays, attrs = draw(feature_file())
    arrays = dict(arrays)
    name = draw(st.sampled_from(sorted(arrays)))
    width = arrays[name].shape[1]
    how = draw(st.sampled_from(["nan", "dtype", "width", "shape", "group", "empty", "attrs", "cut", "not hdf5"]))
    if how == "nan":  # NaN or infinite values, a few or all of them
        arr = arrays[name].astype(np.float32)
        bad = draw(st.lists(st.tuples(st.integers(0, 35), st.integers(0, width - 1)), min_size=1, max_size=5))
        for r, c in bad:
            arr[r, c] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        arrays[name] = np.full_like(arr, np.nan) if draw(st.booleans()) else arr
    elif how == "dtype":
        arrays[name] = arrays[name].astype(draw(st.sampled_from(["int32", "uint8", "bool", "complex64"])))
    elif how == "width":  # one dataset of another width D
        other = draw(st.integers(1, 8).filter(lambda w: w != width))
        arrays[feature_key("s", "zz_other")] = np.zeros((36, other), np.float32)
        attrs = {}
    elif how == "shape":
        arrays[name] = np.zeros(draw(st.sampled_from([(35, width), (37, width), (36,), (36, width, 1), (36, 0)])),
                                np.float32)
    elif how == "empty":
        arrays, attrs = {}, draw(st.sampled_from([{}, {"avln_format": FORMAT}]))
    elif how == "attrs":  # an avln file whose attributes do not match what it holds, or lack one
        attrs = {"avln_format": FORMAT, "viewpoints": len(arrays), "feature_dim": width}
        key = draw(st.sampled_from(["avln_format", "viewpoints", "feature_dim"]))
        if draw(st.booleans()) and key != "avln_format":
            del attrs[key]
        else:
            attrs[key] = draw(st.sampled_from(["avln-hamt-features/2", "x", 0, -1, 10**6, len(arrays) + 1,
                                               width + 1]).filter(lambda v: v != attrs[key]))
    if how == "group":
        write_h5(path, arrays, attrs)
        with h5py.File(path, "a") as f:
            f.create_group(feature_key("s", "group"))
    elif how == "cut":
        write_h5(path, arrays, attrs)
        data = path.read_bytes()
        path.write_bytes(data[:draw(st.integers(0, len(data) - 1))])
    elif how == "not hdf5":
        path.write_bytes(draw(st.sampled_from([b"", b"\x89HDF\r\n\x1a\n", b"[1, 2]", b"\x00" * 100])))
    else:
        write_h5(path, arrays, attrs)


@fuzz(100)
@hypothesis_given(data=st.data())
def test_malformed_feature_files_are_refused(scratch, data):
    with fresh(scratch) as tmp:
        path = Path(tmp, "f.hdf5")
        data.draw(broken_feature_file(path))
        given("hdf5 features", "malformed")
        refused(lambda: read_all(path), path)


# ------------------------------------------------------------------ panorama stores


@st.composite
def store_house(draw) -> dict:
    from avln.world.furniture import OBJECT_CATEGORIES

    n, size, labels = draw(st.integers(1, 3)), draw(st.integers(1, 4)), draw(st.integers(1, 3))
    u8 = lambda *shape: draw(hnp.arrays(np.uint8, shape))  # noqa: E731
    return {"viewpoints": draw(st.lists(st.text(alphabet="abc012", min_size=1, max_size=5), min_size=n, max_size=n,
                                        unique=True)),
            "size": size, "labels": labels,
            "rgb": u8(n, 36, size, size, 3), "room": draw(hnp.arrays(np.int8, (n, 36))),
            "objects": draw(hnp.arrays(np.bool_, (n, 36, len(OBJECT_CATEGORIES)))),
            "depth": draw(hnp.arrays(np.float16, (n, 36), elements=st.floats(0, 100, width=16))),
            "seg_class": u8(n, 36, labels, labels), "seg_colour": u8(n, 36, labels, labels)}


def write_store(world: Path, house: dict) -> Path:
    from avln.world.store import StoreWriter

    path = world / "panoramas" / "h.h5"
    w = StoreWriter(path, "h", house["viewpoints"], house["size"], house["labels"])
    for i in range(len(house["viewpoints"])):
        w.write(i, house["rgb"][i], house["room"][i], house["objects"][i], house["depth"][i], house["seg_class"][i],
                house["seg_colour"][i])
    w.close()
    return path


def read_store(world: Path) -> dict:
    """Everything a PanoramaStore hands out for house ``h``."""
    from avln.world.store import PanoramaStore

    with PanoramaStore(world) as store:
        vps = store.viewpoints("h")
        out = {"viewpoints": vps, "size": store.image_size("h"), "all": store.all_panoramas("h")[1]}
        for vp in vps:
            out[vp] = (store.panorama("h", vp), store.labels("h", vp), store.dense_labels("h", vp))
    return out


@fuzz(30)
@hypothesis_given(house=store_house())
def test_valid_panorama_stores_read_back_exactly(scratch, house):
    from avln.world.furniture import OBJECT_CATEGORIES

    given("panorama store", "valid")
    with fresh(scratch) as tmp:
        write_store(Path(tmp), house)
        got = read_store(Path(tmp))
    assert got["viewpoints"] == house["viewpoints"] and got["size"] == house["size"]
    assert np.array_equal(got["all"], house["rgb"])
    for i, vp in enumerate(house["viewpoints"]):
        rgb, labels, dense = got[vp]
        assert np.array_equal(rgb, house["rgb"][i]) and np.array_equal(labels["room"], house["room"][i])
        assert np.array_equal(labels["objects"], house["objects"][i][:, :len(OBJECT_CATEGORIES)])
        assert np.array_equal(labels["depth"], house["depth"][i].astype(np.float32))
        assert all(np.array_equal(dense[k], house[k][i]) for k in ("seg_class", "seg_colour"))


@st.composite
def broken_store(draw, world: Path) -> Path:
    house = draw(store_house())
    path = write_store(world, house)
    n, size = len(house["viewpoints"]), house["size"]
    how = draw(st.sampled_from(["drop", "dtype", "shape", "twice", "attr", "cut", "not hdf5"]))
    if how == "cut":
        data = path.read_bytes()
        path.write_bytes(data[:draw(st.integers(0, len(data) - 1))])
        return path
    if how == "not hdf5":
        path.write_bytes(draw(st.sampled_from([b"", b"{}", b"\x89HDF\r\n\x1a\n" + b"\x00" * 64])))
        return path
    with h5py.File(path, "a") as f:
        names = ["viewpoints", "rgb", "room", "objects", "depth", "seg_class", "seg_colour"]
        if how == "drop":
            del f[draw(st.sampled_from(names[:5]))]
        elif how == "dtype":
            name = draw(st.sampled_from(names))
            data = f[name][...]
            del f[name]
            f[name] = np.arange(n) if name == "viewpoints" else data.astype(np.int16 if name == "depth" else np.float32)
        elif how == "shape":
            name = draw(st.sampled_from(names[1:]))
            data = f[name][...]
            del f[name]
            f[name] = data[:-1] if n > 1 and draw(st.booleans()) else np.concatenate([data, data[:1]])
        elif how == "twice" and n > 1:
            ids = f["viewpoints"][...]
            ids[1] = ids[0]
            f["viewpoints"][...] = ids
        else:
            key = draw(st.sampled_from(["image_size", "format_version"]))
            value = draw(st.sampled_from([None, 0, size + 1, "x", 3.5] if key == "image_size" else [0, 3, "2"]))
            if value is None:
                del f.attrs[key]
            else:
                f.attrs[key] = value
    return path


@fuzz(60)
@hypothesis_given(data=st.data())
def test_malformed_panorama_stores_are_refused(scratch, data):
    with fresh(scratch) as tmp:
        path = data.draw(broken_store(Path(tmp)))
        given("panorama store", "malformed")
        refused(lambda: read_store(Path(tmp)), path)


# ------------------------------------------------------------------ resume logs and feature-export logs

json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), finite, st.text(max_size=6))
settings_dicts = st.dictionaries(st.text(max_size=6), st.recursive(
    json_leaf, lambda c: st.one_of(st.lists(c, max_size=3), st.dictionaries(st.text(max_size=4), c, max_size=3)),
    max_leaves=8), max_size=4)


def _strategy(hint):
    """Values of a record field's type (as JSON reads them back: no NaN, lists for sequences)."""
    from typing import Union, get_args, get_origin
    import types

    origin, args = get_origin(hint), get_args(hint)
    if origin in (Union, types.UnionType):
        return st.one_of(*map(_strategy, args))
    if hint is type(None):
        return st.none()
    if origin is list:
        return st.lists(_strategy(args[0]), max_size=3)
    if origin is dict:
        return st.dictionaries(st.text(max_size=5), _strategy(args[1]), max_size=3)
    return {str: st.text(max_size=8), int: st.integers(-2**40, 2**40), float: finite}[hint]


records = st.builds(EpisodeRecord, **{f.name: _strategy(get_type_hints(EpisodeRecord)[f.name])
                                      for f in fields(EpisodeRecord)})


@fuzz(60)
@hypothesis_given(settings=settings_dicts, logged=st.lists(st.tuples(st.sampled_from(["base", "kext"]), records),
                                                          max_size=4))
def test_valid_resume_logs_read_back_exactly(scratch, settings, logged):
    given("resume log", "valid")
    with fresh(scratch) as tmp:
        out = Path(tmp, "eval.json")
        log = EpisodeLog(out, settings, note=lambda msg: None).open()
        for key, record in logged:
            log.append(key, key, record)
        log.close()
        contents = read_log(partial_path(out))
        resumed = EpisodeLog(out, settings, resume=True, note=lambda msg: None).open()
        resumed.close()
    assert contents.settings == normalise(settings) and contents.dropped == 0
    assert [record_from_row(row) for row in contents.rows] == [record for _, record in logged]
    first: dict[str, dict[str, EpisodeRecord]] = {}
    for key, record in logged:
        first.setdefault(key, {}).setdefault(record.episode_id, record)
    assert {key: resumed.done(key) for key in first} == first


def _log_lines(settings: dict, rows: list[bytes], marker: str) -> list[bytes]:
    from avln.resume import log_header

    return [json.dumps(log_header(marker, normalise(settings)), sort_keys=True).encode(), *rows]


@st.composite
def broken_log(draw, marker: str, good_rows, bad_row) -> bytes:
    """A log (header, rows) broken one way: its header (garbled, another format or version, none recorded, no
    settings) or a line before the last (damaged; the last may be cut short by a kill, which is allowed)."""
    import avln

    settings = draw(settings_dicts)
    lines = _log_lines(settings, draw(st.lists(good_rows, min_size=1, max_size=3)), marker)
    header = json.loads(lines[0])
    how = draw(st.sampled_from(["header", "format", "version", "no version", "no settings", "row"]))
    if how == "header":
        lines[0] = draw(st.sampled_from([b"", b"{", b"[]", b"null", json.dumps({"other": 1}).encode(), b"\xff",
                                         b"[" * 100_000]))
    elif how == "format":
        header[marker] = draw(st.sampled_from([0, 2, "1", 1.5, True, None, [1]]))
    elif how == "version":
        header["avln_version"] = draw(st.text(max_size=10).filter(lambda v: v != avln.__version__)
                                      | st.sampled_from([1, None, ["0.1.0"]]))
    elif how == "no version":
        del header["avln_version"]
    elif how == "no settings":
        header["settings"] = draw(st.sampled_from([None, [], "x", 1]))
        if draw(st.booleans()):
            del header["settings"]
    else:
        lines.insert(draw(st.integers(1, len(lines) - 1)), draw(bad_row))
    if how in ("format", "version", "no version", "no settings"):
        lines[0] = json.dumps(header).encode()
    data = b"\n".join(lines) + b"\n"
    if how == "row" and draw(st.booleans()):  # and the last line cut short, as a kill leaves it
        data = data[:-draw(st.integers(1, len(lines[-1])))]
    return data


def episode_rows():
    return st.tuples(st.sampled_from(["base", "kext"]), records).map(
        lambda r: json.dumps({"key": r[0], "label": r[0], **record_to_row(r[1])}).encode())


@st.composite
def damaged_episode_row(draw) -> bytes:
    row = json.loads(draw(episode_rows()))
    how = draw(st.sampled_from(["bytes", "drop", "type", "key", "deep"]))
    if how == "bytes":
        return draw(st.sampled_from([b"", b"{", b"[]", b"null", b"\xff\xfe", b'{"key": "base"']))
    if how == "drop":
        del row[draw(st.sampled_from([f.name for f in fields(EpisodeRecord) if f.default is f.default_factory]))]
    elif how == "type":
        name = draw(st.sampled_from(sorted(get_type_hints(EpisodeRecord))))
        row[name] = draw(st.sampled_from(_wrong_for(get_type_hints(EpisodeRecord)[name])))
    elif how == "key":
        row["key"] = draw(st.sampled_from([None, 1, ["base"]]))
    else:
        return b'{"key": "base", "metrics": ' + b"[" * 100_000 + b"}"
    return json.dumps(row).encode()


def _wrong_for(hint) -> list:
    """JSON values that are not of the record field type ``hint`` (bools are no numbers)."""
    from typing import get_args, get_origin

    if hint in (str, str | None):
        return [True, 1.5, 7, [1.5], {"a": "b"}]
    if hint in (int, float):
        return [True, "x", [1.5], {"a": "b"}, None] + ([1.5] if hint is int else [])
    if get_origin(hint) is list:
        return [True, "x", 1.5, {"a": 1}, [None], [[None]] if get_args(hint)[0] is not str else [1]]
    return [True, "x", 1.5, [1.5], {"a": [None]}, {"a": "b"}]  # dict[str, number] (or None)


@fuzz(100)
@hypothesis_given(data=st.data())
def test_malformed_resume_logs_are_refused(scratch, data):
    with fresh(scratch) as tmp:
        out = Path(tmp, "eval.json")
        path = partial_path(out)
        logged = data.draw(broken_log("avln_episode_log", episode_rows(), damaged_episode_row()))
        given("resume log", "malformed")
        path.write_bytes(logged)
        refused(lambda: read_log(path), path)
        refused(lambda: EpisodeLog(out, {}, resume=True, note=lambda msg: None).open(), path)
        assert path.read_bytes() == logged  # refused before touching it


@fuzz(40)
@hypothesis_given(settings=settings_dicts, logged=st.lists(records, min_size=1, max_size=3), cut=st.integers(1, 10**6))
def test_a_resume_log_cut_short_drops_only_its_last_line(scratch, settings, logged, cut):
    """What a kill mid-write leaves is not refused: the cut line is dropped (counted) and run again."""
    given("resume log", "valid")
    lines = _log_lines(settings, [json.dumps({"key": "k", "label": "k", **record_to_row(r)}).encode() for r in logged],
                       "avln_episode_log")
    data = b"\n".join(lines) + b"\n"
    data = data[:len(data) - 1 - (cut % len(lines[-1]) if len(lines) > 1 else 0)]
    with fresh(scratch) as tmp:
        path = Path(tmp, "eval.partial.jsonl")
        path.write_bytes(data)
        contents = read_log(path)
    assert contents.dropped == 1 and [record_from_row(r) for r in contents.rows] == logged[:-1]


def feature_rows():
    return st.tuples(st.text(max_size=8), st.integers(1, 4), st.dictionaries(st.text(max_size=4), json_leaf, max_size=3)
                     ).flatmap(lambda t: hnp.arrays(np.float32, (36, t[1]), elements=st.floats(width=32)).map(
                         lambda a: (t[0], a, t[2])))


@fuzz(40)
@hypothesis_given(settings=settings_dicts, rows=st.lists(feature_rows(), min_size=1, max_size=3, unique_by=lambda r: r[0]))
def test_valid_export_logs_read_back_exactly(scratch, settings, rows):
    given("export log", "valid")
    with fresh(scratch) as tmp:
        out = Path(tmp, "f.hdf5")
        log = FeatureLog(out, settings, note=lambda msg: None)
        log.open()
        for name, arr, entry in rows:
            log.append(name, arr, entry)
        log.close()
        contents = read(log_path(out))
        resumed = FeatureLog(out, settings, resume=True, note=lambda msg: None)
        done = resumed.open()
        back = list(resumed.rows([r[0] for r in rows]))
        resumed.close()
    assert contents.settings == normalise(settings) and contents.dropped == 0
    assert done == {name: normalise(entry) for name, _, entry in rows}
    for (name, arr, entry), (n, got, e) in zip(rows, back, strict=True):
        assert n == name and e == normalise(entry) and got.tobytes() == arr.tobytes()  # bit for bit, NaN too


@st.composite
def damaged_feature_row(draw) -> bytes:
    from avln.export_log import feature_row

    name, arr, entry = draw(feature_rows())
    row = feature_row(name, arr, entry)
    how = draw(st.sampled_from(["bytes", "drop", "name", "entry", "shape", "data", "deep"]))
    if how == "bytes":
        return draw(st.sampled_from([b"", b"{", b"[]", b"null", b"\xff\xfe"]))
    if how == "drop":
        del row[draw(st.sampled_from(["name", "entry", "shape", "data"]))]
    elif how == "name":
        row["name"] = draw(st.sampled_from([None, 1, ["a"]]))
    elif how == "entry":
        row["entry"] = draw(st.sampled_from([None, 1, "x", []]))
    elif how == "shape":
        row["shape"] = draw(st.sampled_from([[36], [36, arr.shape[1] + 1], [-36, -arr.shape[1]], "36",
                                             [36.0, float(arr.shape[1])], [True, arr.shape[1]], None]))
    elif how == "data":
        row["data"] = draw(st.sampled_from(["", "!!!", row["data"][:-4], row["data"] + "AAAA", None, 1]))
    else:
        return b'{"name": "a", "entry": ' + b"[" * 100_000
    return json.dumps(row).encode()


@fuzz(80)
@hypothesis_given(data=st.data())
def test_malformed_export_logs_are_refused(scratch, data):
    from avln.export_log import feature_row

    good = feature_rows().map(lambda r: json.dumps(feature_row(*r)).encode())
    with fresh(scratch) as tmp:
        out = Path(tmp, "f.hdf5")
        logged = data.draw(broken_log("avln_feature_log", good, damaged_feature_row()))
        given("export log", "malformed")
        log_path(out).write_bytes(logged)
        refused(lambda: read(log_path(out)), log_path(out))
        refused(lambda: FeatureLog(out, {}, resume=True, note=lambda msg: None).open(), log_path(out))
        assert log_path(out).read_bytes() == logged


# ------------------------------------------------------------------ agent cards


@fuzz(30)
@hypothesis_given(meta=settings_dicts.filter(lambda m: not {"file", "sha256", "size_mb"} & set(m)),
                  payload=st.binary(max_size=64))
def test_agent_cards_round_trip(scratch, meta, payload):
    import hashlib

    from avln.agent.finetune import write_card

    given("agent card", "valid")
    with fresh(scratch) as tmp:
        ckpt = Path(tmp, "agent.pt")
        ckpt.write_bytes(payload)
        card = json.loads(write_card(ckpt, meta).read_text())
    assert card == {"file": "agent.pt", "sha256": hashlib.sha256(payload).hexdigest(),
                    "size_mb": round(len(payload) / 1e6, 2), **normalise(meta)}


def test_the_shipped_cards_describe_the_checkpoints_beside_them():
    """Every card in avln/checkpoints that names its checkpoint and sha256 names a file there with that hash."""
    import hashlib

    import avln

    folder = Path(avln.__file__).parent / "checkpoints"
    cards = sorted(folder.glob("*.json"))
    assert cards
    for card in cards:
        doc = json.loads(card.read_text())
        assert isinstance(doc, dict), card
        if "sha256" in doc and "file" in doc:
            assert hashlib.sha256((folder / doc["file"]).read_bytes()).hexdigest() == doc["sha256"], card


# ------------------------------------------------------------------ chosen-setting files (avln eval --chosen)


def _valid_params():
    from avln.evaluation import FIDELITIES
    from avln.mechanisms.lsh import PRESETS

    return st.fixed_dictionaries({}, optional={
        "k": st.integers(0, 36), "kext_mode": st.just("index"), "aggressiveness": st.floats(0, 1),
        "lsh_cache": st.sampled_from(sorted(PRESETS)), "lsh_threshold": st.none() | st.floats(0, 1),
        "lsh_metric": st.none(), "lsh_bits": st.none() | st.integers(1, 64), "mue_threshold": st.floats(0, 1),
        "tome_r": st.integers(0, 16), "fidelity": st.sampled_from(FIDELITIES)})


@st.composite
def chosen_file(draw, sha: str) -> dict:
    """A calibration report's protocol entry as :func:`avln.protocol.chosen_record` writes it (the agent ``custom``
    with the checkpoint of SHA-256 ``sha``), chosen on a split of another world."""
    import avln

    return {"protocol": {
        "format": "avln-chosen", "version": 1, "avln_version": avln.__version__,
        "searched": {"world": "worlds/calib", "dataset": "r2r", "split": draw(st.sampled_from(["val_seen", "cal"])),
                     "role": "calibration", "world_fingerprint": draw(st.none() | st.text("0123456789abcdef", min_size=8)),
                     "split_fingerprint": draw(st.none() | st.text("0123456789abcdef", min_size=8))},
        "agent": {"agent": "custom", "checkpoint": "ckpt.pt", "checkpoint_sha256": sha, "agent_options": {}},
        "grid": {"k": draw(st.lists(st.integers(0, 36), max_size=3)), "max_sr_drop": 0.05},
        "setting": {"label": draw(st.text(max_size=8)),
                    "method": draw(st.sampled_from(["base", "kext", "kext+thresholds", "all", "kext+lsh", "mue", "tome"])),
                    "params": draw(_valid_params())}},
        "frontier": []}


def _chosen_setup(tmp: str) -> tuple[Path, Path, str]:
    """(a world with a val_unseen file to report on, an agent checkpoint, its SHA-256) in ``tmp``."""
    import hashlib

    world = Path(tmp, "world")
    (world / "r2r").mkdir(parents=True)
    (world / "r2r" / "R2R_val_unseen.json").write_text("[]")
    ckpt = Path(tmp, "ckpt.pt")
    ckpt.write_bytes(b"weights")
    return world, ckpt, hashlib.sha256(b"weights").hexdigest()


def _eval_chosen(path: Path, world: Path, ckpt: Path):
    from avln.protocol import chosen_for_eval

    return chosen_for_eval(path, world, "r2r", "val_unseen", "custom", str(ckpt))


@fuzz(60)
@hypothesis_given(data=st.data())
def test_valid_chosen_setting_files_run_their_setting(scratch, data):
    from dataclasses import asdict

    from avln.evaluation import MethodParams

    with fresh(scratch) as tmp:
        world, ckpt, sha = _chosen_setup(tmp)
        doc = data.draw(chosen_file(sha))
        given("chosen setting", "valid")
        path = Path(tmp, "C.json")
        path.write_text(json.dumps(doc))
        chosen = _eval_chosen(path, world, ckpt)
    setting = doc["protocol"]["setting"]
    assert chosen.method == setting["method"]
    assert asdict(chosen.params) == {**asdict(MethodParams()), **setting["params"]}
    assert {k: v for k, v in chosen.source.items() if k not in ("file", "sha256")} == doc["protocol"]


#: protocol key -> values that are wrong there
CHOSEN_BAD = {
    "format": st.sampled_from(["avln-chosen/2", None, 1]), "version": st.sampled_from([2, 0, "1", True, None, 1.0]),
    "searched": st.sampled_from([None, "x", [], 1]), "agent": st.sampled_from(["x", [], 1]),
    "setting": st.sampled_from([None, "x", [], {}, {"method": 5, "params": {}}, {"params": {}}, {"method": "kext"},
                                {"method": "kext", "params": []}, {"method": "warp", "params": {}},
                                {"method": "", "params": {}}, {"method": "mue+thresholds", "params": {}}]),
}
#: MethodParams field -> values that are wrong there
PARAMS_BAD = {"k": ["4", 1.5, True, -1, None], "aggressiveness": ["x", math.nan, math.inf, None, [0.1]],
              "lsh_threshold": ["0.5", math.nan, True], "lsh_bits": [2.5, -3, "8"], "tome_r": [-1, 1.5, "4"],
              "fidelity": [3, None, ["avln"]], "kext_mode": [0, None], "no_such_knob": [1]}


@st.composite
def broken_chosen(draw, tmp: str, sha: str) -> bytes:
    doc = draw(chosen_file(sha))
    proto = doc["protocol"]
    how = draw(st.sampled_from(["file", "protocol", "drop", "bad", "bad", "param", "param", "agent", "same split"]))
    if how == "file":
        return draw(broken_bytes(json.dumps(doc).encode()))
    if how == "protocol":
        doc = draw(st.sampled_from([{}, {"protocol": None}, {"protocol": "avln-chosen"}, {"frontier": []}]))
    elif how == "drop":
        del proto[draw(st.sampled_from(["format", "version", "searched", "setting"]))]
    elif how == "bad":
        key = draw(st.sampled_from(sorted(CHOSEN_BAD)))
        proto[key] = draw(CHOSEN_BAD[key])
    elif how == "param":
        key = draw(st.sampled_from(sorted(PARAMS_BAD)))
        proto["setting"]["params"][key] = draw(st.sampled_from(PARAMS_BAD[key]))
    elif how == "agent":  # chosen for other weights
        proto["agent"]["checkpoint_sha256"] = draw(st.sampled_from([None, "0" * 64, sha[:12]]))
    else:  # chosen on the very file this run reports on
        from avln.protocol import split_fingerprint

        proto["searched"]["split_fingerprint"] = split_fingerprint(Path(tmp, "world"), "r2r", "val_unseen")
    return json.dumps(doc).encode()


@fuzz(120)
@hypothesis_given(data=st.data())
def test_malformed_chosen_setting_files_are_refused(scratch, data):
    with fresh(scratch) as tmp:
        world, ckpt, sha = _chosen_setup(tmp)
        path = Path(tmp, "C.json")
        path.write_bytes(data.draw(broken_chosen(tmp, sha)))
        given("chosen setting", "malformed")
        refused(lambda: _eval_chosen(path, world, ckpt), path)
