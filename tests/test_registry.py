"""avln.registry.Registry, and that every registry built on it refuses an unknown name with the one message."""

from __future__ import annotations

import pytest

from avln.graph import DataError
from avln.registry import Registry


def test_registry_reads_as_a_mapping_in_registration_order():
    r: Registry[int] = Registry("colour", {"red": 1, "green": 2})

    @r.register("blue")
    def blue() -> int:
        return 3

    assert r.names() == ("red", "green", "blue") and list(r) == ["red", "green", "blue"] and len(r) == 3
    assert r.get("green") == 2 and r["red"] == 1 and r.get("blue")() == 3 and r.check("red") == "red"
    assert "red" in r and "pink" not in r and ["red"] not in r  # an unhashable value is no name
    assert r.get("pink", None) is None and dict(r.items())["green"] == 2
    with pytest.raises(DataError, match=r"^unknown colour 'pink'; choose from red, green, blue$"):
        r.get("pink")
    with pytest.raises(DataError, match="unknown colour"):
        r.check(["red"])  # type: ignore[arg-type]
    with pytest.raises(KeyError):
        r["pink"]  # the mapping interface keeps KeyError
    with pytest.raises(ValueError, match="registered twice"):
        r.register("red", 4)
    hinted = Registry.of_names("agent", ("a", "b"), hint="or module:factory")
    assert hinted.get("a") == "a"
    assert str(hinted.unknown("z")) == "unknown agent 'z'; choose from a, b or module:factory"


def _bad(call):
    with pytest.raises(DataError) as exc:
        call()
    return str(exc.value)


def _call(module: str, func: str, *args, **kw):
    import importlib

    target = importlib.import_module(module)
    for part in func.split("."):
        target = getattr(target, part)
    return lambda: target(*args, **kw)


@pytest.mark.parametrize("kind, registry, call", [
    ("agent", "avln.agents:REGISTRY", _call("avln.agents", "resolve_factory", "nope")),
    ("task", "avln.tasks:TASKS", _call("avln.tasks", "task_for", "nope")),
    ("panorama source", "avln.sources:SOURCES", _call("avln.sources", "open_source", "nope", ".")),
    ("LSH cache design", "avln.mechanisms.lsh:PRESETS", _call("avln.mechanisms.lsh", "LSHConfig.preset", "nope")),
    ("model", "avln.models.vit:MODELS", _call("avln.models.vit", "create_model", "nope")),
    ("ResNet", "avln.models.resnet:RESNETS", _call("avln.models.resnet", "resnet", "nope")),
    ("corruption", "avln.robustness:CORRUPTIONS", _call("avln.robustness", "CorruptionConfig", "nope", 1)),
    ("denoiser", "avln.robustness:DENOISERS", _call("avln.robustness", "CorruptionConfig", "spatter", 1,
                                                    denoise="nope")),
    ("dataset", "avln.datasets:DATASETS", _call("avln.datasets", "load_dataset", "nope", "train", ".")),
    ("backend", "avln.backends:BACKENDS", _call("avln.backends", "apply_backend", None, "nope")),
    ("world preset", "avln.world.build:PRESETS", _call("avln.world.build", "WorldConfig.from_preset", "nope")),
    ("object task kind", "avln.world.object_tasks:KINDS", _call("avln.world.object_tasks", "generate", ".", "nope")),
    ("continuous method", "avln.continuous.evaluate:ALL_METHODS",
     _call("avln.continuous.evaluate", "evaluate_continuous", ".", methods=("base", "nope"))),
    ("denoiser", "avln.robustness:DENOISERS", _call("avln.robustness", "denoise", __import__("numpy").zeros(
        (32, 32, 3), "uint8"), "nope")),
    ("k-extension mode", "avln.mechanisms.kext:KEXT_MODES", _call("avln.mechanisms.kext", "kext_keep", [1], 2, "nope")),
    ("compute convention", "avln.compute:CONVENTIONS", _call("avln.compute", "CONVENTIONS.check", "nope")),
    ("search", "avln.calibrate:SEARCHES", _call("avln.calibrate", "SEARCHES.check", "nope")),
    ("resize mode", "avln.sources:RESIZE_MODES", _call("avln.sources", "ResizedPanoramas", None, 8, "nope")),
    ("cost model", "avln.compute:COST_MODELS", _call("avln.compute", "named_cost_model", "nope")),
    ("reference mode", "avln.reference_encoder:REFERENCE_MODES", _call("avln.reference_encoder", "ReferenceConfig",
                                                                       mode="nope")),
    ("chooser", "avln.continuous.choosers:CHOOSERS", lambda: __import__(
        "avln.continuous.choosers", fromlist=["CHOOSERS"]).CHOOSERS.get("nope")),
])
def test_every_registry_refuses_an_unknown_name_with_its_choices(kind, registry, call):
    import importlib

    module, _, attr = registry.partition(":")
    names = getattr(importlib.import_module(module), attr).names()
    hint = " or package.module:factory" if kind == "agent" else ""
    assert _bad(call) == f"unknown {kind} 'nope'; choose from {', '.join(names)}{hint}"
