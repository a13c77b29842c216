"""The embedded world: procedural MuJoCo houses with MP3D-style graphs, panoramas and R2R tasks.

Heavy modules (MuJoCo, h5py) load only when their names are used.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "WorldConfig": "build",
    "build_world": "build",
    "PRESETS": "build",
    "PanoramaStore": "store",
    "Scene": "render",
    "render_panorama": "render",
    "House": "house",
    "generate_house": "house",
    "load_house": "house",
    "ContinuousEnv": "continuous",
    "ROOM_TYPES": "furniture",
    "OBJECT_CATEGORIES": "furniture",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
