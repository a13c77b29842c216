"""HAMT/DUET view-feature files: export avln's adaptive features in their layout, read theirs, compare two.

HAMT and DUET precompute one HDF5 file of view features and their agents read it: one dataset per
viewpoint, named ``<scan>_<viewpoint>``, a (36, D) float array of the ViT's CLS features in the
Matterport view order (index = elevation row * 12 + heading step, rows -30 / 0 / +30 degrees), read as
``f[key][...][:, :image_feat_size].astype(np.float32)``. This module speaks that layout both ways:

* :func:`export_features` writes, per viewpoint, exactly what the adaptive encoder delivers through
  ``avln eval``'s observer (:class:`avln.episodes.EncoderObserver`): zero rows for views k-extension masks,
  exit-layer features (after the final norm) for views that left early. k-extension and the rank
  thresholds depend only on the viewpoint's navigable set (and MuE exits on its pixels), so a file holds
  them exactly and an unmodified HAMT/DUET evaluation reading it measures them. The LSH cache depends on
  what the episode saw before, so it cannot be written per viewpoint and is refused.
* :class:`HDF5Features` is a :class:`avln.interfaces.FeatureSource` over such a file (avln's own exports
  or HAMT's), so ``avln eval --features FILE`` runs any agent on it for the methods that need no re-encoding
  (base and k-extension in any mode); :func:`features_factory` is the agent factory behind that flag.
* :func:`diff_feature_files` compares two files view by view (cosine, max abs difference), as HAMT users
  check features across timm or torch versions.

Compute cannot travel inside a HAMT file, so an export writes it to a sidecar JSON
(:func:`sidecar_path`): GMACs and view counts per viewpoint.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from .geometry import CAMERA_VFOV, NUM_VIEWS
from .errors import DataError, MissingDataError

if TYPE_CHECKING:
    from .distributed import Group
    from .interfaces import AgentBundle, AgentContext

Key = tuple[str, str]
#: ``avln_format`` attribute of the files avln writes (the layout itself is HAMT's; this says who wrote it)
FORMAT = "avln-hamt-features/1"
#: how many missing / extra keys an error message or a diff report names before it only counts
SHOW_KEYS = 10


def feature_key(scan: str, viewpoint: str) -> str:
    """The dataset name HAMT/DUET use for a viewpoint: ``<scan>_<viewpoint>``."""
    return f"{scan}_{viewpoint}"


def sidecar_path(path: str | Path) -> Path:
    """The compute sidecar of an exported file: ``features.hdf5`` -> ``features.hdf5.json``."""
    return Path(str(path) + ".json")


# ------------------------------------------------------------------ reading


def _open_h5(path: str | Path, what: str = "feature file"):
    """An HDF5 file opened read-only, or the user's error (missing, not HDF5)."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise MissingDataError(f"{what} not found: {path}")
    if not h5py.is_hdf5(path):
        raise DataError(f"{path}: not an HDF5 file (a HAMT/DUET feature file holds one (36, D) dataset per "
                        "viewpoint, named <scan>_<viewpoint>)")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise DataError(f"{path}: cannot read the HDF5 file ({exc})") from exc


def _layout(f, path: Path) -> tuple[list[str], int]:
    """Dataset names and the feature width D of a HAMT/DUET-layout file; every entry must be a floating
    (36, D) dataset of one common D >= 1. Only metadata is read, so this is quick on a full R2R file."""
    try:
        return _datasets(f, path)
    except (OSError, RuntimeError, KeyError) as exc:  # a damaged file's metadata (h5py raises these)
        raise DataError(f"{path}: cannot read the HDF5 file ({' '.join(str(exc).split())[:200]})") from exc


