"""Metrics against scikit-image, scipy and deliberately naive NumPy references (Python loops)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.ndimage
import skimage.data
from skimage.metrics import peak_signal_noise_ratio as sk_psnr
from skimage.metrics import structural_similarity as sk_ssim

from nvs_jax import evaluation
from nvs_jax import metrics as M
from nvs_jax.metrics import masks

SK_SSIM = dict(gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1.0, channel_axis=-1)


def f32(x):
    return jnp.asarray(x, jnp.float32)


def _structured(h, w, c, seed):
    """Smooth gradients, a sinusoid, a checkerboard and a crop of a real photograph."""
    rng = np.random.default_rng(seed)
    yy, xx = np.meshgrid(np.linspace(0, 1, h), np.linspace(0, 1, w), indexing="ij")
    photo = skimage.data.astronaut()[100 : 100 + h, 150 : 150 + w, :c] / 255.0
    base = 0.4 * photo + 0.3 * (xx * yy)[..., None] + 0.15 * np.sin(9 * xx + 4 * yy)[..., None]
    base = base + 0.1 * ((np.arange(h)[:, None] // 3 + np.arange(w)[None, :] // 3) % 2)[..., None]
    target = np.clip(base + 0.05, 0, 1)
    pred = np.clip(target + 0.08 * rng.standard_normal(target.shape) + 0.03 * np.sin(5 * yy)[..., None], 0, 1)
    return pred, target


def _random(shape, seed):
    rng = np.random.default_rng(seed)
    t = rng.random(shape)
    return np.clip(t + 0.2 * rng.standard_normal(shape), 0, 1), t


def _frame(h, w, width=5):
    """The pixels within ``width`` of the image border: what scikit-image's valid SSIM leaves out."""
    m = np.ones((h, w), bool)
    m[width : h - width, width : w - width] = False
    return m


# --------------------------------------------------------------------------------------------------
# Naive references


def naive_psnr(p, t, mask=None):
    h, w, c = p.shape
    num, cnt = 0.0, 0
    for i in range(h):
        for j in range(w):
            if mask is None or mask[i, j]:
                for k in range(c):
                    num += (float(p[i, j, k]) - float(t[i, j, k])) ** 2
                    cnt += 1
    if cnt == 0:
        return math.nan
    return math.inf if num == 0 else 10 * math.log10(cnt / num)


def _naive_gaussian11():
    g = [math.exp(-(x * x) / (2 * 1.5**2)) for x in range(-5, 6)]
    s = sum(g)
    return [v / s for v in g]


def naive_ssim_map(p, t):
    """Valid-region SSIM map [H-10, W-10]: the windows that lie wholly inside the image, i.e. the interior
    of `naive_ssim_zero_map` (no tap of those windows reads the padding)."""
    h, w, _ = p.shape
    return naive_ssim_zero_map(p, t)[5:h - 5, 5:w - 5]


def naive_ssim_zero_map(p, t):
    """SynSin's evaluation SSIM map [H, W] averaged over channels, one window at a time: a tap that
    falls outside the image reads 0 (zero padding, the weights are not renormalised), raw moments."""
    h, w, c = p.shape
    g = _naive_gaussian11()
    out = np.zeros((h, w))
    for i in range(h):
        for j in range(w):
            acc = 0.0
            for k in range(c):
                mx = my = sxx = syy = sxy = 0.0
                for a in range(11):
                    for b in range(11):
                        ii, jj = i - 5 + a, j - 5 + b
                        inside = 0 <= ii < h and 0 <= jj < w
                        x = float(p[ii, jj, k]) if inside else 0.0
                        y = float(t[ii, jj, k]) if inside else 0.0
                        wt = g[a] * g[b]
                        mx += wt * x
                        my += wt * y
                        sxx += wt * x * x
                        syy += wt * y * y
                        sxy += wt * x * y
                vx, vy, vxy = sxx - mx * mx, syy - my * my, sxy - mx * my
                c1, c2 = 0.01**2, 0.03**2
                acc += (2 * mx * my + c1) * (2 * vxy + c2) / ((mx * mx + my * my + c1) * (vx + vy + c2))
            out[i, j] = acc / c
    return out


def naive_masked_mean(values, mask):
    """Sum over the mask's pixels divided by their count (NaN for an empty mask)."""
    total, count = 0.0, 0
    for i in range(values.shape[0]):
        for j in range(values.shape[1]):
            if mask[i, j]:
                total += float(values[i, j])
                count += 1
    return total / count if count else math.nan


def scipy_ssim_zero_map(p, t):
    """The zero-padded map in float64, vectorised with scipy.ndimage (mode 'constant', cval 0)."""
    g = np.array(_naive_gaussian11())

    def blur(a):
        return scipy.ndimage.correlate1d(scipy.ndimage.correlate1d(a, g, axis=0, mode="constant"), g, axis=1,
                                         mode="constant")

    mx, my = blur(p), blur(t)
    vx, vy, vxy = blur(p * p) - mx * mx, blur(t * t) - my * my, blur(p * t) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    return ((2 * mx * my + c1) * (2 * vxy + c2) / ((mx * mx + my * my + c1) * (vx + vy + c2))).mean(-1)


# --------------------------------------------------------------------------------------------------
# PSNR and SSIM against scikit-image (padding="valid") and the zero-padded references


@pytest.mark.parametrize("shape", [(37, 52, 3), (64, 29, 1), (11, 11, 3)])
def test_psnr_ssim_match_skimage(shape):
    h, w, c = shape
    cases = [_random(shape, 0), _structured(h, w, c, 1)]
    preds = np.stack([p for p, _ in cases])
    targets = np.stack([t for _, t in cases])
    got_psnr = np.asarray(M.psnr(f32(preds), f32(targets)))
    got_ssim = np.asarray(M.ssim(f32(preds), f32(targets), padding="valid"))
    assert got_psnr.shape == got_ssim.shape == (2,)
    for b, (p, t) in enumerate(cases):
        # scikit-image in float64 on the float32 inputs our code sees
        p64, t64 = np.float64(np.float32(p)), np.float64(np.float32(t))
        assert abs(got_psnr[b] - sk_psnr(t64, p64, data_range=1.0)) <= 1e-4
        assert abs(got_ssim[b] - sk_ssim(p64, t64, **SK_SSIM)) <= 1e-4


