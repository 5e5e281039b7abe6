"""LPIPS (AlexNet): properties, a numpy NCHW reference of the reference package, the loader.

The weights come from `make install`; without them these tests skip, except under CI=true,
where a missing weights file is a broken set-up and fails (as `tests/conftest.py` treats data).
"""

import os
import pickle

import numpy as np
import pytest
from numpy.lib.stride_tricks import sliding_window_view

from pipeline.lpips import (
    WEIGHTS_ENV,
    LpipsWeights,
    default_weights_path,
    load_weights,
    lpips,
    lpips_batch,
)
from tests.conftest import unavailable

SIZE = 96  # one image size for most tests, so the jitted core compiles few times


@pytest.fixture(scope="module")
def weights() -> LpipsWeights:
    try:
        return load_weights()
    except FileNotFoundError as error:
        unavailable(str(error))


def _smooth_image(height: int, width: int) -> np.ndarray:
    """[height, width, 3] smooth colour image in [0.1, 0.9]."""
    y, x = np.mgrid[0:height, 0:width] / max(height, width)
    channels = [np.sin(6 * x + 2 * y), np.cos(5 * y - x), np.sin(4 * (x + y) + 1)]
    return 0.5 + 0.4 * np.stack(channels, axis=-1)


def _noisy(image: np.ndarray, sigma: float, seed: int = 0) -> np.ndarray:
    noise = np.random.default_rng(seed).normal(size=image.shape)
    return np.clip(image + sigma * noise, 0, 1)


def _blur(image: np.ndarray) -> np.ndarray:
    """3x3 box blur with edge padding, [H, W, 3] -> [H, W, 3]."""
    padded = np.pad(image, ((1, 1), (1, 1), (0, 0)), mode="edge")
    return sliding_window_view(padded, (3, 3), axis=(0, 1)).mean(axis=(-2, -1))


def _conv_nchw(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, stride: int, pad: int):
    """torch.nn.Conv2d: x [N, C, H, W], weight [O, C, k, k] (cross-correlation), bias [O]."""
    k = weight.shape[-1]
    x = np.pad(x, ((0, 0), (0, 0), (pad, pad), (pad, pad)))
    windows = sliding_window_view(x, (k, k), axis=(2, 3))[:, :, ::stride, ::stride]
    return np.einsum("nchwij,ocij->nohw", windows, weight) + bias[:, None, None]


def _max_pool_nchw(x: np.ndarray) -> np.ndarray:
    """torch.nn.MaxPool2d(3, 2): no padding, floor."""
    return sliding_window_view(x, (3, 3), axis=(2, 3))[:, :, ::2, ::2].max(axis=(-2, -1))


def _reference_lpips(image: np.ndarray, target: np.ndarray, weights: LpipsWeights) -> float:
    """The `lpips` package's forward for net='alex', version='0.1', in float64 NCHW numpy."""
    shift = np.array([-0.030, -0.088, -0.188])[:, None, None]
    scale = np.array([0.458, 0.448, 0.450])[:, None, None]
    strides, pads = (4, 1, 1, 1, 1), (2, 2, 1, 1, 1)
    taps = []
    for x in (image, target):
        h = ((2 * x.transpose(2, 0, 1)[None] - 1) - shift) / scale
        feats = []
        for i in range(5):
            if i in (1, 2):
                h = _max_pool_nchw(h)
            oihw = np.asarray(weights.kernels[i], np.float64).transpose(3, 2, 0, 1)
            bias = np.asarray(weights.biases[i], np.float64)
            h = np.maximum(_conv_nchw(h, oihw, bias, strides[i], pads[i]), 0)
            feats.append(h / (np.sqrt(np.sum(h**2, axis=1, keepdims=True)) + 1e-10))
        taps.append(feats)
    total = 0.0
    for f0, f1, w in zip(*taps, weights.linear, strict=True):
        lin = np.einsum("nchw,c->nhw", (f0 - f1) ** 2, np.asarray(w, np.float64))
        total += lin.mean()
    return float(total)


def test_weights_hold_trunk_and_nonnegative_linear_layers(weights):
    assert [k.shape for k in weights.kernels] == [
        (11, 11, 3, 64),
        (5, 5, 64, 192),
        (3, 3, 192, 384),
        (3, 3, 384, 256),
        (3, 3, 256, 256),
    ]
    assert [w.shape for w in weights.linear] == [(64,), (192,), (384,), (256,), (256,)]
    assert all(float(w.min()) >= 0 for w in weights.linear)


