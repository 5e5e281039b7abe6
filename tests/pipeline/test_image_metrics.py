"""PSNR and SSIM: closed forms, properties, and agreement with scikit-image's SSIM."""

import numpy as np
import pytest
from skimage.metrics import structural_similarity

from pipeline.image_metrics import psnr, ssim, ssim_map


def _smooth_image(height: int, width: int) -> np.ndarray:
    """[height, width, 3] smooth colour image in [0.1, 0.9]."""
    y, x = np.mgrid[0:height, 0:width] / max(height, width)
    channels = [np.sin(6 * x + 2 * y), np.cos(5 * y - x), np.sin(4 * (x + y) + 1)]
    return 0.5 + 0.4 * np.stack(channels, axis=-1)


def _skimage_ssim(image: np.ndarray, target: np.ndarray) -> float:
    return structural_similarity(
        image,
        target,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
        data_range=1,
        channel_axis=-1,
    )


def test_psnr_of_constant_offset_is_closed_form():
    image = np.full((8, 9, 3), 0.3)
    assert psnr(image + 0.1, image) == pytest.approx(20.0)  # mse 0.01
    assert psnr(image, image + 0.01) == pytest.approx(40.0)


def test_psnr_of_equal_images_is_inf():
    image = _smooth_image(16, 16)
    assert psnr(image, image) == float("inf")


def test_psnr_averages_over_all_values():
    target = np.zeros((4, 4, 3))
    image = target.copy()
    image[0, 0, 0] = 1.0  # one error of 1 among 48 values
    assert psnr(image, target) == pytest.approx(10 * np.log10(48))


@pytest.mark.parametrize("shape", [(11, 11, 3), (32, 45, 3), (64, 64, 3)])
def test_ssim_matches_skimage_on_random_images(shape):
    rng = np.random.default_rng(sum(shape))
    image = rng.random(shape)
    target = np.clip(image + 0.2 * rng.normal(size=shape), 0, 1)
    assert ssim(image, target) == pytest.approx(_skimage_ssim(image, target), abs=1e-10)
    unrelated = rng.random(shape)
    assert ssim(image, unrelated) == pytest.approx(_skimage_ssim(image, unrelated), abs=1e-10)


@pytest.mark.parametrize("sigma", [0.01, 0.05, 0.2])
def test_ssim_matches_skimage_on_smooth_images(sigma):
    rng = np.random.default_rng(7)
    image = _smooth_image(48, 56)
    target = np.clip(image + sigma * rng.normal(size=image.shape), 0, 1)
    assert ssim(image, target) == pytest.approx(_skimage_ssim(image, target), abs=1e-10)


def test_ssim_map_is_valid_region_only():
    """No padding: the map loses the window's radius, 5 pixels, on every side."""
    image = _smooth_image(30, 40)
    assert ssim_map(image, image * 0.9).shape == (20, 30, 3)


def test_ssim_of_equal_images_is_one():
    image = _smooth_image(40, 40)
    assert ssim(image, image) == pytest.approx(1.0, abs=1e-12)


def test_ssim_is_symmetric():
    rng = np.random.default_rng(3)
    image, target = rng.random((24, 30, 3)), rng.random((24, 30, 3))
    assert ssim(image, target) == pytest.approx(ssim(target, image), abs=1e-14)


def test_ssim_decreases_with_noise():
    rng = np.random.default_rng(5)
    image = _smooth_image(64, 64)
    noise = rng.normal(size=image.shape)
    scores = [ssim(image, np.clip(image + s * noise, 0, 1)) for s in (0.0, 0.02, 0.05, 0.1, 0.2)]
    assert all(a > b for a, b in zip(scores, scores[1:], strict=False))


def test_metrics_reject_mismatched_or_tiny_images():
    with pytest.raises(ValueError, match="H, W, 3"):
        psnr(np.zeros((4, 4, 3)), np.zeros((4, 5, 3)))
    with pytest.raises(ValueError, match="at least 11"):
        ssim(np.zeros((10, 20, 3)), np.zeros((10, 20, 3)))