def _datasets(f, path: Path) -> tuple[list[str], int]:
    import h5py

    if {"features", "keys"} <= set(f.keys()) and getattr(f.get("features"), "ndim", 0) == 4:
        raise DataError(f"{path}: this is an avln feature bank (features (N, L, 36, D) + keys), not a HAMT/DUET "
                        "feature file; export one with `avln features export`")
    keys: list[str] = []
    widths: dict[int, str] = {}
    for name, obj in f.items():
        if not isinstance(obj, h5py.Dataset):
            raise DataError(f"{path}: entry {name!r} is a group; a HAMT/DUET feature file holds one (36, D) "
                            "dataset per viewpoint at its top level")
        if obj.ndim != 2 or obj.shape[0] != NUM_VIEWS or obj.shape[1] < 1:
            raise DataError(f"{path}: dataset {name!r} has shape {tuple(obj.shape)}, expected ({NUM_VIEWS}, D): "
                            "one row per view of the 36-view panorama")
        if obj.dtype.kind != "f":
            raise DataError(f"{path}: dataset {name!r} holds {obj.dtype}, expected floating-point features")
        widths.setdefault(int(obj.shape[1]), name)
        keys.append(name)
    if not keys:
        raise DataError(f"{path}: holds no feature datasets")
    if len(widths) > 1:
        shown = ", ".join(f"{w} ({k!r})" for w, k in sorted(widths.items()))
        raise DataError(f"{path}: datasets of different widths D: {shown}")
    return keys, next(iter(widths))


def _checked_attrs(f, path: Path, keys: list[str], width: int) -> dict[str, Any]:
    """The file's attributes as plain Python. A file avln wrote (``avln_format``) must be whole: of this
    format, with ``viewpoints`` and ``feature_dim`` matching what it holds (a file cut short or edited would
    otherwise be read as a smaller export). HAMT's files carry no attributes and need none."""
    try:
        attrs = {k: _attr_value(v) for k, v in f.attrs.items()}
    except (OSError, RuntimeError, TypeError) as exc:
        raise DataError(f"{path}: cannot read the file's attributes ({' '.join(str(exc).split())[:200]})") from exc
    if "avln_format" not in attrs:
        return attrs
    if attrs["avln_format"] != FORMAT:
        raise DataError(f"{path}: avln_format {str(attrs['avln_format'])[:40]!r} is not {FORMAT!r} (written by "
                        "another avln version?)")
    for name, holds in (("viewpoints", len(keys)), ("feature_dim", width)):
        if name not in attrs:
            raise DataError(f"{path}: an avln feature file without its {name!r} attribute")
        if attrs[name] != holds or isinstance(attrs[name], bool):
            raise DataError(f"{path}: attribute {name!r} says {str(attrs[name])[:40]}, the file holds {holds}")
    return attrs


def _attr_value(v: Any) -> Any:
    """An HDF5 attribute as plain Python (JSON strings written by :func:`export_features` decoded)."""
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, str) and v[:1] in "{[":
        try:
            return json.loads(v)
        except ValueError:
            return v
    return v


class HDF5Features:
    """``features(scan, viewpoint) -> (36, D) float32`` from a HAMT/DUET-layout HDF5 file.

    ``columns`` keeps the first columns of every row, as HAMT's reader keeps ``image_feat_size`` (files
    written with ``--out_image_logits`` are 768 features + 1000 logits wide). ``dim``: the width the agent
    reads; a file of another width is refused when it is opened, not at the first step.
    """

    def __init__(self, path: str | Path, dim: int | None = None, columns: int | None = None):
        self.path = Path(path)
        self._f = _open_h5(self.path)
        keys, self.stored_width = _layout(self._f, self.path)
        self.keys = frozenset(keys)
        if columns is not None and not 1 <= columns <= self.stored_width:
            raise DataError(f"{self.path}: cannot keep the first {columns} columns of {self.stored_width}-wide features")
        self.columns = columns
        self.dim = columns or self.stored_width
        if dim is not None and dim != self.dim:
            hint = (f"; keep the first {dim} columns with --features-columns {dim} (HAMT files saved with image "
                    "logits are features + 1000 logits wide)" if dim < self.stored_width else "")
            raise DataError(f"{self.path}: features are {self.dim} wide, the agent reads {dim}-wide features{hint}")
        self.attrs = _checked_attrs(self._f, self.path, keys, self.stored_width)

    def __call__(self, scan: str, viewpoint: str) -> np.ndarray:
        """The viewpoint's (36, D) features; a dataset that cannot be read (a file cut short) or holds NaN or
        infinite values is refused, naming it (never handed to the agent)."""
        key = feature_key(scan, viewpoint)
        if key not in self.keys:
            raise DataError(f"{self.path}: no features for viewpoint {viewpoint!r} of scan {scan!r} (key {key!r})")
        try:
            rows = self._f[key][...]
        except (OSError, RuntimeError) as exc:
            raise DataError(f"{self.path}: dataset {key!r} cannot be read ({' '.join(str(exc).split())[:200]})") from exc
        out = np.ascontiguousarray(rows[:, : self.dim], dtype=np.float32)
        bad = out.size - int(np.isfinite(out).sum())
        if bad:
            raise DataError(f"{self.path}: dataset {key!r} holds {bad} NaN or infinite value(s)")
        return out

    def __contains__(self, key: Key) -> bool:
        return feature_key(*key) in self.keys

    def __len__(self) -> int:
        return len(self.keys)

    def missing(self, keys: Iterable[Key]) -> list[str]:
        """Dataset names of ``keys`` (scan, viewpoint) that the file does not hold, in order."""
        return [feature_key(*k) for k in dict.fromkeys(keys) if feature_key(*k) not in self.keys]

    def require(self, keys: Iterable[Key], why: str = "") -> None:
        """Refuse a file that lacks any of ``keys`` before anything runs (instead of at some later step)."""
        missing = self.missing(keys)
        if missing:
            shown = ", ".join(missing[:SHOW_KEYS]) + (" ..." if len(missing) > SHOW_KEYS else "")
            raise DataError(f"{self.path}: {len(missing)} viewpoint(s) {why}have no features: {shown}")

    def close(self) -> None:
        self._f.close()