def test_ssim_map_matches_skimage_full_and_naive():
    p, t = _structured(23, 17, 3, 2)
    p, t = np.float64(np.float32(p)), np.float64(np.float32(t))
    _, full = sk_ssim(p, t, full=True, **SK_SSIM)
    got_full = np.asarray(M.ssim_map(f32(p), f32(t), padding="reflect"))
    np.testing.assert_allclose(got_full, full, atol=1e-5)  # reflect-padded border included
    got_crop = np.asarray(M.ssim_map(f32(p), f32(t), padding="valid"))
    assert got_crop.shape == (13, 7, 3)
    np.testing.assert_allclose(got_crop, full[5:-5, 5:-5], atol=1e-5)
    np.testing.assert_allclose(got_crop.mean(-1), naive_ssim_map(p, t), atol=1e-5)
    # zero padding (the default): the same size, every pixel against the naive loop; the interior,
    # where no window reaches outside, is the valid map
    got_zero = np.asarray(M.ssim_map(f32(p), f32(t)))
    assert got_zero.shape == (23, 17, 3)
    np.testing.assert_allclose(got_zero.mean(-1), naive_ssim_zero_map(p, t), atol=2e-6)
    np.testing.assert_allclose(got_zero[5:-5, 5:-5], got_crop, atol=1e-6)  # float32 rounding of two programs
    assert np.abs(got_zero[:5] - full[:5]).max() > 1e-2  # not scikit-image's reflect-padded border


def test_zero_padded_ssim_of_images_smaller_than_the_window():
    p, t = _random((4, 6, 2), 40)
    ref = naive_ssim_zero_map(p, t)
    np.testing.assert_allclose(np.asarray(M.ssim_map(f32(p), f32(t))).mean(-1), ref, atol=2e-6)
    assert abs(float(M.ssim(f32(p), f32(t))) - ref.mean()) <= 2e-6
    assert abs(float(M.ssim(f32(t), f32(t))) - 1.0) <= 1e-6


def test_psnr_matches_naive_loop():
    p, t = _random((9, 7, 3), 3)
    got = float(M.psnr(f32(p), f32(t)))
    assert abs(got - naive_psnr(np.float32(p), np.float32(t))) <= 1e-4


def test_large_image_float32_accuracy():
    """256² RGB: float32 accumulation still within 1e-4 of scikit-image and of the zero-padded map in
    float64 (scipy.ndimage)."""
    t = skimage.data.astronaut()[:256, 128:384] / 255.0
    rng = np.random.default_rng(4)
    p = np.clip(t + 0.05 * rng.standard_normal(t.shape), 0, 1)
    p64, t64 = np.float64(np.float32(p)), np.float64(np.float32(t))
    assert abs(float(M.ssim(f32(p), f32(t), padding="valid")) - sk_ssim(p64, t64, **SK_SSIM)) <= 1e-4
    assert abs(float(M.psnr(f32(p), f32(t))) - sk_psnr(t64, p64, data_range=1.0)) <= 1e-4
    ref = scipy_ssim_zero_map(p64, t64)
    got = np.asarray(M.ssim_map(f32(p), f32(t))).mean(-1)
    assert np.abs(got - ref).max() <= 1e-4
    assert abs(float(M.ssim(f32(p), f32(t))) - ref.mean()) <= 1e-5


# --------------------------------------------------------------------------------------------------
# Known cases


def test_identical_images():
    _, t = _structured(20, 24, 3, 5)
    assert float(M.psnr(f32(t), f32(t))) == math.inf
    mask = np.zeros((20, 24), bool)
    mask[3:9, 4:10] = True
    assert float(M.psnr(f32(t), f32(t), jnp.asarray(mask))) == math.inf
    for padding in ("zero", "valid"):
        assert abs(float(M.ssim(f32(t), f32(t), padding=padding)) - 1.0) <= 1e-6
        assert abs(float(M.ssim(f32(t), f32(t), jnp.asarray(mask), padding=padding)) - 1.0) <= 1e-6
    black = jnp.zeros((20, 24, 3), jnp.float32)  # zero variance and zero mean everywhere, the pad included
    assert abs(float(M.ssim(black, black)) - 1.0) <= 1e-6


def test_constant_shift_closed_form():
    rng = np.random.default_rng(6)
    t = 0.8 * rng.random((2, 16, 13, 3))
    for delta in (0.1, 0.01, 1 / 255):
        got = np.asarray(M.psnr(f32(t + delta), f32(t)))
        np.testing.assert_allclose(got, -20 * math.log10(delta), atol=2e-4)
    # a shift on the masked pixels only: masked PSNR sees exactly the shift, InVis sees identical images
    mask = np.zeros((2, 16, 13), bool)
    mask[:, 2:7, 5:12] = True
    p = t + 0.05 * mask[..., None]
    out = M.image_metrics(f32(p), f32(t), jnp.asarray(mask))
    np.testing.assert_allclose(np.asarray(out["psnr_vis"]), -20 * math.log10(0.05), atol=2e-4)
    assert np.all(np.asarray(out["psnr_invis"]) == np.inf)
    frac = mask[0].mean()
    np.testing.assert_allclose(np.asarray(out["psnr"]), -10 * math.log10(0.05**2 * frac), atol=2e-4)


def test_ssim_of_constant_images_closed_form():
    """Two constant images a, b. Inside (valid): variances vanish and SSIM is the luminance term alone.
    Zero padding: with W the window mass inside the image, μ = aW and σ² = a²W(1 − W), σ_ab = abW(1 − W)."""
    a, b = 0.3, 0.5
    h, w = 12, 15
    pa, pb = jnp.full((h, w, 1), a, jnp.float32), jnp.full((h, w, 1), b, jnp.float32)
    c1, c2 = 0.01**2, 0.03**2
    got = float(M.ssim(pa, pb, padding="valid"))
    np.testing.assert_allclose(got, (2 * a * b + c1) / (a * a + b * b + c1), atol=1e-6)
    g = np.array(_naive_gaussian11())
    rows = [sum(g[k] for k in range(11) if 0 <= i + k - 5 < h) for i in range(h)]
    cols = [sum(g[k] for k in range(11) if 0 <= j + k - 5 < w) for j in range(w)]
    mass = np.outer(rows, cols)
    ref = ((2 * a * b * mass**2 + c1) * (2 * a * b * mass * (1 - mass) + c2)
           / (((a * a + b * b) * mass**2 + c1) * ((a * a + b * b) * mass * (1 - mass) + c2)))
    np.testing.assert_allclose(np.asarray(M.ssim_map(pa, pb))[..., 0], ref, atol=1e-6)
    np.testing.assert_allclose(float(M.ssim(pa, pb)), ref.mean(), atol=1e-6)
    # zero variance inside the image: the gradient stays finite with both paddings
    for padding in ("zero", "valid"):
        grad = jax.grad(lambda x, padding=padding: M.ssim(x, pb, padding=padding))(pa)
        assert np.all(np.isfinite(np.asarray(grad)))


