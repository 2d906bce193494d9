"""Camera faults on rendered images: the blur, the dark gain, a dead camera and the noise worked out
by hand; the fault names parse_fault refuses; the rendered images are never changed in place."""
from __future__ import annotations

import numpy as np
import pytest

from risk_plugin.errors import UserError
from risk_plugin.sim.image_faults import NOISE_STD, ImageFault, box_blur, parse_fault

CAMERAS = ("left", "dash", "right")


def _images(seed: int = 0, size: int = 8) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in CAMERAS}


def test_blur_of_a_constant_image_is_that_constant():
    img = np.full((7, 6, 3), 123, dtype=np.uint8)
    out = box_blur(img, 5)
    assert out.dtype == np.uint8 and out.shape == img.shape
    assert (out == 123).all()  # edges replicated: no dark border


def test_blur_of_one_bright_pixel():
    img = np.zeros((9, 9, 3), dtype=np.uint8)
    img[4, 4, 1] = 255  # the green channel only
    out = box_blur(img, 5)
    expected = np.zeros((9, 9), dtype=np.uint8)
    expected[2:7, 2:7] = round(255 / 25)  # 10.2 -> 10 in the 5x5 window around it
    np.testing.assert_array_equal(out[:, :, 1], expected)
    assert not out[:, :, 0].any() and not out[:, :, 2].any()  # channels do not mix


def test_blur_replicates_the_edge():
    img = np.zeros((5, 5, 1), dtype=np.uint8)
    img[0, 0, 0] = 252
    out = box_blur(img, 3)[:, :, 0]
    # at (0, 0) the 3x3 window holds the pixel and its 3 replicas above / left of it: 4 x 252 / 9 = 112
    # at (0, 1): the pixel and the replica above it: 2 x 252 / 9 = 56; at (1, 1): the pixel alone: 28
    assert out[0, 0] == 112 and out[0, 1] == 56 and out[1, 0] == 56 and out[1, 1] == 28
    assert out[0, 2] == 0 and out[2, 2] == 0


def test_blur_fault_is_the_5x5_box_blur_on_every_camera():
    images = _images()
    out = ImageFault("blur").apply(images, np.random.default_rng(0))
    for c in CAMERAS:
        np.testing.assert_array_equal(out[c], box_blur(images[c], 5))
        assert not np.array_equal(out[c], images[c])


def test_dark_multiplies_by_0_3_and_rounds_half_to_even():
    img = np.array([0, 1, 5, 15, 100, 200, 255], dtype=np.uint8).reshape(1, 7, 1)
    out = ImageFault("dark").apply({"dash": img}, np.random.default_rng(0))["dash"]
    assert out.dtype == np.uint8
    # 0.3, 1.5 -> 2, 4.5 -> 4, 30, 60, 76.5 -> 76 (numpy rounds half to even)
    np.testing.assert_array_equal(out.ravel(), [0, 0, 2, 4, 30, 60, 76])


def test_drop_zeroes_only_that_camera():
    images = _images()
    out = parse_fault("drop:dash", CAMERAS).apply(images, np.random.default_rng(0))
    assert set(out) == set(CAMERAS)
    assert out["dash"].shape == images["dash"].shape and out["dash"].dtype == np.uint8
    assert not out["dash"].any()
    for c in ("left", "right"):
        np.testing.assert_array_equal(out[c], images[c])


def test_noise_is_reproducible_clipped_and_of_its_std():
    flat = {"dash": np.full((32, 32, 3), 128, dtype=np.uint8), "left": np.full((32, 32, 3), 128, dtype=np.uint8)}
    fault = ImageFault("noise")
    a = fault.apply(flat, np.random.default_rng(7))
    b = fault.apply(flat, np.random.default_rng(7))
    c = fault.apply(flat, np.random.default_rng(8))
    for cam in flat:
        np.testing.assert_array_equal(a[cam], b[cam])  # same seed, same noise
    assert not np.array_equal(a["dash"], c["dash"])  # another seed, other noise
    assert not np.array_equal(a["dash"], a["left"])  # each camera its own draw
    diff = a["dash"].astype(np.float64) - 128.0
    assert abs(diff.mean()) < 3.0 and diff.std() == pytest.approx(NOISE_STD, rel=0.1)
    assert np.array_equal(diff, np.round(diff))  # whole grey levels
    # at the ends of the range the noise is clipped, not wrapped round (uint8 overflow)
    ends = {"black": np.zeros((32, 32, 3), np.uint8), "white": np.full((32, 32, 3), 255, np.uint8)}
    out = fault.apply(ends, np.random.default_rng(1))
    assert out["black"].dtype == np.uint8
    assert 0.4 < np.mean(out["black"] == 0) < 0.6 and 0.4 < np.mean(out["white"] == 255) < 0.6
    assert out["black"].max() < 255 and out["white"].min() > 0  # +-255 would take 6 std


@pytest.mark.parametrize("text", ["dark", "blur", "noise", "drop:dash"])
def test_no_fault_changes_the_images_in_place(text):
    images = _images(seed=3)
    before = {c: v.copy() for c, v in images.items()}
    out = parse_fault(text, CAMERAS).apply(images, np.random.default_rng(0))
    for c in CAMERAS:
        np.testing.assert_array_equal(images[c], before[c])
    changed = [c for c in CAMERAS if not np.array_equal(out[c], before[c])]
    assert changed == (["dash"] if text.startswith("drop") else list(CAMERAS))


def test_none_is_inactive_and_returns_the_images():
    images = _images()
    fault = parse_fault("none", CAMERAS)
    assert not fault.active and parse_fault("dark").active
    out = fault.apply(images, np.random.default_rng(0))
    for c in CAMERAS:
        np.testing.assert_array_equal(out[c], images[c])


@pytest.mark.parametrize("text", ["smoke", "DARK", "", "drop", "drop:", "dark:dash", "blur:5"])
def test_parse_fault_refuses_unknown_faults(text):
    with pytest.raises(UserError, match="unknown image fault"):
        parse_fault(text, CAMERAS)


def test_parse_fault_refuses_a_camera_the_model_lacks():
    with pytest.raises(UserError, match=r"'roof'.*left, dash, right"):
        parse_fault("drop:roof", CAMERAS)
    assert parse_fault("drop:roof") == ImageFault("drop", "roof")  # no cameras given: not checked
    assert parse_fault("drop:right", CAMERAS) == ImageFault("drop", "right")