def scan_viewpoints(connectivity: str | Path, scans: Iterable[str]) -> list[Key]:
    """Every (scan, viewpoint) of ``scans``' navigation graphs (included viewpoints, file order): what an
    agent may reach, so what a feature file must hold to evaluate episodes in those scans."""
    from .graph import load_graph

    return [(s, vp) for s in dict.fromkeys(scans) for vp in load_graph(connectivity, s).viewpoints]


# ------------------------------------------------------------------ import: the agent factory of --features


#: ``--agent-option`` keys :func:`features_factory` consumes; every other option goes to the inner agent
OPTION_FILE, OPTION_AGENT, OPTION_COLUMNS = "features", "features_agent", "features_columns"
#: ``--cost-model``: what a kept view costs when the file records no backbone (:data:`avln.compute.COST_MODELS`)
OPTION_COST_MODEL = "features_cost_model"


def features_factory(ctx: "AgentContext") -> "AgentBundle":
    """The agent factory behind ``avln eval --features FILE``: the agent ``features_agent`` names (default
    ``reference``), fed from a HAMT/DUET feature file instead of its backbone.

    It goes through the harness's own precomputed-features path (``AgentBundle(features=...)``), so
    k-extension masks the file's rows as it masks any feature source and exits / the cache are refused.
    The file's width must be the one the inner agent's backbone produces."""
    from .agents import load_agent
    from .interfaces import AgentBundle, AgentContext

    options = dict(ctx.options)
    path = options.pop(OPTION_FILE, None)
    if not path:
        raise DataError(f"{__name__}:features_factory needs --agent-option {OPTION_FILE}=FILE.hdf5")
    inner_spec = options.pop(OPTION_AGENT, "reference") or "reference"
    columns = options.pop(OPTION_COLUMNS, None)
    cost_name = options.pop(OPTION_COST_MODEL, None) or None
    try:
        columns = int(columns) if columns not in (None, "") else None
    except ValueError:
        raise DataError(f"--features-columns must be an integer, got {columns!r}") from None
    inner = load_agent(inner_spec, AgentContext(ctx.world_dir, ctx.checkpoint, ctx.image_size, options,
                                                device=getattr(ctx, "device", "cpu")))
    dim = inner.backbone.embed_dim if inner.backbone is not None else None
    source = HDF5Features(path, dim=dim, columns=columns)
    source.cost_name, source.cost = feature_cost(source.attrs, cost_name, path)
    meta = {**inner.meta, "features_file": str(path), "features_agent": inner_spec, "features_dim": source.dim,
            "features_cost_model": source.cost_name,
            "features_attrs": {k: source.attrs[k] for k in ("method", "weights_sha256", "avln_format")
                               if k in source.attrs}}
    return AgentBundle(inner.agent, features=source, meta=meta)


def feature_cost(attrs: dict, name: str | None, path) -> tuple[str | None, "ViTCost | None"]:
    """(name, cost model) pricing a file's kept views: the backbone its provenance records
    (:func:`avln.compute.recorded_cost_model`), else ``--cost-model``; (None, None) with neither (0 GMACs)."""
    from .compute import named_cost_model, recorded_cost_model

    recorded = recorded_cost_model(attrs)
    if recorded is not None:
        if name is not None and name != recorded[0]:
            raise DataError(f"{path}: the file records its backbone's cost ({recorded[0]}); --cost-model {name} "
                            "would price another backbone: drop --cost-model")
        return recorded
    return (None, None) if name is None else (name, named_cost_model(name))


