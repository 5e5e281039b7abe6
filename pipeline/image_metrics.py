"""Full-reference image quality metrics for held-out view evaluation: PSNR and SSIM.

Terms: `image` is the rendered view and `target` the held-out photo, both [H, W, 3] float in
[0, 1] (data range 1). Both metrics are computed in float64 with numpy and return Python floats;
higher is better for both. LPIPS, the learned metric, is in `pipeline/lpips.py`.

SSIM follows Wang et al. 2004 as mip-NeRF / Zip-NeRF compute it (`compute_ssim`): an 11-tap
Gaussian window with sigma 1.5, K1 = 0.01, K2 = 0.03, "valid" filtering (no padding, so the SSIM
map is [H-10, W-10, 3]), and the mean of the map over pixels and channels (the same as the mean
of the per-channel means, as every channel's map has the same size). This equals
`skimage.metrics.structural_similarity(..., gaussian_weights=True, sigma=1.5,
use_sample_covariance=False, data_range=1, channel_axis=-1)`: skimage filters with reflected
borders but then averages only the map's interior, cropped by the window's radius 5, which is
exactly the valid region, so the border handling does not change the value.
"""

import numpy as np

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_K1 = 0.01
SSIM_K2 = 0.03


def _check_pair(image: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    image, target = np.asarray(image, np.float64), np.asarray(target, np.float64)
    if image.shape != target.shape or image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"expected two [H, W, 3] images, got {image.shape} and {target.shape}")
    return image, target


def psnr(image: np.ndarray, target: np.ndarray) -> float:
    """Peak signal-to-noise ratio in dB, 10 log10(1 / MSE), for a data range of 1.

    image, target: [H, W, 3] float in [0, 1]. The MSE is over all H*W*3 values; nothing is
    clipped. Returns inf when the images are equal.
    """
    image, target = _check_pair(image, target)
    mse = float(np.mean((image - target) ** 2))
    return float("inf") if mse == 0.0 else float(-10.0 * np.log10(mse))


def _gaussian_taps(size: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA) -> np.ndarray:
    """Normalised 1D Gaussian window, [size], centred on its middle tap."""
    x = np.arange(size) - (size - 1) / 2
    taps = np.exp(-0.5 * (x / sigma) ** 2)
    return taps / taps.sum()


def _blur_valid(z: np.ndarray, taps: np.ndarray) -> np.ndarray:
    """Separable Gaussian blur without padding: [H, W, C] -> [H-k+1, W-k+1, C], k = len(taps)."""
    k = len(taps)
    h, w = z.shape[0] - k + 1, z.shape[1] - k + 1
    rows = sum(t * z[i : i + h] for i, t in enumerate(taps))
    return sum(t * rows[:, i : i + w] for i, t in enumerate(taps))


def ssim_map(image: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Per-pixel, per-channel SSIM, [H-10, W-10, 3], for [H, W, 3] images in [0, 1].

    Variances are clamped at 0 and the covariance to sqrt(var_x var_y), as mip-NeRF does, so
    rounding never takes a value past the bound SSIM's formula assumes.
    """
    image, target = _check_pair(image, target)
    if min(image.shape[:2]) < SSIM_WINDOW:
        raise ValueError(f"SSIM needs images of at least {SSIM_WINDOW}x{SSIM_WINDOW} pixels")
    taps = _gaussian_taps()
    mu_x, mu_y = _blur_valid(image, taps), _blur_valid(target, taps)
    var_x = np.maximum(_blur_valid(image**2, taps) - mu_x**2, 0.0)
    var_y = np.maximum(_blur_valid(target**2, taps) - mu_y**2, 0.0)
    cov = _blur_valid(image * target, taps) - mu_x * mu_y
    cov = np.sign(cov) * np.minimum(np.sqrt(var_x * var_y), np.abs(cov))
    c1, c2 = SSIM_K1**2, SSIM_K2**2
    numer = (2 * mu_x * mu_y + c1) * (2 * cov + c2)
    denom = (mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2)
    return numer / denom


def ssim(image: np.ndarray, target: np.ndarray) -> float:
    """Structural similarity (Wang et al. 2004), mean over the valid map; 1 when equal.

    image, target: [H, W, 3] float in [0, 1], H and W at least 11.
    """
    return float(np.mean(ssim_map(image, target)))
