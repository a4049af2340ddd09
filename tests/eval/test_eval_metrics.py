"""Metrics on inputs with known answers: identical images, an exactly known noise level, a scaled
image (closed forms), masks, and FLIP's ordering."""

import math

import numpy as np
import pytest

from dpm_core.eval import metrics as M


def _image(h=32, w=40, seed=0):
    rng = np.random.default_rng(seed)
    y = rng.gamma(0.5, 2.0, (h, w, 3))              # heavy-tailed "caustic" radiance, W m^-2 sr^-1
    y[rng.random((h, w)) < 0.3] = 0.0               # and black regions, as caustic images have
    mask = np.ones((h, w), bool)
    mask[:, :5] = False                             # a few non-shading pixels
    return y, mask


def test_identical_images():
    y, m = _image()
    s = M.compute_metrics(y, y.copy(), m)
    assert s["relmse"] == 0.0
    assert s["psnr"] == math.inf
    assert s["ssim"] == pytest.approx(1.0, abs=1e-12)
    assert s["flip"] == 0.0


def test_psnr_of_a_known_noise_level_is_the_closed_form():
    # x = y +- sigma with random signs: the MSE is exactly sigma^2, so PSNR = 10 log10(R^2 / sigma^2).
    y, m = _image()
    sigma = 0.05
    signs = np.where(np.random.default_rng(1).random(y.shape) < 0.5, -1.0, 1.0)
    x = y + sigma * signs
    R = float(y[m].max())
    assert M.data_range(y, m) == R
    assert M.psnr(x, y, m) == pytest.approx(10 * math.log10(R * R / sigma ** 2), rel=1e-12)
    # An explicit range is used as given.
    assert M.psnr(x, y, m, range_=2.0) == pytest.approx(10 * math.log10(4.0 / sigma ** 2), rel=1e-12)


def test_relmse_of_a_scaled_image_is_the_closed_form():
    # x = s y: relMSE = mean((s - 1)^2 y^2 / (y^2 + 0.01)); for a constant image y = c it is
    # (s - 1)^2 c^2 / (c^2 + 0.01).
    c, s = 0.3, 1.7
    y = np.full((8, 9, 3), c)
    assert M.relmse(s * y, y) == pytest.approx((s - 1) ** 2 * c * c / (c * c + 0.01), rel=1e-12)
    y, m = _image()
    want = np.mean((s - 1) ** 2 * y[m] ** 2 / (y[m] ** 2 + M.RELMSE_EPS))
    assert M.relmse(s * y, y, m) == pytest.approx(want, rel=1e-12)


def test_pixels_outside_the_mask_do_not_count():
    y, m = _image()
    x = y.copy()
    x[~m] = 1e6                                   # garbage where there is no shading point
    s = M.compute_metrics(x, y, m)
    assert s["relmse"] == 0.0 and s["psnr"] == math.inf and s["flip"] == 0.0
    assert s["ssim"] == pytest.approx(1.0, abs=1e-12)


def test_flip_and_ssim_order_noise_levels():
    y, m = _image()
    rng = np.random.default_rng(2)
    noise = rng.standard_normal(y.shape)
    a = np.maximum(y + 0.05 * noise, 0.0)
    b = np.maximum(y + 0.5 * noise, 0.0)
    fa, fb = M.flip_hdr(a, y, m), M.flip_hdr(b, y, m)
    assert 0.0 < fa < fb <= 1.0
    assert M.ssim(b, y, m) < M.ssim(a, y, m) < 1.0


def test_flip_exposure_range_is_flips_own_formula_on_lit_pixels():
    import flip_evaluator

    rng = np.random.default_rng(3)
    y = (rng.random((20, 20, 3)) ** 4 * 5 + 1e-3).astype(np.float32)   # every pixel lit
    _, _, auto = flip_evaluator.evaluate(y, y, "HDR", applyMagma=False, computeMeanError=False)
    ours = M.flip_exposures(y, np.ones((20, 20), bool))
    assert ours["startExposure"] == pytest.approx(auto["startExposure"], abs=1e-5)
    # FLIP's median of an even count is one of the middle elements; ours averages them.
    assert ours["stopExposure"] == pytest.approx(auto["stopExposure"], abs=0.02)


def test_black_reference_and_bad_inputs():
    z = np.zeros((8, 8, 3))
    assert M.flip_hdr(z, z) == 0.0
    assert math.isnan(M.flip_hdr(z + 1.0, z))
    assert M.data_range(z) == 1.0
    with pytest.raises(ValueError, match="same shape"):
        M.relmse(z, np.zeros((8, 7, 3)))
    with pytest.raises(ValueError, match="no shading points"):
        M.relmse(z, z, np.zeros((8, 8), bool))
    bad = z.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        M.relmse(bad, z)
    with pytest.raises(ValueError, match="unknown"):
        M.compute_metrics(z, z, metrics=("mse",))


def test_error_map_and_inset_window():
    y = np.zeros((30, 40, 3))
    y[20:24, 30:34] = 10.0                       # the brightest region
    y[2:4, 2:4] = 1.0
    r0, c0, s = M.brightest_window(y, size=8)
    assert s == 8 and r0 <= 20 and r0 + s >= 24 and c0 <= 30 and c0 + s >= 34
    e = M.relmse_map(2 * y, y)
    assert e.shape == (30, 40)
    assert e[21, 31] == pytest.approx(100.0 / 100.01)
    assert M.relmse(2 * y, y) == pytest.approx(e.mean())