def import_spec() -> str:
    """``--agent`` value of :func:`features_factory`."""
    return f"{__name__}:features_factory"


def refuse_reencoding_methods(methods: Iterable[str]) -> None:
    """What an imported file cannot give: early exits need every block's states and the cache needs pixels."""
    from .evaluation import method_mechanisms

    for m in methods:
        needs = method_mechanisms(m) & {"thresholds", "mue", "lsh"}
        if not needs:
            continue
        reasons = []
        if needs - {"lsh"}:
            reasons.append("early exit (thresholds, mue) needs each view's per-layer states")
        if "lsh" in needs:
            reasons.append("the LSH cache needs the views' pixels and the episode's history")
        raise DataError(f"--features: method {m!r} cannot run on a feature file: {' and '.join(reasons)}; only base "
                        "and kext (any --k, --kext-mode index/angular/random) apply. Export an exit method with "
                        "`avln features export --method ...` and evaluate that file with --methods base, or run "
                        "the backbone (drop --features)")


def imported_agent(agent: str, options: Mapping[str, str], path: str, columns: int | None,
                   methods: Iterable[str], cost_model: str | None = None) -> tuple[str, dict[str, str]]:
    """``--agent`` and ``--agent-option``s of ``avln eval --features FILE``: :func:`features_factory` around
    the agent the user named (methods a file cannot give are refused first)."""
    refuse_reencoding_methods(methods)
    options = {**options, OPTION_FILE: str(path), OPTION_AGENT: agent}
    if columns is not None:
        options[OPTION_COLUMNS] = str(columns)
    if cost_model is not None:
        options[OPTION_COST_MODEL] = cost_model
    return import_spec(), options


def refuse_eval_options(args) -> None:
    """``avln eval`` options that cannot go with ``--features``, refused before anything loads."""
    if args.continuous:
        raise DataError("--features feeds the discrete agent; continuous VLN encodes the SGM's views online")
    if args.corruption or args.denoise:
        raise DataError("--features: corruptions and denoisers act on pixels; a feature file has none")
    if args.source == "world" and not (Path(args.world) / "panoramas").is_dir():
        raise DataError(f"--features: {args.world} has no panorama store, and avln eval still opens a panorama source "
                        "(it reads one panorama for the agent's image size): use --source mattersim or habitat, or an "
                        "embedded world (see docs/INTEROP.md)")


def require_episode_viewpoints(evaluator) -> None:
    """Every viewpoint of the scans an evaluation's episodes are in must be in its feature file: an agent
    may reach any of them, and a missing one should stop the run before the first episode, not mid-way."""
    keys = scan_viewpoints(evaluator.connectivity, (it.scan for it in evaluator.items))
    evaluator.bundle.features.require(keys, "the episodes may reach ")


# ------------------------------------------------------------------ export


@dataclass(frozen=True)
class Preprocessing:
    """How views became the backbone's input, recorded in the file (HAMT's features depend on it)."""

    view_size: tuple[int, int]  # (H, W) the panorama source delivered
    input_size: tuple[int, int]  # (H, W) fed to the backbone
    resize: str = "none"  # how view_size became input_size
    mean: tuple[float, ...] | None = None  # normalisation; None with a custom preprocess
    std: tuple[float, ...] | None = None
    custom: str | None = None  # qualified name of an agent's own preprocess
    channels: str = "RGB"


@dataclass
class ExportSummary:
    """What :func:`export_features` wrote."""

    path: Path
    sidecar: Path
    viewpoints: int
    dim: int
    attrs: dict[str, Any]
    totals: dict[str, Any] = field(default_factory=dict)


def refuse_cache(method: str) -> None:
    """Export only what is a function of the viewpoint: the LSH cache is a function of the episode."""
    from .evaluation import method_mechanisms

    if "lsh" in method_mechanisms(method):
        raise DataError(f"method {method!r} uses the LSH cache, which reuses embeddings of views seen earlier in the "
                        "same episode: its features depend on the episode's history, not on the viewpoint, so no "
                        "per-viewpoint feature file can hold them. Evaluate it through the Agent interface "
                        "(`avln eval --agent package.module:factory --methods ...`); export base, kext, mue, "
                        "thresholds or their combinations without lsh")


