"""Visual corruptions for the robustness study: behaviour, seeding, errors, and agreement with the
reference implementations (imagecorruptions, ImageMagick) when those optional packages are present."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest

from avln.robustness import (
    CORRUPTIONS,
    DENOISERS,
    CorruptionConfig,
    corrupt,
    corruption_figure,
    denoise,
    rng_for,
)

NAMES = ["speckle_noise", "defocus_blur", "motion_blur", "spatter", "low_lighting"]


def structured(h: int = 48, w: int = 48) -> np.ndarray:
    """Gradients in R and G, a checkerboard in B and a flat red block: edges, ramps and flat areas."""
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack(
        [xx / (w - 1) * 255, yy / (h - 1) * 255, np.where(((xx // 8) + (yy // 8)) % 2, 220, 40)], axis=-1
    )
    img[h // 4 : h // 2, w // 4 : 3 * w // 4] = [200, 60, 30]
    return img.astype(np.uint8)


@pytest.fixture(scope="module")
def img() -> np.ndarray:
    return structured()


@pytest.fixture(scope="module")
def batch(img: np.ndarray) -> np.ndarray:
    return np.stack([img, img[::-1], img[:, ::-1], img.transpose(1, 0, 2)])


def mae(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.float64) - b).mean())


def test_registry() -> None:
    assert list(CORRUPTIONS) == NAMES
    for c in CORRUPTIONS.values():
        assert len(c.params) == 5
    assert CORRUPTIONS["speckle_noise"].params == (0.15, 0.2, 0.35, 0.45, 0.6)
    assert CORRUPTIONS["low_lighting"].params == (0.1, 0.2, 0.3, 0.4, 0.5)
    assert CORRUPTIONS["defocus_blur"].params[0] == (3, 0.1)
    assert CORRUPTIONS["motion_blur"].params[-1] == (20, 15)


@pytest.mark.parametrize("name", NAMES)
def test_changes_image_keeps_shape_and_dtype(name: str, img: np.ndarray, batch: np.ndarray) -> None:
    before = batch.copy()
    for sev in (1, 5):
        one = corrupt(img, name, sev, seed=3)
        assert one.shape == img.shape and one.dtype == np.uint8
        assert mae(one, img) > 0.5
        many = corrupt(batch, name, sev, seed=3)
        assert many.shape == batch.shape and many.dtype == np.uint8
        assert all(mae(many[i], batch[i]) > 0.5 for i in range(len(batch)))
    np.testing.assert_array_equal(batch, before)  # input untouched


@pytest.mark.parametrize("name", NAMES)
def test_deterministic_under_seed(name: str, batch: np.ndarray) -> None:
    a = corrupt(batch, name, 3, seed=11, keys=(5, "ep_2"))
    b = corrupt(batch, name, 3, seed=11, keys=(5, "ep_2"))
    np.testing.assert_array_equal(a, b)
    if CORRUPTIONS[name].random:
        assert not np.array_equal(a, corrupt(batch, name, 3, seed=12, keys=(5, "ep_2")))
        assert not np.array_equal(a, corrupt(batch, name, 3, seed=11, keys=(6, "ep_2")))


@pytest.mark.parametrize("name", ["speckle_noise", "motion_blur", "spatter"])
def test_view_streams_are_independent_of_the_batch(name: str, batch: np.ndarray) -> None:
    # view i of a batch uses rng_for(seed, *keys, i): the same as corrupting it alone with that stream
    out = corrupt(batch, name, 4, seed=7, keys=(2, 9))
    for i in range(len(batch)):
        np.testing.assert_array_equal(out[i], corrupt(batch[i], name, 4, seed=rng_for(7, 2, 9, i)))
    np.testing.assert_array_equal(out[1:3], corrupt(batch, name, 4, seed=7, keys=(2, 9))[1:3])
    # distinct views get distinct noise even when the images are equal
    same = corrupt(np.stack([batch[0], batch[0]]), name, 4, seed=7)
    assert not np.array_equal(same[0], same[1])


def test_rng_for() -> None:
    draw = lambda *k: rng_for(*k).integers(0, 2**31, size=4).tolist()  # noqa: E731
    assert draw(1, "ep", 3, 0) == draw(1, "ep", 3, 0)
    assert len({tuple(draw(1, *k)) for k in [("ep", 3, 0), ("ep", 3, 1), ("ep", 4, 0), ("fp", 3, 0), ()]}) == 5
    assert draw(1, 3) != draw(1, "3") and draw(1, 3) != draw(2, 3)
    for bad in (-1, 1.5, None, True):
        with pytest.raises(ValueError):
            rng_for(bad)
        with pytest.raises(ValueError):
            rng_for(0, bad)


@pytest.mark.parametrize("name", NAMES)
def test_damage_grows_with_severity(name: str, batch: np.ndarray) -> None:
    # Mean absolute change over a 4-view batch. For speckle, blurs and low lighting a fixed seed makes
    # it grow per pixel or per view; spatter's drops are random, so the batch mean is the fair measure
    # (coverage grows with severity: water at 1-3, opaque mud at 4-5).
    damage = [mae(corrupt(batch, name, s, seed=0), batch) for s in range(1, 6)]
    assert all(np.diff(damage) >= 0), damage
    assert damage[4] > 1.5 * damage[0], damage


def test_low_lighting_is_hsv_value_shift(img: np.ndarray) -> None:
    from matplotlib.colors import hsv_to_rgb, rgb_to_hsv

    for sev, c in enumerate(CORRUPTIONS["low_lighting"].params, start=1):
        hsv = rgb_to_hsv(img / 255.0)
        hsv[..., 2] = np.clip(hsv[..., 2] - c, 0, 1)
        expected = np.rint(hsv_to_rgb(hsv) * 255)
        assert np.abs(corrupt(img, "low_lighting", sev).astype(float) - expected).max() <= 1


def test_blurs_on_flat_images() -> None:
    # Motion taps sum to one with clamped borders: a flat view stays flat, even when the streak
    # (41 px at severity 5) is longer than the 32-px view. The published defocus kernels sum to one
    # up to severity 3 and to 1.013 / 1.011 at 4 / 5 (reflected anti-aliasing), brightening ~1%.
    flat = np.full((2, 32, 32, 3), [90, 140, 200], dtype=np.uint8)
    for sev in range(1, 6):
        np.testing.assert_array_equal(corrupt(flat, "motion_blur", sev, seed=1), flat)
    for sev, gain in zip(range(1, 6), (1.0, 1.0, 1.0, 1.013, 1.011)):
        out = corrupt(flat, "defocus_blur", sev).astype(float)
        assert np.abs(out - flat * gain).max() <= 1, sev


def test_spatter_water_adds_mud_covers(batch: np.ndarray) -> None:
    for sev in (1, 2, 3):  # water drops are added light: nothing gets darker
        assert (corrupt(batch, "spatter", sev, seed=2) >= batch).all()
    out = corrupt(batch, "spatter", 5, seed=2)
    hit = np.any(out != batch, axis=-1)
    assert hit.mean() > 0.05
    mud = np.array([63, 42, 20])
    closer = np.abs(out[hit].astype(float) - mud).sum(-1) <= np.abs(batch[hit].astype(float) - mud).sum(-1)
    assert closer.mean() > 0.95


def test_denoise_reduces_speckle_error(batch: np.ndarray) -> None:
    for sev in (3, 5):
        noisy = corrupt(batch, "speckle_noise", sev, seed=4)
        cleaned = denoise(noisy, "median5")
        assert cleaned.shape == noisy.shape and cleaned.dtype == np.uint8
        assert mae(cleaned, batch) < 0.7 * mae(noisy, batch)
    np.testing.assert_array_equal(denoise(batch[0]), denoise(batch)[0])
    assert list(DENOISERS) == ["median5"]


def test_config_apply(batch: np.ndarray) -> None:
    cfg = CorruptionConfig("speckle_noise", 4, seed=9, denoise="median5")
    assert cfg.label == "speckle_noise-s4+median5"
    expected = denoise(corrupt(batch, "speckle_noise", 4, 9, keys=("ep", 3)), "median5")
    np.testing.assert_array_equal(cfg.apply(batch, "ep", 3), expected)
    plain = CorruptionConfig("defocus_blur", 2)
    assert plain.label == "defocus_blur-s2"
    np.testing.assert_array_equal(plain.apply(batch), corrupt(batch, "defocus_blur", 2))
    with pytest.raises(ValueError, match="choose from speckle_noise"):
        CorruptionConfig("fog", 1)
    with pytest.raises(ValueError, match="1..5"):
        CorruptionConfig("spatter", 6)
    with pytest.raises(ValueError, match="median5"):
        CorruptionConfig("spatter", 1, denoise="gauss")
    with pytest.raises(ValueError):
        CorruptionConfig("spatter", 1, seed=-3)


def test_errors(img: np.ndarray) -> None:
    with pytest.raises(ValueError, match="unknown corruption 'fog'; choose from " + ", ".join(NAMES)):
        corrupt(img, "fog", 1)
    for sev in (0, 6, 2.5, True, "3", None):
        with pytest.raises(ValueError, match="severity must be an integer in 1..5"):
            corrupt(img, "speckle_noise", sev)  # type: ignore[arg-type]
    bad_images = [
        img[..., 0],  # (H,W)
        np.zeros((48, 48, 4), np.uint8),  # RGBA
        img.astype(np.float32),  # not raw uint8
        img[None, None],  # 5-D
        np.zeros((4, 4, 3), np.uint8),  # too small
        img.tolist(),  # not an array
    ]
    for bad in bad_images:
        with pytest.raises(ValueError, match="images|views"):
            corrupt(bad, "spatter", 1)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="images|views"):
            denoise(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown denoiser 'gauss'; choose from median5"):
        denoise(img, "gauss")
    with pytest.raises(ValueError, match="seed"):
        corrupt(img, "defocus_blur", 1, seed=-1)
    empty = np.zeros((0, 48, 48, 3), np.uint8)
    assert corrupt(empty, "spatter", 2).shape == empty.shape


def test_corruption_figure(tmp_path, img: np.ndarray) -> None:
    from matplotlib.image import imread

    pano = np.stack([np.roll(img, 4 * i, axis=1) for i in range(36)])[:, :32, :32]
    out = corruption_figure(pano, 3, tmp_path / "fig" / "corruptions.png", seed=1)
    assert out.exists()
    pixels = imread(out)
    assert pixels.ndim == 3 and pixels.shape[0] > pixels.shape[1]  # six stacked 3x12 mosaics
    with pytest.raises(ValueError):
        corruption_figure(pano, 0, tmp_path / "x.png")


# ----------------------------------------------------------------------------- reference agreement

@pytest.fixture()
def imagecorruptions(monkeypatch):
    """The reference ImageNet-C package; its 1.1.2 release imports ``pkg_resources`` (gone from
    setuptools >= 81) only to locate its frost images, so a stub stands in where it is missing."""
    pytest.importorskip("cv2")
    pytest.importorskip("skimage")
    try:
        import pkg_resources  # noqa: F401
    except ImportError:
        stub = types.ModuleType("pkg_resources")
        stub.resource_filename = lambda package, path: path  # type: ignore[attr-defined]
        monkeypatch.setitem(sys.modules, "pkg_resources", stub)
    module = pytest.importorskip("imagecorruptions")
    state = np.random.get_state()
    yield module
    np.random.set_state(state)


@pytest.mark.parametrize("name", ["speckle_noise", "defocus_blur", "motion_blur", "spatter"])
def test_matches_imagecorruptions(imagecorruptions, name: str) -> None:
    # Same random draws (a RandomState seeded like the reference's global state); we round where the
    # reference truncates, hence differences of one level.
    img = structured(64, 64)
    for sev in range(1, 6):
        for s in range(2):
            np.random.seed(s)
            ref = imagecorruptions.corrupt(img, severity=sev, corruption_name=name).astype(int)
            diff = np.abs(ref - corrupt(img, name, sev, np.random.RandomState(s)))
            if name == "spatter":
                assert (diff > 1).mean() < 0.005 and diff.max() <= 8, (sev, s, diff.max())
            else:
                assert diff.max() <= 1, (sev, s)


def test_motion_blur_matches_imagemagick() -> None:
    wand_image = pytest.importorskip("wand.image")
    for size, sev in ((48, 2), (48, 4), (32, 5)):
        img = structured(size, size)
        for s in range(2):
            angle = np.random.RandomState(s).uniform(-45, 45)  # the draw corrupt() makes
            radius, sigma = CORRUPTIONS["motion_blur"].params[sev - 1]
            with wand_image.Image.from_array(img) as im:
                im.motion_blur(radius=radius, sigma=sigma, angle=angle)
                ref = np.array(im)[..., :3]
            np.testing.assert_array_equal(corrupt(img, "motion_blur", sev, np.random.RandomState(s)), ref)