def test_low_precision_inputs_are_computed_in_float32():
    p, t = _random((20, 24, 3), 31)
    p16, t16 = jnp.asarray(p, jnp.bfloat16), jnp.asarray(t, jnp.bfloat16)
    exact = np.float64(np.asarray(p16.astype(jnp.float32))), np.float64(np.asarray(t16.astype(jnp.float32)))
    assert abs(float(M.ssim(p16, t16, padding="valid")) - sk_ssim(*exact, **SK_SSIM)) <= 1e-4
    assert abs(float(M.psnr(p16, t16)) - sk_psnr(exact[1], exact[0], data_range=1.0)) <= 1e-4
    assert M.ssim(p16, t16).dtype == jnp.float32


# --------------------------------------------------------------------------------------------------
# Masked variants


def test_masked_ssim_averages_the_zero_padded_map_over_every_mask_pixel():
    """SynSin's evaluation: mean over the masked pixels of the channel-averaged zero-padded map."""
    p, t = _structured(15, 17, 3, 7)
    p, t = np.float32(p), np.float32(t)
    rng = np.random.default_rng(8)
    mask = rng.random((15, 17)) < 0.4
    mask[0, :3] = mask[-1, -2:] = True  # corners and edges count too
    ref_map = naive_ssim_zero_map(p, t)
    got = float(M.ssim(f32(p), f32(t), jnp.asarray(mask)))
    assert abs(got - naive_masked_mean(ref_map, mask)) <= 2e-6
    out = M.image_metrics(f32(p), f32(t), jnp.asarray(mask))
    assert abs(float(out["ssim_vis"]) - naive_masked_mean(ref_map, mask)) <= 2e-6
    assert abs(float(out["ssim_invis"]) - naive_masked_mean(ref_map, ~mask)) <= 2e-6
    assert abs(float(out["ssim"]) - ref_map.mean()) <= 2e-6
    assert abs(float(out["psnr_vis"]) - naive_psnr(p, t, mask)) <= 1e-4
    assert abs(float(out["psnr_invis"]) - naive_psnr(p, t, ~mask)) <= 1e-4


def test_masked_valid_ssim_matches_skimage_crop():
    p, t = _structured(26, 31, 3, 7)
    p, t = np.float32(p), np.float32(t)
    rng = np.random.default_rng(8)
    mask = rng.random((26, 31)) < 0.4
    got_p = float(M.psnr(f32(p), f32(t), jnp.asarray(mask)))
    assert abs(got_p - naive_psnr(p, t, mask)) <= 1e-4
    _, full = sk_ssim(np.float64(p), np.float64(t), full=True, **SK_SSIM)
    crop = full[5:-5, 5:-5].mean(-1)
    ref = crop[mask[5:-5, 5:-5]].mean()
    assert abs(float(M.ssim(f32(p), f32(t), jnp.asarray(mask), padding="valid")) - ref) <= 1e-5


@pytest.mark.parametrize("padding", ["zero", "valid"])
def test_all_true_mask_gives_both(padding):
    p, t = _structured(26, 31, 3, 7)
    ones = jnp.ones((26, 31), bool)
    assert abs(float(M.psnr(f32(p), f32(t), ones)) - float(M.psnr(f32(p), f32(t)))) <= 1e-5
    both = float(M.ssim(f32(p), f32(t), padding=padding))
    assert abs(float(M.ssim(f32(p), f32(t), ones, padding=padding)) - both) <= 1e-6
    out = M.image_metrics(f32(p), f32(t), ones, padding=padding)
    assert abs(float(out["ssim_vis"]) - both) <= 1e-6 and abs(float(out["ssim"]) - both) <= 1e-6
    assert math.isnan(float(out["ssim_invis"]))


def test_vis_and_invis_partition_both():
    """With zero padding Vis and InVis split the pixels Both averages: N·Both = N_vis·Vis + N_invis·InVis,
    for SSIM as for the MSE under PSNR."""
    p, t = _random((3, 16, 19, 3), 41)
    vis = np.random.default_rng(42).random((3, 16, 19)) < 0.3
    vis[0] = _frame(16, 19)  # one image whose Vis pixels all lie in the 5-px border
    out = {k: np.asarray(v, np.float64) for k, v in M.image_metrics(f32(p), f32(t), jnp.asarray(vis)).items()}
    n_vis = vis.sum(axis=(1, 2))
    n = 16 * 19
    np.testing.assert_allclose(n * out["ssim"], n_vis * out["ssim_vis"] + (n - n_vis) * out["ssim_invis"],
                               rtol=1e-5)
    mse = 10.0 ** (-out["psnr"] / 10)
    mse_split = (n_vis * 10.0 ** (-out["psnr_vis"] / 10) + (n - n_vis) * 10.0 ** (-out["psnr_invis"] / 10)) / n
    np.testing.assert_allclose(mse, mse_split, rtol=1e-5)