def backbone_from_weights(path: str | Path, num_heads: int | None = None, trust: bool = False):
    """avln's early-exit ViT from ``--weights``: a timm ``VisionTransformer`` state dict (e.g.
    ``timm.create_model('vit_base_patch16_224', pretrained=True).state_dict()``), a HAMT-style checkpoint
    (wrapper prefixes stripped by :func:`avln.agent.checkpoint.load_hamt_vit`) or an avln reference
    checkpoint (its ``vit``); ``.pt`` or ``.safetensors``. The architecture is read off the weights; heads
    default to width / 64. A pickle that needs more than a weights-only load is refused unless ``trust``
    (:func:`avln.weights_io.load_torch_file`)."""
    import torch

    from .agent.checkpoint import load_hamt_vit
    from .weights_io import load_torch_file

    path = Path(path)
    state = load_torch_file(path, trust=trust, what="weights")
    if isinstance(state, Mapping) and isinstance(state.get("vit"), Mapping):
        state = state["vit"]  # an avln reference checkpoint
    if not isinstance(state, Mapping):
        raise DataError(f"{path}: expected a state dict (timm ViT layout), got {type(state).__name__}")
    try:
        state = {k: v.float() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in state.items()}
        return load_hamt_vit(state, num_heads=num_heads).eval()
    except (ValueError, KeyError, RuntimeError) as exc:  # no ViT weights, missing / unexpected keys, shapes
        raise DataError(f"{path}: not timm ViT weights avln can load: {' '.join(str(exc).split())[:300]}") from exc


#: viewpoints each rank of a distributed export encodes between two gathers at rank 0 (bounds the memory a
#: gather holds: 32 x 36 x 768 float32 = 3.5 MB per rank for ViT-B/16); ``AVLN_EXPORT_CHUNK`` overrides it
EXPORT_CHUNK = 32


def export_chunk() -> int:
    """Viewpoints per rank between two gathers of a distributed export (``AVLN_EXPORT_CHUNK``, >= 1)."""
    text = os.environ.get("AVLN_EXPORT_CHUNK", str(EXPORT_CHUNK))
    try:
        value = int(text)
    except ValueError:
        raise DataError(f"AVLN_EXPORT_CHUNK must be a positive integer, got {text!r}") from None
    if value < 1:
        raise DataError(f"AVLN_EXPORT_CHUNK must be a positive integer, got {text!r}")
    return value