def test_lpips_of_identical_images_is_zero(weights):
    image = _smooth_image(SIZE, SIZE)
    assert abs(lpips(image, image, weights)) < 1e-6


def test_lpips_rises_with_noise(weights):
    image = _smooth_image(SIZE, SIZE)
    noisy = np.stack([_noisy(image, s) for s in (0.02, 0.05, 0.1, 0.2)])
    scores = np.asarray(lpips_batch(np.broadcast_to(image, noisy.shape), noisy, weights))
    assert scores[0] > 0
    assert np.all(np.diff(scores) > 0), scores


def test_lpips_is_symmetric(weights):
    image, other = _smooth_image(SIZE, SIZE), _noisy(_smooth_image(SIZE, SIZE), 0.1)
    assert lpips(image, other, weights) == pytest.approx(lpips(other, image, weights), rel=1e-5)


def _textured_image(height: int, width: int) -> np.ndarray:
    """The smooth image plus fine diagonal stripes (period about 4 pixels), which a blur removes."""
    y, x = np.mgrid[0:height, 0:width]
    stripes = 0.08 * np.sin(2 * np.pi * (x / 5 + y / 7))
    return _smooth_image(height, width) + stripes[..., None]


def test_shifted_and_blurred_images_score_between_identical_and_noisy(weights):
    texture = _textured_image(SIZE + 2, SIZE)
    image, shifted = texture[:SIZE], texture[2:]  # shifted: two rows down
    very_noisy = lpips(image, _noisy(image, 0.2), weights)
    blurred = lpips(image, _blur(image), weights)
    assert 0 < lpips(image, shifted, weights) < very_noisy
    assert 0 < blurred < lpips(image, _blur(_blur(image)), weights) < very_noisy


def test_batch_matches_single_pairs(weights):
    images = np.stack([_smooth_image(SIZE, SIZE), _noisy(_smooth_image(SIZE, SIZE), 0.05, 1)])
    targets = np.stack([_noisy(images[0], 0.1, 2), _blur(images[1])])
    batch = np.asarray(lpips_batch(images, targets, weights))
    single = [lpips(i, t, weights) for i, t in zip(images, targets, strict=True)]
    np.testing.assert_allclose(batch, single, rtol=1e-5)


def test_lpips_matches_numpy_reference_of_torch_layers(weights):
    """Non-square, so a swapped H/W, a flipped kernel or a wrong padding would show."""
    image = _smooth_image(64, 80)
    target = _noisy(image, 0.1, 3)
    expected = _reference_lpips(image, target, weights)
    assert lpips(image, target, weights) == pytest.approx(expected, rel=1e-4)


def test_missing_weights_file_names_make_install(tmp_path):
    with pytest.raises(FileNotFoundError, match="make install"):
        load_weights(tmp_path / "absent.ckpt")


def test_default_path_follows_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(WEIGHTS_ENV, str(tmp_path / "w.ckpt"))
    assert default_weights_path() == tmp_path / "w.ckpt"
    monkeypatch.delenv(WEIGHTS_ENV)
    assert default_weights_path().parts[-4:] == ("share", "kiln", "lpips", "alexnet.ckpt")


class _RunsCode:
    def __reduce__(self):
        return (os.getcwd, ())


def test_loader_refuses_pickles_that_name_other_callables(tmp_path):
    path = tmp_path / "evil.ckpt"
    path.write_bytes(pickle.dumps({"AlexNet_0": _RunsCode()}))
    with pytest.raises(pickle.UnpicklingError, match="may not reference"):
        load_weights(path)


def test_loader_rejects_wrong_shapes(tmp_path):
    path = tmp_path / "small.ckpt"
    conv = {"kernel": np.zeros((3, 3, 3, 64), np.float32), "bias": np.zeros(64, np.float32)}
    linear = {"Conv_0": {"kernel": np.zeros((1, 1, 64, 1), np.float32)}}
    path.write_bytes(pickle.dumps({"AlexNet_0": {"Conv_0": conv}, "NetLinLayer_0": linear}))
    with pytest.raises(ValueError, match="shape"):
        load_weights(path)