def test_border_masks_are_counted():
    """A mask confined to the 5-px border scikit-image's SSIM drops: finite with zero padding, equal to
    the naive map there; NaN (nothing left) with padding="valid"."""
    p, t = _random((2, 16, 18, 3), 9)
    frame = _frame(16, 18)
    corner = np.zeros((16, 18), bool)
    corner[0, 0] = True
    masks = jnp.asarray(np.stack([frame, corner]))
    got = np.asarray(M.ssim(f32(p), f32(t), masks))
    assert np.all(np.isfinite(got))
    ref0 = naive_ssim_zero_map(np.float32(p[0]), np.float32(t[0]))
    ref1 = naive_ssim_zero_map(np.float32(p[1]), np.float32(t[1]))
    np.testing.assert_allclose(got, [naive_masked_mean(ref0, frame), ref1[0, 0]], atol=2e-6)
    assert np.all(np.isnan(np.asarray(M.ssim(f32(p), f32(t), masks, padding="valid"))))
    grad = np.asarray(jax.grad(lambda x: jnp.sum(M.ssim(x, f32(t), masks)))(f32(p)))
    assert np.all(np.isfinite(grad)) and np.any(grad[0] != 0) and np.any(grad[1] != 0)
    # the corner pixel's window covers rows and columns 0..5 only
    assert np.all(grad[1, 6:] == 0) and np.all(grad[1, :, 6:] == 0)


def test_empty_mask_is_nan_with_a_zero_gradient():
    p, t = _random((2, 14, 14, 1), 9)
    empty = jnp.zeros((2, 14, 14), bool)
    assert np.all(np.isnan(np.asarray(M.psnr(f32(p), f32(t), empty))))
    for padding in ("zero", "valid"):
        assert np.all(np.isnan(np.asarray(M.ssim(f32(p), f32(t), empty, padding=padding))))
        grad = jax.grad(lambda x, padding=padding: jnp.sum(M.ssim(x, f32(t), empty, padding=padding)))(f32(p))
        assert np.all(np.asarray(grad) == 0)
    border_only = jnp.asarray(np.broadcast_to(_frame(14, 14), (2, 14, 14)))
    assert np.all(np.isfinite(np.asarray(M.psnr(f32(p), f32(t), border_only))))


def test_image_metrics_vis_invis():
    p, t = _random((2, 3, 18, 20, 3), 10)
    rng = np.random.default_rng(11)
    vis = jnp.asarray(rng.random((2, 3, 18, 20)) < 0.5)
    out = M.image_metrics(f32(p), f32(t), vis)
    assert set(out) == {"psnr", "ssim", "psnr_vis", "psnr_invis", "ssim_vis", "ssim_invis"}
    for k, v in out.items():
        assert v.shape == (2, 3), k
    np.testing.assert_allclose(out["psnr_vis"], M.psnr(f32(p), f32(t), vis), atol=1e-6)
    np.testing.assert_allclose(out["ssim_invis"], M.ssim(f32(p), f32(t), ~vis), atol=1e-6)
    np.testing.assert_allclose(out["ssim"], M.ssim(f32(p), f32(t)), atol=1e-6)
    valid = M.image_metrics(f32(p), f32(t), vis, padding="valid")
    np.testing.assert_allclose(valid["ssim_vis"], M.ssim(f32(p), f32(t), vis, padding="valid"), atol=1e-6)
    assert set(M.image_metrics(f32(p), f32(t))) == {"psnr", "ssim"}


def test_masked_ssim_sees_exactly_the_window_neighbourhood_of_the_mask():
    """The SSIM map at a pixel is a function of pred and target within Chebyshev distance 5 of it, masked
    or not (zero padding beyond the image). So masked SSIM depends on exactly the mask dilated by the
    11×11 window: changing both images everywhere outside it leaves the value unchanged up to rounding
    (float64: 1e-12; the images' means, a shift that cancels exactly, change), while changing one
    unmasked pixel at distance 5 changes it."""
    h, w = 30, 28
    mask = np.zeros((h, w), bool)
    mask[12:15, 10:14] = True
    mask[0:2, 20:23] = True  # on the top edge: its windows reach into the zero padding
    near = scipy.ndimage.binary_dilation(mask, np.ones((11, 11), bool))
    assert near.sum() < h * w / 2
    p, t = _random((h, w, 3), 43)
    q, u = _random((h, w, 3), 44)
    far = ~near[..., None]
    with jax.enable_x64(True):
        pp, tt = jnp.asarray(p), jnp.asarray(t)
        base = float(M.ssim(pp, tt, jnp.asarray(mask)))
        moved = float(M.ssim(jnp.asarray(np.where(far, q, p)), jnp.asarray(np.where(far, u, t)), jnp.asarray(mask)))
        assert abs(moved - base) <= 1e-12
        for (i, j), changes in (((12 - 5, 11), True), ((12 - 6, 11), False), ((14, 13 + 5), True)):
            assert not mask[i, j]
            p2 = p.copy()
            p2[i, j] = 1.0 - p2[i, j]
            diff = abs(float(M.ssim(jnp.asarray(p2), tt, jnp.asarray(mask))) - base)
            assert (diff > 1e-6) if changes else (diff <= 1e-12), ((i, j), diff)


def test_masked_gradients_are_exactly_zero_outside_the_mask():
    p, t = _random((24, 24, 3), 12)
    mask = np.zeros((24, 24), bool)
    mask[6:9, 7:11] = True
    g_psnr = np.asarray(jax.grad(lambda x: M.psnr(x, f32(t), jnp.asarray(mask)))(f32(p)))
    assert np.all(g_psnr[~mask] == 0) and np.all(g_psnr[mask] != 0)
    g_ssim = np.asarray(jax.grad(lambda x: M.ssim(x, f32(t), jnp.asarray(mask)))(f32(p)))
    assert np.all(np.isfinite(g_ssim))
    # a pixel influences SSIM at pixels within 5 (Chebyshev) of itself
    near = np.zeros((24, 24), bool)
    near[6 - 5 : 9 + 5, 7 - 5 : 11 + 5] = True
    assert np.all(g_ssim[~near] == 0)
    assert np.any(g_ssim[near] != 0)


@pytest.mark.parametrize("padding", ["zero", "valid"])
def test_gradients_match_finite_differences(padding):
    p, t = _random((13, 14, 2), 13)
    with jax.enable_x64(True):
        pp, tt = jnp.asarray(p, jnp.float64), jnp.asarray(t, jnp.float64)
        mask = jnp.asarray(np.random.default_rng(14).random((13, 14)) < 0.6)
        fns = [lambda x: M.ssim(x, tt, mask, padding=padding), lambda x: M.ssim(x, tt, padding=padding)]
        if padding == "zero":
            fns.append(lambda x: M.psnr(x, tt, mask))
        for fn in fns:
            g = np.asarray(jax.grad(fn)(pp))
            rng = np.random.default_rng(15)
            idx_list = [tuple(rng.integers(0, s) for s in p.shape) for _ in range(4)] + [(0, 0, 1), (12, 2, 0)]
            for idx in idx_list:
                e = np.zeros(p.shape)
                e[idx] = 1e-6
                fd = (float(fn(pp + e)) - float(fn(pp - e))) / 2e-6
                assert abs(fd - g[idx]) <= 1e-6 * max(1.0, abs(fd)), (idx, fd, g[idx])