def export_features(out: str | Path, backbone, panorama: Callable[[str, str], np.ndarray],
                    connectivity: str | Path, keys: Sequence[Key], method: str, params=None,
                    preprocess: Callable | None = None, preprocessing: Preprocessing | None = None,
                    provenance: Mapping[str, Any] | None = None, progress: bool = True,
                    group: "Group | None" = None, resume: bool = False) -> ExportSummary | None:
    """Encode every (scan, viewpoint) of ``keys`` with ``method`` and write a HAMT/DUET-layout file.

    The features are what ``avln eval`` hands an agent at that viewpoint: the same encoder
    (:class:`~avln.encoder.AdaptivePanoramaEncoder` with :func:`~avln.evaluation.method_config`) behind the
    same observer (:class:`~avln.episodes.EncoderObserver`, whose compute accounting fills the sidecar),
    on the navigable views of the same graphs (:class:`~avln.episodes.GraphEnv`). The encoder runs where
    ``backbone`` is (``backbone.to("cuda")`` for a GPU); the file records that device.

    Every viewpoint is appended to a progress log as it is encoded (:mod:`avln.export_log`); the HDF5
    file is written from that log once all are there (beside ``out``, then renamed, so a half-written
    export never looks finished; the sidecar atomically too) and the log removed. ``resume``: continue the
    log a killed export with the same settings left (refused if they differ), encoding only the
    viewpoints it lacks; the file equals an uninterrupted export's (bar ``created_utc``).

    ``group`` (:mod:`avln.distributed`, ``avln features export --procs N`` / torchrun): each rank encodes a
    contiguous block of the viewpoints still to do and sends its features to rank 0 every
    :func:`export_chunk` viewpoints (a collective, so no shared file system is needed across nodes); rank 0
    alone keeps the log and writes the file and the sidecar, with the one-process contents (a viewpoint's
    features depend on that viewpoint alone), and returns the summary; the other ranks return None.
    """
    import hashlib

    import h5py
    import torch
    from tqdm import tqdm

    from . import __version__
    from .bank import vit_fingerprint
    from .compute import cost_model as backbone_cost
    from .encoder import AdaptivePanoramaEncoder
    from .episodes import EncoderObserver, GraphEnv
    from .evaluation import MethodParams, method_config, relevant_params
    from .export_log import FeatureLog
    from .interfaces import EpisodeStart

    params = params or MethodParams()
    refuse_cache(method)
    config = method_config(method, params)
    if not keys:
        raise DataError("nothing to export: no viewpoints selected")
    names = [feature_key(s, v) for s, v in keys]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise DataError(f"two viewpoints map to the same key {dup!r}")
    encoder = AdaptivePanoramaEncoder(backbone, config, preprocess)
    observer = EncoderObserver(encoder, panorama, fidelity=False)
    env = GraphEnv(connectivity)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    # an export always runs avln's encoder (the reference fidelity is an evaluation mode), so fidelity is no setting here
    settings = {f: getattr(params, f) for f in relevant_params(method) if f != "fidelity"}
    if config.kext is not None:
        settings.update(kext_mode=config.kext.mode, kext_seed=config.kext.seed)
    attrs: dict[str, Any] = {
        "avln_format": FORMAT,
        "layout": f"one dataset per viewpoint named <scan>_<viewpoint>: ({NUM_VIEWS}, D) float32, view index = "
                  "elevation row * 12 + heading step (rows -30, 0, +30 degrees; heading clockwise from +y); "
                  "masked views are zero rows, exited views their exit-layer CLS feature after the final norm",
        "method": method,
        "method_config": config.name,
        "settings": json.dumps(settings),
        "mechanisms": json.dumps({"kext": None if config.kext is None else asdict(config.kext),
                                  "exit": None if config.exit is None else asdict(config.exit)}),
        "model": json.dumps({"class": type(backbone).__name__, "embed_dim": int(backbone.embed_dim),
                             "depth": int(backbone.depth)}),
        "weights_sha256": vit_fingerprint(backbone),
        # what one full pass of this backbone costs (avln.compute.ViTCost): how avln eval --features prices a view
        "cost_model": json.dumps(asdict(backbone_cost(backbone))),
        "device": encoder.device.type,  # cpu or cuda (the same on every rank)
        "torch_version": str(torch.__version__),
        "avln_version": __version__,
        "h5py_version": h5py.__version__,
        "numpy_version": np.__version__,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "compute_sidecar": sidecar_path(out).name,
    }
    if preprocessing is not None:
        attrs["preprocess"] = json.dumps(asdict(preprocessing))
    for k, v in (provenance or {}).items():
        attrs[k] = v if isinstance(v, (str, int, float)) else json.dumps(v)
    dim = int(backbone.embed_dim)
    h, w = (preprocessing.input_size if preprocessing is not None else (0, 0))

    def encode(scan: str, vp: str, name: str) -> tuple[str, np.ndarray, dict]:
        ep = env.reset(None, EpisodeStart(f"export:{name}", scan, vp, 0.0))
        observer.begin(ep)
        feats, cost = observer.observe(ep)
        observer.end(ep)
        feats = np.asarray(feats, dtype=np.float32)
        if feats.shape != (NUM_VIEWS, dim):
            raise ValueError(f"the encoder returned {feats.shape} for {name}, expected ({NUM_VIEWS}, {dim})")
        counts = np.bincount(np.asarray(cost.status), minlength=4)
        return name, feats, {
            "scan": scan, "viewpoint": vp, "GMACs": cost.macs_paper / 1e9, "GMACs_full": cost.macs_full / 1e9,
            "GMACs_vit_b16_equiv": cost.vitb16_macs_paper / 1e9,
            "views": {"full": int(counts[0]), "exited": int(counts[1]), "masked": int(counts[3])},
            "exit_layers": list(cost.exit_layers),
        }

    main = group is None or group.is_main
    # what the log's viewpoints depend on: everything the file records but its creation time, and the viewpoints
    log_settings = {"command": "avln features export", "file": out.name,
                    "attrs": {k: v for k, v in attrs.items() if k != "created_utc"},
                    "viewpoints_sha256": hashlib.sha256("\n".join(names).encode()).hexdigest()}
    log = FeatureLog(out, log_settings, resume=resume) if main else None
    done: dict[str, dict] = {}
    refused: str | None = None
    if main:
        try:
            done = log.open()
        except DataError as exc:  # told to every rank, so that none waits at a collective for rank 0
            refused = str(exc)
    if group is not None:
        done_names, refused = group.all_gather_object((list(done), refused) if main else None)[0]
        done = done if main else dict.fromkeys(done_names)
    if refused is not None:
        raise DataError(refused)
    todo = [(key, name) for key, name in zip(keys, names) if name not in done]

    def encoded() -> Iterator[list[tuple[str, np.ndarray, dict]]]:
        """Batches of encoded viewpoints, on the main rank (the others encode their share, send, and get [])."""
        if group is None:
            for (scan, vp), name in todo:
                yield [encode(scan, vp, name)]
            return
        mine, chunk = group.shard(todo), export_chunk()
        rounds = max(math.ceil((hi - lo) / chunk) for lo, hi in (group.bounds(len(todo), r)
                                                                          for r in range(group.world)))
        for i in range(rounds):
            batch = [encode(scan, vp, name) for (scan, vp), name in mine[i * chunk:(i + 1) * chunk]]
            parts = group.all_gather_object(batch)
            yield [x for part in parts for x in part] if group.is_main else []

    try:
        bar = tqdm(total=len(keys), initial=len(keys) - len(todo), desc=f"features ({method})", unit="vp",
                   disable=not (progress and main), dynamic_ncols=True)
        for batch in encoded():
            for name, feats, entry in batch:
                log.append(name, feats, entry)
            bar.update(len(batch))
        bar.close()
        if not main:
            return None
        per_vp: dict[str, dict] = {}
        with h5py.File(tmp, "w") as f:
            for name, feats, entry in log.rows(names):  # the keys' order, however the ranks sent them
                ds = f.create_dataset(name, data=feats)
                # HAMT's precompute writes these per-viewpoint attributes too; scanId / viewpointId also
                # undo the key's ambiguity when ids contain underscores
                ds.attrs.update(scanId=entry["scan"], viewpointId=entry["viewpoint"], image_w=w, image_h=h,
                                vfov=round(math.degrees(CAMERA_VFOV)))
                per_vp[name] = entry
            f.attrs["viewpoints"] = len(keys)
            f.attrs["feature_dim"] = dim
            for k, v in attrs.items():  # plain str: h5py cannot store str subclasses (torch's TorchVersion)
                f.attrs[k] = str(v) if isinstance(v, str) else v
        os.replace(tmp, out)
    finally:
        if log is not None:
            log.close()  # kept: a killed or failed export resumes from it
        if main and tmp.exists():
            tmp.unlink()
    rows = list(per_vp.values())
    totals = {
        "viewpoints": len(rows),
        "GMACs_per_viewpoint": float(np.mean([r["GMACs"] for r in rows])),
        "GMACs_vit_b16_equiv_per_viewpoint": float(np.mean([r["GMACs_vit_b16_equiv"] for r in rows])),
        "GMACs_total": float(sum(r["GMACs"] for r in rows)),
        "views_per_viewpoint": {k: float(np.mean([r["views"][k] for r in rows])) for k in ("full", "exited", "masked")},
    }
    sidecar = sidecar_path(out)
    doc = {"file": out.name, "attrs": {k: _attr_value(v) for k, v in attrs.items()}, "totals": totals,
           "note": "compute of the adaptive encoder at each viewpoint (GMACs: thop's convention, avln.compute); a "
                   "HAMT/DUET run over the file reads these features without computing them",
           "viewpoints": per_vp}
    from .atomic import atomic_write_text

    atomic_write_text(sidecar, json.dumps(doc, indent=1))
    log.finish()  # the file and its sidecar are on disk: the progress log goes
    return ExportSummary(out, sidecar, len(rows), dim, attrs, totals)


