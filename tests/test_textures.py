"""Procedural textures, materials and photo backgrounds of the v2 synthetic scenes."""

from __future__ import annotations

from collections import Counter

import cv2
import numpy as np
import pytest

from model_export import textures
from model_export.textures import (APPEARANCE_CLASSES, FLAT_FAMILY, HELD_OUT_PHOTOS, HELD_OUT_TEXTURE_FAMILIES,
                                   TEXTURE_FAMILIES, TRAIN_PHOTOS, WEAK_FAMILY, make_texture, photo_background,
                                   sample_appearance)

ALL_FAMILIES = TEXTURE_FAMILIES + (WEAK_FAMILY, FLAT_FAMILY)


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)


def _mean_abs_laplacian(image: np.ndarray) -> float:
    return float(np.abs(cv2.Laplacian(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), cv2.CV_32F)).mean())


@pytest.fixture(scope="module")
def draws() -> list[tuple[bool, textures.Appearance]]:
    """300 small appearances from each of the training and the held-out distributions."""
    return [(held_out, sample_appearance(np.random.default_rng([int(held_out), seed]), held_out=held_out, size=24))
            for held_out in (False, True) for seed in range(300)]


@pytest.mark.parametrize("family", ALL_FAMILIES)
def test_texture_is_a_function_of_the_seed(family):
    first = make_texture(_rng(11), family, 128)
    assert first.shape == (128, 128, 3) and first.dtype == np.uint8
    assert np.array_equal(first, make_texture(_rng(11), family, 128))
    if family != FLAT_FAMILY:
        assert not np.array_equal(first, make_texture(_rng(12), family, 128))


def test_appearance_and_background_are_functions_of_the_seed():
    a, b = sample_appearance(_rng(5), held_out=True, size=64), sample_appearance(_rng(5), held_out=True, size=64)
    assert (a.cls, a.family, a.metallic, a.roughness) == (b.cls, b.family, b.metallic, b.roughness)
    assert np.array_equal(a.image, b.image)
    assert np.array_equal(photo_background(_rng(3), 64, 48, True), photo_background(_rng(3), 64, 48, True))


def test_every_class_and_family_appears(draws):
    classes = Counter(appearance.cls for _, appearance in draws)
    families = Counter(appearance.family for _, appearance in draws)
    assert set(classes) == set(APPEARANCE_CLASSES)
    assert set(families) == set(ALL_FAMILIES)
    for cls, share in zip(APPEARANCE_CLASSES, textures.APPEARANCE_CLASS_PROBABILITIES):
        assert abs(classes[cls] / len(draws) - share) < 0.06
    for _, appearance in draws:
        assert appearance.image.shape == (24, 24, 3) and appearance.image.dtype == np.uint8
        expected_family = {"weak": WEAK_FAMILY, "flat": FLAT_FAMILY}.get(appearance.cls)
        assert appearance.family == expected_family if expected_family else appearance.family in TEXTURE_FAMILIES


def test_held_out_families_only_in_the_held_out_draws(draws):
    train = [a.family for held_out, a in draws if not held_out and a.cls == "textured"]
    held = [a.family for held_out, a in draws if held_out and a.cls == "textured"]
    assert not set(train) & set(HELD_OUT_TEXTURE_FAMILIES)
    assert set(train) == set(TEXTURE_FAMILIES) - set(HELD_OUT_TEXTURE_FAMILIES)
    held_out_share = sum(f in HELD_OUT_TEXTURE_FAMILIES for f in held) / len(held)
    assert 0.2 < held_out_share < 0.45


def test_materials_span_matte_glossy_and_metallic(draws):
    materials = np.array([(a.metallic, a.roughness) for _, a in draws])
    assert materials.min() >= 0 and materials.max() <= 1
    metallic, roughness = materials[:, 0], materials[:, 1]
    assert np.any((metallic == 0) & (roughness >= 0.7))  # matte
    assert np.any((metallic == 0) & (roughness <= 0.4))  # glossy
    assert np.any(metallic >= 0.6)  # metal
    assert np.all((metallic == 0) | ((metallic >= 0.6) & (roughness <= 0.5)))


def test_textured_families_carry_more_fine_detail_than_weak_ones():
    weak = max(_mean_abs_laplacian(make_texture(_rng(seed), WEAK_FAMILY)) for seed in range(5))
    assert weak < 0.3
    for family in TEXTURE_FAMILIES:
        detail = np.mean([_mean_abs_laplacian(make_texture(_rng(seed), family)) for seed in range(3)])
        assert detail > 5 * weak, family
    flat = make_texture(_rng(0), FLAT_FAMILY)
    assert np.all(flat == flat[0, 0])


@pytest.mark.parametrize("held_out", [False, True])
@pytest.mark.parametrize("width, height", [(640, 480), (37, 100)])
def test_photo_background_shape(held_out, width, height):
    background = photo_background(_rng(width), width, height, held_out)
    assert background.shape == (height, width, 3) and background.dtype == np.uint8
    assert background.std() > 0


def test_photo_sets_are_disjoint_and_all_load():
    assert len(HELD_OUT_PHOTOS) >= 2 and len(TRAIN_PHOTOS) > len(HELD_OUT_PHOTOS)
    assert not set(TRAIN_PHOTOS) & set(HELD_OUT_PHOTOS)
    assert set(TRAIN_PHOTOS) | set(HELD_OUT_PHOTOS) == set(textures.PHOTO_LOADERS)
    for name in TRAIN_PHOTOS + HELD_OUT_PHOTOS:
        photo = textures._load_photo(name)
        assert photo.ndim == 3 and photo.shape[2] == 3 and photo.dtype == np.uint8 and min(photo.shape[:2]) >= 128


@pytest.mark.parametrize("held_out", [False, True])
def test_photos_come_from_the_asked_set(monkeypatch, held_out):
    requested = []

    def recording_load(name):
        requested.append(name)
        return np.zeros((64, 96, 3), np.uint8)

    monkeypatch.setattr(textures, "_load_photo", recording_load)
    for seed in range(40):
        photo_background(_rng(seed), 32, 24, held_out)
        make_texture(_rng(seed), "photo", 16, held_out=held_out)
    assert set(requested) <= set(HELD_OUT_PHOTOS if held_out else TRAIN_PHOTOS)


def test_missing_fonts_name_the_debian_package(monkeypatch, tmp_path):
    monkeypatch.setattr(textures, "DEJAVU_FONT_DIR", tmp_path / "no-fonts")
    with pytest.raises(RuntimeError, match="fonts-dejavu-core"):
        make_texture(_rng(0), "label", 64)


def test_unknown_family_is_refused():
    with pytest.raises(ValueError, match="unknown texture family"):
        make_texture(_rng(0), "velvet")