# --------------------------------------------------------------------------------------------------
# The shared evaluator's SSIM


def test_view_synthesis_evaluator_border_and_ssim_padding():
    """``border`` crops before any metric, so the cropped pixels influence nothing; ``ssim_padding``
    reaches `metrics.ssim`."""
    p, t = _random((2, 24, 26, 3), 45)
    b = 3
    pred, target = np.array(p), np.array(t)
    pred2, target2 = pred.copy(), target.copy()
    edge = _frame(24, 26, b)
    pred2[:, edge], target2[:, edge] = 1.0 - pred2[:, edge], 0.5  # only the cropped border differs
    inner = (slice(None), slice(b, -b), slice(b, -b))
    for padding in ("zero", "valid"):
        ev = evaluation.view_synthesis_evaluator(vis_masks=False, border=b, ssim_padding=padding)
        out = ev.per_batch({"image": f32(target)}, {"image": f32(pred)})
        out2 = ev.per_batch({"image": f32(target2)}, {"image": f32(pred2)})
        for k in ("psnr", "ssim"):
            np.testing.assert_allclose(np.asarray(out[k]), np.asarray(out2[k]), atol=1e-6)
        ref = M.ssim(f32(pred[inner]), f32(target[inner]), padding=padding)
        np.testing.assert_allclose(np.asarray(out["ssim"]), np.asarray(ref), atol=1e-6)
    with pytest.raises(ValueError, match="ssim_padding"):
        evaluation.view_synthesis_evaluator(ssim_padding="reflect")


# --------------------------------------------------------------------------------------------------
# Batching, jit, errors


def test_vmap_and_leading_axes_equal_a_python_loop():
    p, t = _random((2, 3, 15, 12, 3), 16)
    batched = np.asarray(M.ssim(f32(p), f32(t)))
    vm = np.asarray(jax.vmap(jax.vmap(M.ssim))(f32(p), f32(t)))
    loop = np.array([[float(M.ssim(f32(p[i, j]), f32(t[i, j]))) for j in range(3)] for i in range(2)])
    np.testing.assert_allclose(batched, loop, atol=1e-7)
    np.testing.assert_allclose(vm, loop, atol=1e-7)
    vmp = np.asarray(jax.vmap(M.psnr)(f32(p[0]), f32(t[0])))
    np.testing.assert_allclose(vmp, [float(M.psnr(f32(p[0, j]), f32(t[0, j]))) for j in range(3)], atol=1e-5)


def test_jit_does_not_recompile():
    traces = []

    @jax.jit
    def both(p, t, m):
        traces.append(1)
        return M.image_metrics(p, t, m)

    p, t = _random((2, 16, 16, 3), 17)
    m = jnp.asarray(np.random.default_rng(18).random((2, 16, 16)) < 0.5)
    first = both(f32(p), f32(t), m)
    second = both(f32(t), f32(p), ~m)
    assert len(traces) == 1
    np.testing.assert_allclose(first["ssim"], M.ssim(f32(p), f32(t)), atol=1e-6)
    assert second["psnr_vis"].shape == (2,)


def test_bad_inputs_raise_naming_the_argument():
    a = jnp.zeros((16, 16, 3), jnp.float32)
    with pytest.raises(ValueError, match="target"):
        M.psnr(a, jnp.zeros((16, 15, 3), jnp.float32))
    small = jnp.zeros((10, 16, 3), jnp.float32)
    with pytest.raises(ValueError, match="pred"):
        M.ssim(small, small, padding="valid")  # no window fits
    assert abs(float(M.ssim(small, small)) - 1.0) <= 1e-6  # zero padding needs none to fit
    with pytest.raises(ValueError, match="padding"):
        M.ssim(a, a, padding="reflect")
    with pytest.raises(ValueError, match="padding"):
        M.ssim_map(a, a, padding="same")
    with pytest.raises(ValueError, match="pred"):
        M.psnr(jnp.zeros((16, 16), jnp.float32), jnp.zeros((16, 16), jnp.float32))
    with pytest.raises(ValueError, match="pred"):
        M.psnr(jnp.zeros((16, 16, 3), jnp.int32), jnp.zeros((16, 16, 3), jnp.int32))
    with pytest.raises(ValueError, match="mask"):
        M.ssim(a, a, jnp.ones((16, 16, 1), bool))
    with pytest.raises(ValueError, match="mask"):
        M.psnr(a, a, jnp.ones((16, 16), jnp.float32))
    with pytest.raises(ValueError, match="vis_mask"):
        M.image_metrics(a, a, jnp.ones((15, 16), bool))
    with pytest.raises(ValueError, match="target"):
        M.depth_errors(jnp.ones((4, 4)), jnp.ones((4, 5)))


# --------------------------------------------------------------------------------------------------
# Depth errors


def naive_depth_errors(pred, gt, median_scaling):
    h, w = gt.shape
    vals = [(float(pred[i, j]), float(gt[i, j])) for i in range(h) for j in range(w) if gt[i, j] > 0]
    if not vals:
        return [math.nan] * 5
    s = 1.0
    if median_scaling:
        s = float(np.median([g for _, g in vals]) / np.median([p for p, _ in vals]))
    vals = [(p * s, g) for p, g in vals]
    n = len(vals)
    abs_rel = sum(abs(p - g) / g for p, g in vals) / n
    rmse = math.sqrt(sum((p - g) ** 2 for p, g in vals) / n)
    deltas = []
    for k in (1, 2, 3):
        ok = 0
        for p, g in vals:
            ratio = math.inf if p <= 0 else max(p / g, g / p)
            ok += ratio < 1.25**k
        deltas.append(ok / n)
    return [abs_rel, rmse] + deltas