# ------------------------------------------------------------------ diff


def view_cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cosine of two (36, D) arrays in float64; equal rows count as 1 (two zero rows too: a view
    both files masked), one zero row against a non-zero one as 0."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    dot = (a * b).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = dot / (na * nb)
    cos = np.where((na == 0) | (nb == 0), 0.0, cos)
    cos = np.where((a == b).all(1), 1.0, cos)  # equal rows (both zero included) are exactly 1, not 1 - 1e-16
    return np.clip(cos, -1.0, 1.0)


def diff_feature_files(path_a: str | Path, path_b: str | Path, columns: int | None = None,
                       progress: bool = False) -> dict:
    """Per-view comparison of two HAMT/DUET-layout files over their common keys.

    Returns min / median / mean cosine and the worst view, max and mean absolute difference, how many
    views are zero in exactly one file (masked on one side), keys only in one file, and the file
    attributes that differ (weights hash, torch version, method ...)."""
    from tqdm import tqdm

    files = [HDF5Features(p, columns=columns) for p in (path_a, path_b)]
    try:
        a, b = files
        if a.dim != b.dim:
            raise DataError(f"the files hold features of different widths ({a.dim} in {a.path}, {b.dim} in {b.path}); "
                            "compare the first N columns with --columns N")
        common = sorted(a.keys & b.keys)
        only_a, only_b = sorted(a.keys - b.keys), sorted(b.keys - a.keys)
        cos_all: list[np.ndarray] = []
        max_abs, sum_abs, n_vals, zero_mismatch, identical = 0.0, 0.0, 0, 0, 0
        worst = {"key": None, "view": None, "cosine": None}
        for key in tqdm(common, desc="diff", unit="vp", disable=not progress):
            x = a._f[key][...][:, : a.dim].astype(np.float64)
            y = b._f[key][...][:, : b.dim].astype(np.float64)
            d = np.abs(x - y)
            cos = view_cosines(x, y)
            cos_all.append(cos)
            max_abs = max(max_abs, float(d.max()))
            sum_abs += float(d.sum())
            n_vals += d.size
            zero_mismatch += int(((~x.any(1)) ^ (~y.any(1))).sum())
            identical += int(not d.any())
            j = int(cos.argmin())
            if worst["cosine"] is None or cos[j] < worst["cosine"]:
                worst = {"key": key, "view": j, "cosine": float(cos[j])}
        cos = np.concatenate(cos_all) if cos_all else np.zeros(0)
        attrs_differ = {k: [a.attrs.get(k), b.attrs.get(k)] for k in sorted(set(a.attrs) | set(b.attrs))
                        if k != "created_utc" and a.attrs.get(k) != b.attrs.get(k)}
        return {
            "a": str(a.path), "b": str(b.path), "dim": a.dim,
            "common_keys": len(common), "views": int(cos.size), "identical_keys": identical,
            "cosine": {"min": float(cos.min()) if cos.size else None,
                       "median": float(np.median(cos)) if cos.size else None,
                       "mean": float(cos.mean()) if cos.size else None,
                       "p01": float(np.percentile(cos, 1)) if cos.size else None},
            "worst": worst,
            "max_abs_diff": max_abs if n_vals else None,
            "mean_abs_diff": sum_abs / n_vals if n_vals else None,
            "zero_in_one_file_views": zero_mismatch,
            "only_in_a": len(only_a), "only_in_b": len(only_b),
            "only_in_a_keys": only_a[:SHOW_KEYS], "only_in_b_keys": only_b[:SHOW_KEYS],
            "attrs_differ": attrs_differ,
        }
    finally:
        for f in files:
            f.close()


