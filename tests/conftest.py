"""Session fixtures: one tiny world and its untrained checkpoints, built once for all test files through
tests/tiny_setup.py. They are shared, so they are read-only: a test that writes into its world (object
sidecars, generated tasks) takes ``tiny_world_copy``; the session ends in an error if a test changed the
shared world or a shared checkpoint's folder."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import pytest

from tiny_setup import (build_few_paths_world, build_tiny_world, copy_world, need_rendering, one_torch_thread,
                        tree_digest, untrained_checkpoint, walks)

try:  # MuJoCo fixes its GL backend when imported: choose it as avln does (MUJOCO_GL: egl, else osmesa) before a
    # test module's importorskip("mujoco") imports it with none, which would leave this process unable to render
    import avln.world.render  # noqa: F401
except ModuleNotFoundError as exc:
    if exc.name != "mujoco":
        raise


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for the module's tests (:func:`tiny_setup.one_torch_thread`)."""
    with one_torch_thread():
        yield


@pytest.fixture(scope="session")
def _read_only():
    """``keep(path)``: ``path`` (a file: its folder) must be unchanged when the session ends."""
    kept: dict[Path, str] = {}

    def keep(path: Path) -> Path:
        folder = path if path.is_dir() else path.parent
        kept[folder] = tree_digest(folder)
        return path

    yield keep
    changed = [str(folder) for folder, digest in kept.items() if tree_digest(folder) != digest]
    assert not changed, f"tests wrote into shared fixtures {changed}: a test that writes takes a copy"


@pytest.fixture(scope="session")
def tiny_world(_read_only, tmp_path_factory) -> Path:
    """The tiny world (preset "tiny", seed 5: 3 houses, 32 px panoramas); read-only."""
    pytest.importorskip("mujoco")
    return _read_only(build_tiny_world(tmp_path_factory.mktemp("tiny_world")))


@pytest.fixture(scope="session")
def continuous_world(_read_only, tmp_path_factory) -> Path:
    """The continuous-environment tests' world (:func:`tiny_setup.build_few_paths_world`); skips where
    nothing can be rendered; read-only."""
    need_rendering()
    path = tmp_path_factory.mktemp("continuous_world")
    return _read_only(build_few_paths_world(path))  # where rendering works, a failed build is a failure


@pytest.fixture(scope="module")
def tiny_world_copy(tiny_world, tmp_path_factory) -> Path:
    """A copy of the tiny world for one test module, which may write into it (the module's tests share it,
    as they would a world the module built)."""
    return copy_world(tiny_world, tmp_path_factory.mktemp("tiny_world_copy"))


@pytest.fixture(scope="session")
def tiny_checkpoint(_read_only, tiny_world, tmp_path_factory) -> Path:
    """An untrained reference agent (tiny ViT, agent seed 0); read-only."""
    return _read_only(untrained_checkpoint(tiny_world, tmp_path_factory.mktemp("tiny_ckpt") / "ref.pt"))


@pytest.fixture(scope="session")
def walking_checkpoints(_read_only, tiny_world, tmp_path_factory) -> Callable[[int], Path]:
    """``walking_checkpoints(limit)``: an untrained reference agent that walks (:func:`tiny_setup.walks`) on
    val_seen's first ``limit`` instructions, built once per ``limit``; read-only."""
    built: dict[int, Path] = {}

    def walking(limit: int) -> Path:
        if limit not in built:
            path = tmp_path_factory.mktemp(f"walking_ckpt_{limit}") / "ref.pt"
            built[limit] = _read_only(untrained_checkpoint(tiny_world, path, limit=limit, accept=walks))
        return built[limit]

    return walking


@pytest.fixture(scope="session")
def walking_checkpoint(walking_checkpoints) -> Path:
    """The agent that walks on val_seen's first 4 instructions (the evaluation, resume and device tests')."""
    return walking_checkpoints(4)