@pytest.mark.parametrize("median_scaling", [False, True])
def test_depth_errors_match_naive(median_scaling):
    rng = np.random.default_rng(19)
    gt = rng.uniform(0.5, 4.0, (3, 9, 11))
    gt[rng.random(gt.shape) < 0.3] = 0.0  # no surface
    gt[2] = 0.0  # an image with no surface at all
    pred = np.abs(gt * rng.uniform(0.6, 1.6, gt.shape) + 0.3 * rng.standard_normal(gt.shape)) * 1.7
    pred[0, 0, :3] = 0.0
    pred[1, 2, :3] = -1.0  # non-positive predictions fail every delta
    out = M.depth_errors(f32(pred), f32(gt), median_scaling=median_scaling)
    for b in range(3):
        ref = naive_depth_errors(np.float32(pred[b]), np.float32(gt[b]), median_scaling)
        got = [float(v[b]) for v in (out.abs_rel, out.rmse, out.delta1, out.delta2, out.delta3)]
        if b == 2:
            assert all(math.isnan(v) for v in got)
        else:
            np.testing.assert_allclose(got, ref, rtol=1e-5)


def test_depth_errors_vmap_equals_loop():
    rng = np.random.default_rng(32)
    gt = rng.uniform(0.5, 4.0, (3, 9, 11))
    pred = gt * rng.uniform(0.7, 1.4, gt.shape)
    batched = M.depth_errors(f32(pred), f32(gt), median_scaling=True)
    vm = jax.vmap(lambda p, g: M.depth_errors(p, g, median_scaling=True))(f32(pred), f32(gt))
    for b in range(3):
        one = M.depth_errors(f32(pred[b]), f32(gt[b]), median_scaling=True)
        for field in DEPTH_FIELDS:
            np.testing.assert_allclose(getattr(batched, field)[b], getattr(one, field), rtol=1e-6)
            np.testing.assert_allclose(getattr(vm, field)[b], getattr(one, field), rtol=1e-6)


DEPTH_FIELDS = ("abs_rel", "rmse", "delta1", "delta2", "delta3", "scale")


def test_median_scaling_recovers_a_scaled_depth_exactly():
    rng = np.random.default_rng(20)
    gt = rng.uniform(1.0, 3.0, (2, 12, 10))
    gt[:, :3] = 0.0
    pred = 0.25 * gt + 7.0 * (gt == 0)  # garbage where there is no surface must not matter
    raw = M.depth_errors(f32(pred), f32(gt))
    np.testing.assert_allclose(raw.abs_rel, 0.75, rtol=1e-6)
    assert np.all(np.asarray(raw.delta3) == 0) and np.all(np.asarray(raw.scale) == 1)
    sc = M.depth_errors(f32(pred), f32(gt), median_scaling=True)
    np.testing.assert_allclose(sc.scale, 4.0, rtol=1e-6)
    np.testing.assert_allclose(sc.abs_rel, 0.0, atol=1e-6)
    np.testing.assert_allclose(sc.rmse, 0.0, atol=1e-5)
    assert np.all(np.asarray(sc.delta1) == 1)


def test_depth_errors_mask_and_median():
    rng = np.random.default_rng(21)
    gt = rng.uniform(1.0, 2.0, (8, 8))
    pred = gt + 0.1
    pred[:, 4:] = 100.0
    mask = np.zeros((8, 8), bool)
    mask[:, :4] = True
    out = M.depth_errors(f32(pred), f32(gt), jnp.asarray(mask))
    np.testing.assert_allclose(float(out.rmse), 0.1, rtol=1e-5)
    for n in (1, 2, 7, 8):
        vals = rng.random((3, 4, 5))
        m = np.zeros((3, 4, 5), bool)
        m.reshape(3, -1)[:, :n] = True
        got = np.asarray(M.masked_median(f32(vals), jnp.asarray(m)))
        np.testing.assert_allclose(got, [np.median(np.float32(vals[i])[m[i]]) for i in range(3)], rtol=1e-6)
    assert np.isnan(float(M.masked_median(f32(vals[0]), jnp.zeros((4, 5), bool))))


# --------------------------------------------------------------------------------------------------
# Sliced Wasserstein distance (PGGAN)


def _reflect(i, n):
    """numpy 'reflect' index (mirror about the edge pixel)."""
    while i < 0 or i >= n:
        i = -i if i < 0 else 2 * (n - 1) - i
    return i


def naive_blur5(img, taps):
    h, w, c = img.shape
    tmp = np.zeros_like(img)
    for i in range(h):
        for j in range(w):
            tmp[i, j] = sum(taps[k] * img[_reflect(i + k - 2, h), j] for k in range(5))
    out = np.zeros_like(img)
    for i in range(h):
        for j in range(w):
            out[i, j] = sum(taps[k] * tmp[i, _reflect(j + k - 2, w)] for k in range(5))
    return out


def naive_laplacian(img, levels):
    taps = np.array([1, 4, 6, 4, 1]) / 16.0
    gauss = [img]
    for _ in range(levels - 1):
        gauss.append(naive_blur5(gauss[-1], taps)[::2, ::2])
    lap = []
    for g, gn in zip(gauss[:-1], gauss[1:]):
        up = np.zeros_like(g)
        for i in range(gn.shape[0]):
            for j in range(gn.shape[1]):
                up[2 * i, 2 * j] = gn[i, j]
        lap.append(g - naive_blur5(up, 2 * taps))
    return lap + [gauss[-1]]


def naive_sw(da, db, dirs):
    total = 0.0
    for th in dirs:
        pa = sorted(float(np.dot(x, th)) for x in da)
        pb = sorted(float(np.dot(x, th)) for x in db)
        total += sum(abs(a - b) for a, b in zip(pa, pb)) / len(pa)
    return total / len(dirs)


def test_laplacian_pyramid_matches_naive_and_reconstructs():
    rng = np.random.default_rng(22)
    img = rng.random((13, 10, 2))
    got = M.laplacian_pyramid(f32(img[None]), 3)
    ref = naive_laplacian(img, 3)
    assert [g.shape[1:3] for g in got] == [(13, 10), (7, 5), (4, 3)]
    for g, r in zip(got, ref):
        np.testing.assert_allclose(np.asarray(g[0]), r, atol=1e-6)
    # collapse: G_l = L_l + up(G_{l+1}), from the coarsest level back to the image
    rec = ref[-1]
    taps = np.array([1, 4, 6, 4, 1]) / 16.0
    for lap in ref[-2::-1]:
        up = np.zeros_like(lap)
        up[::2, ::2] = rec
        rec = lap + naive_blur5(up, 2 * taps)
    np.testing.assert_allclose(rec, img, atol=1e-12)