def diff_text(report: dict) -> str:
    """The diff report as a few lines for a terminal."""
    c = report["cosine"]
    fmt = lambda v, spec=".6f": "-" if v is None else format(v, spec)
    lines = [
        f"A: {report['a']}",
        f"B: {report['b']}",
        f"common keys {report['common_keys']} ({report['identical_keys']} identical), views {report['views']}, D {report['dim']}",
        f"cosine min {fmt(c['min'])}  p01 {fmt(c['p01'])}  median {fmt(c['median'])}  mean {fmt(c['mean'])}",
        f"max abs diff {fmt(report['max_abs_diff'], '.3g')}  mean abs diff {fmt(report['mean_abs_diff'], '.3g')}",
        f"views zero in one file only: {report['zero_in_one_file_views']}",
    ]
    w = report["worst"]
    if w["key"] is not None:
        lines.append(f"worst view: {w['key']} view {w['view']} (cosine {w['cosine']:.6f})")
    for side in ("a", "b"):
        n = report[f"only_in_{side}"]
        if n:
            more = " ..." if n > len(report[f"only_in_{side}_keys"]) else ""
            lines.append(f"keys only in {side.upper()}: {n}: {', '.join(report[f'only_in_{side}_keys'])}{more}")
    for k, (va, vb) in report["attrs_differ"].items():
        lines.append(f"attribute {k}: A {va!r} | B {vb!r}")
    return "\n".join(lines)
