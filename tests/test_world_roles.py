"""The decision protocol's worlds: ``calib`` and ``test`` share no house (seed or scan name) with any other
preset or with each other, ``test`` is sized for >= 2500 report instructions, and every preset's splits have
a role."""

import pytest

from avln.world.build import PRESETS, ROLES, SPLIT_ROLES, WorldConfig

PROTOCOL = ("calib", "test")


def _houses(name: str) -> tuple[set[int], set[str]]:
    cfg = WorldConfig.from_preset(name)
    train, unseen = cfg.scans()
    n = len(train) + len(unseen)
    return {cfg.house_seed(i) for i in range(n)}, set(train + unseen)


@pytest.mark.parametrize("name", PROTOCOL)
def test_protocol_worlds_share_no_house_with_any_other_preset(name):
    seeds, scans = _houses(name)
    assert len(seeds) == len(scans) == WorldConfig.from_preset(name).val_unseen_houses
    for other in PRESETS:
        if other == name:
            continue
        other_seeds, other_scans = _houses(other)
        assert not seeds & other_seeds, (name, other)
        assert not scans & other_scans, (name, other)


def test_the_report_world_has_no_train_houses_and_enough_instructions():
    cfg = WorldConfig.from_preset("test")
    train, unseen = cfg.scans()
    assert train == [] and len(unseen) == 64
    # three instructions per path (avln.world.instructions.instructions_for), every path kept on these houses
    assert len(unseen) * cfg.val_unseen_paths * 3 >= 2500
    assert SPLIT_ROLES["test"] == {"val_unseen": "report"} and SPLIT_ROLES["calib"] == {"val_unseen": "calibration"}


def test_every_preset_names_its_splits_roles():
    assert set(SPLIT_ROLES) == set(PRESETS)
    for roles in SPLIT_ROLES.values():
        assert set(roles.values()) <= set(ROLES)
    # only the report world reports; nothing else may be searched and reported on as if it were clean
    assert [n for n, r in SPLIT_ROLES.items() if "report" in r.values()] == ["test"]


def test_with_houses_keeps_a_protocol_world_held_out():
    assert WorldConfig.from_preset("test").with_houses(3).scans() == ([], ["test00", "test01", "test02"])
    assert WorldConfig.from_preset("default").with_houses(4).scans() == (["house00", "house01", "house02"], ["house03"])