def test_patches_normalisation_and_sliced_wasserstein_match_naive():
    rng = np.random.default_rng(23)
    imgs = rng.random((3, 9, 8, 2))
    draws = M.swd_draws(jax.random.PRNGKey(0), num_images=3, patches_per_image=400, level_sizes=((9, 8), (5, 4)),
                        patch_size=3, num_projections=6, num_repeats=2, channels=2)
    pa, pb, dirs = (np.asarray(d) for d in draws)
    assert pa.shape == pb.shape == (2, 3, 400, 2) and pa.dtype == np.int32 and dirs.shape == (2, 2, 6, 18)
    for p in (pa, pb):  # every valid corner is drawn, none outside
        assert set(p[0, ..., 0].ravel()) == set(range(7)) and set(p[0, ..., 1].ravel()) == set(range(6))
        assert set(p[1, ..., 0].ravel()) == set(range(3)) and set(p[1, ..., 1].ravel()) == set(range(2))
    assert not np.array_equal(pa, pb)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-6)
    pos = pa[0, :, :4]
    desc = np.asarray(M.extract_patches(f32(imgs), pos, 3))
    pos = np.asarray(pos)
    k = 0
    for n in range(3):
        for q in range(4):
            r, c = pos[n, q]
            ref = [imgs[n, r + a, c + b, ch] for a in range(3) for b in range(3) for ch in range(2)]
            np.testing.assert_allclose(desc[k], ref, atol=1e-7)
            k += 1
    normed = np.asarray(M.normalize_descriptors(f32(desc), 2))
    for ch in range(2):
        vals = np.float64(desc[:, ch::2])
        np.testing.assert_allclose(normed[:, ch::2], (vals - vals.mean()) / vals.std(), atol=1e-5)
    da, db = rng.standard_normal((20, 5)), rng.standard_normal((20, 5))
    dirs = rng.standard_normal((6, 5))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    got = float(M.sliced_wasserstein(f32(da), f32(db), f32(dirs)))
    assert abs(got - naive_sw(np.float32(da), np.float32(db), np.float32(dirs))) <= 1e-5


def test_integer_key_sort_matches_numpy():
    rng = np.random.default_rng(33)
    x = rng.standard_normal((3, 257)) * np.array([[1e-30], [1.0], [1e30]])
    x[0, :4] = [0.0, -0.0, np.inf, -np.inf]
    np.testing.assert_array_equal(np.asarray(masks.sort_last(f32(x))), np.sort(np.float32(x), axis=-1))
    with jax.enable_x64(True):
        np.testing.assert_array_equal(np.asarray(masks.sort_last(jnp.asarray(x))), np.sort(x, axis=-1))


def test_sliced_wasserstein_closed_forms():
    rng = np.random.default_rng(24)
    da = rng.standard_normal((50, 5))
    dirs = rng.standard_normal((6, 5))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    # a permuted copy of the same set: exactly zero
    assert float(M.sliced_wasserstein(f32(da), f32(da[rng.permutation(50)]), f32(dirs))) == 0.0
    # a translated copy: sorting commutes with a shift, so W1 along θ is |θ·m| exactly
    m = rng.standard_normal(5)
    got = float(M.sliced_wasserstein(f32(da), f32(da + m), f32(dirs)))
    np.testing.assert_allclose(got, np.mean(np.abs(dirs @ m)), rtol=1e-4)


def _swd_sets(n, seed, size=32):
    """Sparse images (flat grey with a few bright squares) and white noise: after per-level
    normalisation their patch distributions still differ (heavy-tailed against Gaussian)."""
    rng = np.random.default_rng(seed)
    sparse = np.full((n, size, size, 3), 0.5) + 0.02 * rng.standard_normal((n, size, size, 3))
    for i in range(n):
        for _ in range(6):
            r, c = rng.integers(0, size - 4, 2)
            sparse[i, r : r + 4, c : c + 4] = rng.random(3)
    return sparse, rng.random((n, size, size, 3))


SWD_SMALL = dict(patches_per_image=5, patch_size=7, num_projections=8, num_repeats=2, min_resolution=8)


def test_swd_matches_naive_pipeline():
    """The whole pipeline against the naive stages, with the documented key derivation."""
    sparse, white = _swd_sets(3, 25, size=16)
    key = jax.random.PRNGKey(3)
    got = np.asarray(M.sliced_wasserstein_distance(f32(sparse), f32(white), key=key, **SWD_SMALL))
    assert got.shape == (2,)
    draws = M.swd_draws(key, num_images=3, patches_per_image=5, level_sizes=((16, 16), (8, 8)), patch_size=7,
                        num_projections=8, num_repeats=2, channels=3)
    dirs = np.asarray(draws.directions)
    for level in range(2):
        descs = []
        for imgs, pos in ((sparse, draws.positions_a), (white, draws.positions_b)):
            pyr = [naive_laplacian(np.float64(np.float32(im)), 2)[level] for im in imgs]
            pos = np.asarray(pos)[level]
            d = np.array([pyr[n][r : r + 7, c : c + 7].reshape(-1) for n in range(3) for r, c in pos[n]])
            for ch in range(3):
                d[:, ch::3] = (d[:, ch::3] - d[:, ch::3].mean()) / d[:, ch::3].std()
            descs.append(d)
        ref = np.mean([naive_sw(*descs, dirs[level, r]) for r in range(2)])
        np.testing.assert_allclose(got[level], ref, rtol=1e-4)


def test_swd_separates_distributions():
    sparse, white = _swd_sets(16, 26)
    kw = dict(patches_per_image=128, num_projections=64, num_repeats=2, min_resolution=8)
    key = jax.random.PRNGKey(4)
    same = np.asarray(M.sliced_wasserstein_distance(f32(sparse), f32(sparse), key=key, **kw))
    other = np.asarray(M.sliced_wasserstein_distance(f32(sparse), f32(white), key=key, **kw))
    assert same.shape == other.shape == (3,)  # 32², 16², 8²
    # identical sets differ only by the patch sampling; a different distribution scores far higher
    assert np.all(other > 2 * same) and np.mean(other / same) > 3
    with pytest.raises(ValueError, match="images_b"):
        M.sliced_wasserstein_distance(f32(sparse), f32(sparse[:8]), key=key)
    with pytest.raises(ValueError, match="normalize"):
        M.sliced_wasserstein_distance(f32(sparse), f32(sparse), key=key, normalize="none")


def test_swd_sampling_noise_vanishes_and_normalisation_modes():
    sparse, _ = _swd_sets(3, 25, size=16)  # the sets and settings of the pipeline test: one compilation
    key = jax.random.PRNGKey(5)
    few = np.asarray(M.sliced_wasserstein_distance(f32(sparse), f32(sparse), key=key, **SWD_SMALL))
    many_kw = dict(SWD_SMALL, patches_per_image=512)
    many = np.asarray(M.sliced_wasserstein_distance(f32(sparse), f32(sparse), key=key, **many_kw))
    assert np.all(many < few / 3)  # identical sets: zero up to sampling
    # a brightness shift: invisible to PGGAN's per-set normalisation, caught by the pooled one
    bright = f32(sparse + 0.2)
    sep = np.asarray(M.sliced_wasserstein_distance(f32(sparse), bright, key=key, **many_kw))
    np.testing.assert_allclose(sep, many, atol=1e-4)
    joint_kw = dict(many_kw, normalize="joint")
    joint_same = np.asarray(M.sliced_wasserstein_distance(f32(sparse), f32(sparse), key=key, **joint_kw))
    joint_shift = np.asarray(M.sliced_wasserstein_distance(f32(sparse), bright, key=key, **joint_kw))
    assert joint_shift[-1] > 5 * joint_same[-1]  # the coarsest level keeps the mean


# --------------------------------------------------------------------------------------------------
# FID / KID with a fixed random-projection feature network


def _feature_fn(in_dim, out_dim=8, seed=28):
    proj = np.random.default_rng(seed).standard_normal((in_dim, out_dim)) / math.sqrt(in_dim)
    proj = f32(proj)

    def fn(images):
        return jnp.tanh(jnp.matmul(images.reshape(images.shape[0], -1), proj, precision="highest") * 4.0)

    return fn


def ref_fid(fa, fb):
    mu_a, mu_b = fa.mean(0), fb.mean(0)
    ca, cb = np.cov(fa, rowvar=False), np.cov(fb, rowvar=False)
    covmean = scipy.linalg.sqrtm(ca @ cb).real
    return float(np.sum((mu_a - mu_b) ** 2) + np.trace(ca + cb - 2 * covmean))


def naive_mmd2(x, y):
    d = x.shape[1]
    k = lambda a, b: (float(np.dot(a, b)) / d + 1) ** 3  # noqa: E731
    m, n = len(x), len(y)
    sxx = sum(k(x[i], x[j]) for i in range(m) for j in range(m) if i != j) / (m * (m - 1))
    syy = sum(k(y[i], y[j]) for i in range(n) for j in range(n) if i != j) / (n * (n - 1))
    sxy = sum(k(x[i], y[j]) for i in range(m) for j in range(n)) / (m * n)
    return sxx + syy - 2 * sxy


def test_fid_against_scipy_sqrtm():
    rng = np.random.default_rng(29)
    a = rng.random((40, 6, 5, 3))
    b = np.clip(rng.random((40, 6, 5, 3)) * 0.8 + 0.15, 0, 1)
    fn = _feature_fn(90)
    fa, fb = np.asarray(fn(f32(a)), np.float64), np.asarray(fn(f32(b)), np.float64)
    ref = ref_fid(fa, fb)
    got = float(M.fid(f32(a), f32(b), fn, batch_size=16))  # 40 = 16 + 16 + 8: a ragged last batch
    np.testing.assert_allclose(got, ref, rtol=1e-3)
    with jax.enable_x64(True):
        got64 = float(M.frechet_distance(jnp.asarray(fa), jnp.asarray(fb)))
    np.testing.assert_allclose(got64, ref, rtol=1e-8)
    assert abs(float(M.frechet_distance(f32(fa), f32(fa)))) <= 1e-4


def test_kid_against_naive_loops():
    rng = np.random.default_rng(30)
    fa = rng.standard_normal((12, 5))
    fb = rng.standard_normal((10, 5)) + 0.5
    got = float(M.kernel_distance(f32(fa), f32(fb), subset_size=None))
    np.testing.assert_allclose(got, naive_mmd2(fa, fb), rtol=1e-4)
    # through a feature network, with the subset protocol
    imgs_a, imgs_b = rng.random((12, 4, 4, 1)), rng.random((12, 4, 4, 1)) ** 2
    fn = _feature_fn(16, 4)
    key = jax.random.PRNGKey(6)
    got = float(M.kid(f32(imgs_a), f32(imgs_b), fn, key=key, num_subsets=4, subset_size=6, batch_size=5))
    feats_a, feats_b = np.asarray(fn(f32(imgs_a)), np.float64), np.asarray(fn(f32(imgs_b)), np.float64)
    idx = M.kid_subset_indices(key, num_a=12, num_b=12, num_subsets=4, subset_size=6)
    ia, ib = (np.asarray(i) for i in idx)
    assert ia.shape == ib.shape == (4, 6) and all(len(set(r)) == 6 for r in np.concatenate([ia, ib]))
    ref = np.mean([naive_mmd2(feats_a[ia[s]], feats_b[ib[s]]) for s in range(4)])
    np.testing.assert_allclose(got, ref, rtol=1e-4)
    with pytest.raises(ValueError, match="key"):
        M.kernel_distance(f32(fa), f32(fb), subset_size=5)
    with pytest.raises(ValueError, match="subset_size"):
        M.kernel_distance(f32(fa), f32(fb), key=jax.random.PRNGKey(0), subset_size=1)
    with pytest.raises(ValueError, match="features_b"):
        M.frechet_distance(f32(fa), f32(fb[:, :4]))
    with pytest.raises(ValueError, match="feature_fn"):
        M.fid(f32(imgs_a), f32(imgs_b), lambda x: x)
