"""Camera-control measures of RGBD generators (nvs_jax.rgbdgan_measures).

Closed forms for the pose accuracy (a sign-flipped, offset copy of the commands is perfect; a known
flip is a flip), ground-truth renders of the ``category`` cars for the learned and the geometric
measures (the regressor beats chance on held-out cars; the true camera change explains a pair better
than the reversed one; collapsed depths read as degenerate), naive NumPy loops for the depth
statistics. Each test names what would break it. 32² images, one regressor fit shared by the tests.
"""

import numpy as np
import pytest

import jax

from nvs_jax import camera
from nvs_jax import rgbdgan_measures as M

S = 32
FOV = 40.0  # the category family's (nvs_jax.data.generation.DEFAULTS)
DELTA = 0.3
PAIRS = 4


def _key(i):
    # The trainer's PRNG (train.KEY_IMPL): the regressor's init compiles ~4x faster with it on CPU.
    return jax.random.key(i, impl="rbg")


def _wrap(x):
    return (x + np.pi) % (2 * np.pi) - np.pi


# --------------------------------------------------------------------------------------------------
# Ground-truth renders


@pytest.fixture(scope="module")
def cars():
    """Procedural cars of the category family (`scenes.car_scene`, what `generate("category")` renders),
    32², fov 40°, distance 1, elevation within ±17.5°, rendered as `generate` renders them (znear 0.05):
    train = 40 cars × 5 views, held-out = 16 other cars × 2 views, and a ``render(az, el)`` of 4 further
    cars (row i = car i) for the pair measures. ~5 s."""
    from nvs_jax.data import scenes
    from nvs_jax.data.render import Renderer

    k = camera.intrinsics_from_fov(FOV, (S, S)).astype(np.float32)
    lim = np.deg2rad(17.5)

    with Renderer((S, S)) as r:
        def views(car_ids, n, seed):
            rng = np.random.default_rng(seed)
            out = {"rgb": [], "depth": [], "az": [], "el": []}
            for c in car_ids:
                spec = scenes.car_scene(np.random.default_rng(c))
                for _ in range(n):
                    a, e = rng.uniform(-np.pi, np.pi), rng.uniform(-lim, lim)
                    rgb, d = r.render(spec, camera.spherical_pose(a, e, 1.0), k, znear=0.05, zfar=100.0)
                    for name, v in (("rgb", rgb), ("depth", d), ("az", a), ("el", e)):
                        out[name].append(v)
            return {n_: np.asarray(np.stack(v) if n_ in ("rgb", "depth") else v, np.float32)
                    for n_, v in out.items()}

        pair_specs = [scenes.car_scene(np.random.default_rng(1000 + i)) for i in range(PAIRS)]

        def render(az, el):
            got = [r.render(spec, camera.spherical_pose(float(a), float(e), 1.0), k, znear=0.05, zfar=100.0)
                   for spec, a, e in zip(pair_specs, az, el)]
            return (np.stack([g[0] for g in got]).astype(np.float32),
                    np.stack([g[1] for g in got]).astype(np.float32))

        yield {"k": k, "train": views(range(40), 5, 0), "test": views(range(100, 116), 2, 1), "render": render}


@pytest.fixture(scope="module")
def pairs(cars):
    """The 4 pair cars at (a, e) and (a + Δ, e), Δ = 0.3 rad, with their cameras."""
    rng = np.random.default_rng(7)
    az = rng.uniform(-np.pi, np.pi, PAIRS).astype(np.float32)
    el = rng.uniform(-0.25, 0.25, PAIRS).astype(np.float32)
    rgb1, d1 = cars["render"](az, el)
    rgb2, d2 = cars["render"](az + DELTA, el)
    c2w1 = np.stack([camera.spherical_pose(a, e, 1.0) for a, e in zip(az, el)]).astype(np.float32)
    return dict(rgb1=rgb1, d1=d1, rgb2=rgb2, d2=d2, c2w1=c2w1, az=az, el=el)


@pytest.fixture(scope="module")
def regressor(cars):
    tr = cars["train"]
    return M.fit_pose_regressor(tr["rgb"], tr["az"], tr["el"], key=_key(0), steps=300)


# --------------------------------------------------------------------------------------------------
# Pose accuracy: closed forms


@pytest.mark.parametrize("sign", [1, -1])
def test_pose_accuracy_absorbs_a_global_sign_and_offset(sign):
    """Predictions that are the commands turned the other way (sign −1) and rotated by 2.5 rad have
    zero error after alignment, with the sign and offset found; unaligned they are far off (breaks if
    the sign search or the circular-mean offset is dropped, or the offset is an arithmetic mean)."""
    rng = np.random.default_rng(0)
    cmd_az, cmd_el = rng.uniform(-np.pi, np.pi, 50), rng.uniform(-0.3, 0.3, 50)
    pred_az = _wrap(sign * cmd_az + 2.5)
    acc = M.pose_accuracy(pred_az, cmd_el, cmd_az, cmd_el)
    assert acc["sign"] == sign
    np.testing.assert_allclose(acc["offset_deg"], np.rad2deg(2.5), atol=1e-6)
    np.testing.assert_allclose(acc["azimuth_error_deg"], 0.0, atol=1e-6)
    assert acc["flip_rate"] == 0.0 and acc["mean_elevation_error_deg"] == 0.0
    assert acc["azimuth_error_deg"].shape == (50,) and acc["flipped"].dtype == bool
    raw = M.pose_accuracy(pred_az, cmd_el, cmd_az, cmd_el, align=False)
    assert raw["mean_azimuth_error_deg"] > 30.0 and raw["sign"] == 1 and raw["offset_deg"] == 0.0


def test_pose_accuracy_counts_front_back_flips():
    """Every prediction half a turn off (unaligned) is a flip: flip rate 1, azimuth error 180°, error
    modulo 180° zero. With alignment, flipping 30 % of otherwise exact predictions leaves the offset at
    0 and flags exactly those (breaks if the flip test or the mod-180 fold is wrong, or if aligning
    absorbed the minority of flips)."""
    rng = np.random.default_rng(1)
    cmd_az, el = rng.uniform(-np.pi, np.pi, 40), np.zeros(40)
    acc = M.pose_accuracy(_wrap(cmd_az + np.pi), el, cmd_az, el, align=False)
    assert acc["flip_rate"] == 1.0
    np.testing.assert_allclose(acc["azimuth_error_deg"], 180.0, atol=1e-6)
    np.testing.assert_allclose(acc["azimuth_error_mod180_deg"], 0.0, atol=1e-6)
    flip = np.zeros(40, bool)
    flip[rng.permutation(40)[:12]] = True
    noise = np.deg2rad(rng.uniform(-10, 10, 40))  # off by up to 10°: still no flip
    acc = M.pose_accuracy(_wrap(cmd_az + noise + np.pi * flip), el, cmd_az, el)
    assert acc["sign"] == 1 and abs(acc["offset_deg"]) < 5.0
    np.testing.assert_array_equal(acc["flipped"], flip)
    np.testing.assert_allclose(acc["flip_rate"], 0.3)
    assert np.all(acc["azimuth_error_mod180_deg"] < 15.0)
    assert acc["mean_azimuth_error_deg"] > 50.0


def test_mod180_error_has_its_own_front_back_blind_fit():
    """Half the poses read 10° past the (sign +1, offset 2.5 rad) command and half 170° past it, as when
    a regressor or generator does not tell front from back: the full-circle mean offset points 90° away
    and folds every error to 80°, worse than chance; the mod-180 fit (doubled angles) finds the offset
    modulo 180° and an error of 10° (breaks if it fits single angles, or reuses the full-circle offset)."""
    cmd_az, el = np.linspace(-np.pi, np.pi, 40, endpoint=False) + 0.01, np.zeros(40)  # even: sign −1 fits nothing
    flip = np.arange(40) % 2 == 1
    pred = _wrap(cmd_az + 2.5 + np.deg2rad(np.where(flip, 170.0, 10.0)))
    acc = M.pose_accuracy(pred, el, cmd_az, el)
    np.testing.assert_allclose(acc["azimuth_error_mod180_deg"], 80.0, atol=1e-4)
    np.testing.assert_allclose(acc["azimuth_error_mod180_aligned_deg"], 10.0, atol=1e-4)
    np.testing.assert_allclose(acc["mean_azimuth_error_mod180_aligned_deg"], 10.0, atol=1e-4)
    assert acc["sign_mod180"] == 1
    np.testing.assert_allclose(acc["offset_mod180_deg"], np.rad2deg(2.5) - 180.0, atol=1e-4)
    raw = M.pose_accuracy(pred, el, cmd_az, el, align=False)  # the floor's convention: no fit at all
    np.testing.assert_allclose(raw["azimuth_error_mod180_aligned_deg"], raw["azimuth_error_mod180_deg"])
    assert raw["sign_mod180"] == 1 and raw["offset_mod180_deg"] == 0.0
    sh = M.shuffled_pose_accuracy(pred, el, cmd_az, el, rng=np.random.default_rng(0), permutations=2)
    assert sh["azimuth_error_mod180_aligned_deg"].shape == (2, 40) and sh["offset_mod180_deg"].shape == (2,)
    assert sh["mean_azimuth_error_mod180_aligned_deg"] > 25.0


def test_shuffled_control_is_chance_level():
    """Perfect predictions score 0 and their shuffled control ~90° (half the errors past 90°: flip rate
    ~0.5), reproducibly for one rng seed (breaks if the commands are not permuted, or only their azimuths are:
    the elevation error would stay 0)."""
    rng = np.random.default_rng(2)
    az, el = rng.uniform(-np.pi, np.pi, 400), rng.uniform(-0.3, 0.3, 400)
    assert M.pose_accuracy(az, el, az, el)["mean_azimuth_error_deg"] < 1e-6
    sh = M.shuffled_pose_accuracy(az, el, az, el, rng=np.random.default_rng(0), permutations=3)
    assert 75.0 < sh["mean_azimuth_error_deg"] < 95.0 and 0.4 < sh["flip_rate"] < 0.6
    assert sh["mean_elevation_error_deg"] > 3.0
    assert sh["azimuth_error_deg"].shape == (3, 400) and sh["sign"].shape == (3,)
    again = M.shuffled_pose_accuracy(az, el, az, el, rng=np.random.default_rng(0), permutations=3)
    np.testing.assert_array_equal(sh["azimuth_error_deg"], again["azimuth_error_deg"])


def test_pose_errors_name_the_argument():
    a = np.zeros(5)
    with pytest.raises(ValueError, match="cmd_el"):
        M.pose_accuracy(a, a, a, np.zeros(4))
    with pytest.raises(ValueError, match="pred_az"):
        M.pose_accuracy(np.array([0.0, np.nan, 0, 0, 0]), a, a, a)
    with pytest.raises(ValueError, match="pred_el"):
        M.pose_accuracy(a, np.zeros((5, 1)), a, a)
    with pytest.raises(ValueError, match="rng"):
        M.shuffled_pose_accuracy(a, a, a, a, rng=0)
    with pytest.raises(ValueError, match="images"):
        M.fit_pose_regressor(np.full((2, 8, 8, 3), 1.5, np.float32), a[:2], a[:2], key=_key(0))
    with pytest.raises(ValueError, match="elevation"):
        M.fit_pose_regressor(np.zeros((2, 8, 8, 3), np.float32), a[:2], a[:3], key=_key(0))
    with pytest.raises(ValueError, match="steps"):
        M.fit_pose_regressor(np.zeros((2, 8, 8, 3), np.float32), a[:2], a[:2], key=_key(0), steps=0)
    with pytest.raises(ValueError, match="key"):
        M.fit_pose_regressor(np.zeros((2, 8, 8, 3), np.float32), a[:2], a[:2], key=0)
    with pytest.raises(ValueError, match="params"):
        M.predict_pose({"conv0": {}}, np.zeros((2, 8, 8, 3), np.float32))


# --------------------------------------------------------------------------------------------------
# Pose regressor on ground-truth renders


def test_regressor_beats_the_shuffled_control_on_held_out_cars(cars, regressor):
    """Trained 300 steps on 40 cars, the regressor reads the azimuth of 16 unseen cars modulo 180° and
    their elevation far better than chance (the same predictions against shuffled cameras) -- this
    held-out error is the floor an experiment reports -- and its training images nearly exactly. Front
    and back of an unseen car are told apart no better than its near-symmetry allows, so the full
    azimuth error is not asserted (breaks if the targets or the decoding mix up cos and sin or the two
    harmonics, or the batches pair images with other images' cameras)."""
    te, tr = cars["test"], cars["train"]
    pa, pe = M.predict_pose(regressor, te["rgb"])
    assert pa.shape == (32,) and np.all(np.abs(pa) <= np.pi)
    acc = M.pose_accuracy(pa, pe, te["az"], te["el"], align=False)
    chance = M.shuffled_pose_accuracy(pa, pe, te["az"], te["el"], rng=np.random.default_rng(0), permutations=10,
                                      align=False)
    assert acc["mean_azimuth_error_mod180_deg"] < 0.4 * chance["mean_azimuth_error_mod180_deg"], (acc, chance)
    assert acc["mean_elevation_error_deg"] < 0.6 * chance["mean_elevation_error_deg"], (acc, chance)
    fit = M.pose_accuracy(*M.predict_pose(regressor, tr["rgb"][:64]), tr["az"][:64], tr["el"][:64], align=False)
    assert fit["mean_azimuth_error_mod180_deg"] < 10.0 and fit["flip_rate"] < 0.2, fit
    # predict_pose pads its last chunk: any chunk size gives the same answer
    pa2, _ = M.predict_pose(regressor, te["rgb"], batch_size=5)
    np.testing.assert_allclose(pa2, pa, atol=1e-5)
    with pytest.raises(ValueError, match="images"):
        M.predict_pose(regressor, te["rgb"][:, :16, :16])


def test_camera_following_passes_cars_that_turn_and_fails_cars_that_do_not(cars, regressor):
    """`rgbdgan_curriculum.camera_following`, the curriculum's switch: 16 true renders at the commanded
    cameras pass (error far below chance, p < 0.05); the same cars drawn at one azimuth whatever the
    command fail (breaks if the readings and their chance level trade places or the commands reach the
    render shuffled)."""
    from nvs_jax import rgbdgan_curriculum as rc

    def render(turn):
        def fn(az, el, seeds):
            assert np.all(seeds == np.arange(rc.FOLLOW_SEED, rc.FOLLOW_SEED + len(az)))
            a = az if turn else np.zeros_like(az)
            return np.concatenate([cars["render"](a[i:i + PAIRS], el[i:i + PAIRS])[0]
                                   for i in range(0, len(az), PAIRS)])
        return fn

    lim = (-np.deg2rad(17.5), np.deg2rad(17.5))
    follows = rc.camera_following(render(True), regressor, (-np.pi, np.pi), lim, n=16)
    assert follows["passed"] and follows["p"] < 0.01 and follows["az_err"] < 0.6 * follows["chance"], follows
    still = rc.camera_following(render(False), regressor, (-np.pi, np.pi), lim, n=16)
    assert not still["passed"] and still["p"] > 0.05, still
    with pytest.raises(ValueError, match="alpha"):
        rc.camera_following(render(True), regressor, (-np.pi, np.pi), lim, n=4, alpha=0.0)


# --------------------------------------------------------------------------------------------------
# Consistency at ±Δ


def _rel(res, name):
    return res["reversed"][name] - res["forward"][name]


def test_consistency_prefers_the_true_camera_change_on_ground_truth(cars, pairs):
    """Ground-truth RGBD pairs at Δ = 0.3 rad: every pair is more consistent under +Δ than under −Δ, in
    colour and in depth, with a usable valid share (breaks if the forward camera is turned the wrong
    way, the reversed one is not reversed, or the errors are not over valid pixels)."""
    p = pairs
    res = M.consistency_forward_reversed(p["rgb1"], p["d1"], p["rgb2"], p["d2"], cars["k"], p["c2w1"], DELTA)
    fwd, rev = res["forward"], res["reversed"]
    assert fwd["rgb_error"].shape == (PAIRS,) and fwd["defined"] == PAIRS
    assert np.all(fwd["rgb_error"] < 0.6 * rev["rgb_error"]), res
    assert np.all(fwd["depth_error"] < 0.3 * rev["depth_error"]), res
    assert res["forward_better_rate"] == 1.0
    np.testing.assert_allclose(res["rgb_difference"], rev["rgb_error"] - fwd["rgb_error"])
    assert np.all(fwd["valid_fraction"] > 0.05) and np.all(fwd["valid_fraction"] <= np.mean(p["d1"] > 0) + 0.2)
    assert fwd["mean_depth_error"] < 0.01  # GT depth: only interpolation at the silhouettes remains
    # consistency_at_delta at the forward camera is the forward half
    c2w2 = np.stack([camera.spherical_pose(a + DELTA, e, 1.0) for a, e in zip(p["az"], p["el"])]).astype(np.float32)
    direct = M.consistency_at_delta(p["rgb1"], p["d1"], p["rgb2"], p["d2"], cars["k"], p["c2w1"], c2w2)
    np.testing.assert_allclose(direct["rgb_error"], fwd["rgb_error"], rtol=1e-3, atol=1e-5)


def test_collapsed_depth_reads_as_degenerate(cars, pairs):
    """RGBD-GAN's initial (and, without the 3D loss, final) depth is a constant 1: then the depth error
    is the same at +Δ and −Δ and the colour preference shrinks to a fraction of the ground truth's; a
    depth collapsed onto the camera (0.02) leaves no valid pixel, so the errors are NaN, not the 0 a
    loss would read (breaks if pairs without valid pixels report 0, or the valid share is not counted)."""
    p, k = pairs, cars["k"]
    gt = M.consistency_forward_reversed(p["rgb1"], p["d1"], p["rgb2"], p["d2"], k, p["c2w1"], DELTA)
    one = np.ones_like(p["d1"])
    flat = M.consistency_forward_reversed(p["rgb1"], one, p["rgb2"], one, k, p["c2w1"], DELTA)
    np.testing.assert_allclose(_rel(flat, "depth_error"), 0.0, atol=1e-4)
    assert np.all(_rel(gt, "depth_error") > 0.02)
    assert np.mean(_rel(flat, "rgb_error")) < 0.5 * np.mean(_rel(gt, "rgb_error"))
    near = M.consistency_forward_reversed(p["rgb1"], 0.02 * one, p["rgb2"], 0.02 * one, k, p["c2w1"], DELTA)
    for side in ("forward", "reversed"):
        assert np.all(near[side]["valid_fraction"] == 0.0) and near[side]["defined"] == 0
        assert np.all(np.isnan(near[side]["rgb_error"])) and np.isnan(near[side]["mean_rgb_error"])
    assert np.isnan(near["forward_better_rate"])


def test_consistency_of_identical_views_and_masks(cars, pairs):
    """A view against itself at its own camera: zero error over exactly its surface pixels. A mask
    restricts its own view's comparison (depth set to 0 outside it), an empty one leaves nothing valid
    (breaks if a mask is applied inverted or to the other view's depth)."""
    p, k = pairs, cars["k"]
    same = M.consistency_at_delta(p["rgb1"], p["d1"], p["rgb1"], p["d1"], k, p["c2w1"], p["c2w1"])
    np.testing.assert_allclose(same["rgb_error"], 0.0, atol=1e-6)
    np.testing.assert_allclose(same["valid_fraction"], np.mean(p["d1"] > 0, axis=(1, 2)))
    c2w2 = np.stack([camera.spherical_pose(a + DELTA, e, 1.0) for a, e in zip(p["az"], p["el"])]).astype(np.float32)
    left = np.zeros(p["d1"].shape, bool)
    left[:, :, : S // 2] = True
    every = np.ones_like(left)

    def frac(d1, d2, **kw):
        return M.consistency_at_delta(p["rgb1"], d1, p["rgb2"], d2, k, p["c2w1"], c2w2, occlusion_aware=False,
                                      **kw)["valid_fraction"]

    want = frac(np.where(left, p["d1"], 0.0), p["d2"])
    for wrong in (frac(np.where(left, 0.0, p["d1"]), p["d2"]), frac(p["d1"], np.where(left, p["d2"], 0.0))):
        assert np.all(np.abs(wrong - want) > 1e-3), (want, wrong)  # the check can tell them apart
    np.testing.assert_array_equal(frac(p["d1"], p["d2"], mask1=left, mask2=every), want)
    empty = M.consistency_at_delta(p["rgb1"], p["d1"], p["rgb2"], p["d2"], k, p["c2w1"], c2w2,
                                   mask1=~every, mask2=~every)
    assert empty["defined"] == 0 and np.all(empty["valid_fraction"] == 0)


def test_generator_consistency_tells_an_obedient_from_a_mirrored_generator(cars):
    """A "generator" that renders the ground truth at the commanded camera is more consistent forward
    on every pair; one that turns the other way (renders azimuth −a when asked for a) is more
    consistent reversed on every pair (breaks if the second view is generated at a − Δ, or the helper
    scores it at the wrong camera)."""
    render = cars["render"]
    az = np.array([0.4, -1.2, 2.0, 2.9], np.float32)
    el = np.array([0.1, -0.15, 0.0, 0.2], np.float32)
    good = M.generator_consistency(render, az, el, DELTA, cars["k"])
    assert good["forward_better_rate"] == 1.0 and np.all(good["rgb_difference"] > 0)
    mirrored = M.generator_consistency(lambda a, e: render(-a, e), az, el, DELTA, cars["k"])
    assert mirrored["forward_better_rate"] == 0.0 and np.all(mirrored["rgb_difference"] < 0)


def test_consistency_errors_name_the_argument(cars, pairs):
    p, k = pairs, cars["k"]
    args = [p["rgb1"], p["d1"], p["rgb2"], p["d2"], k, p["c2w1"], p["c2w1"]]

    def call(i, value, **kw):
        a = list(args)
        a[i] = value
        return M.consistency_at_delta(*a, **kw)

    with pytest.raises(ValueError, match="rgb2"):
        call(2, p["rgb2"][:3])
    with pytest.raises(ValueError, match="rgb1"):
        call(0, p["rgb1"] * 2.0)
    with pytest.raises(ValueError, match="depth1"):
        call(1, -p["d1"])
    with pytest.raises(ValueError, match="depth2"):
        call(3, p["d2"][:, :16])
    with pytest.raises(ValueError, match="c2w2"):
        call(6, p["c2w1"][:2])
    with pytest.raises(ValueError, match="c2w1"):
        call(5, 2.0 * p["c2w1"])
    with pytest.raises(ValueError, match="intrinsics"):
        call(4, np.zeros((3, 3), np.float32))
    with pytest.raises(ValueError, match="mask1"):
        call(0, p["rgb1"], mask1=np.ones(p["d1"].shape, np.float32))
    with pytest.raises(ValueError, match="delta"):
        M.consistency_forward_reversed(p["rgb1"], p["d1"], p["rgb2"], p["d2"], k, p["c2w1"], 0.0)
    with pytest.raises(ValueError, match="generate_fn"):
        M.generator_consistency(None, p["az"], p["el"], DELTA, k)


# --------------------------------------------------------------------------------------------------
# Depth statistics


def test_depth_percentiles_match_a_naive_loop():
    """Per image, the percentiles of the depth over the mask and depth > 0 equal np.percentile of those
    pixels picked by a loop; pooled, of all of them; an empty mask gives NaN; the rgb form uses
    foreground_mask (breaks if the mask is inverted, zero depth counts, or the axes are mixed up)."""
    rng = np.random.default_rng(0)
    n, h, w = 4, 9, 11
    depth = rng.uniform(0.5, 2.0, (n, h, w)).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.2] = 0.0
    mask = rng.uniform(size=depth.shape) < 0.5
    mask[3] = False
    q = (5, 25, 50, 75, 95)
    got = M.depth_percentiles(depth, mask, q)
    assert got.shape == (n, 5)
    for i in range(3):
        vals = [float(depth[i, y, x]) for y in range(h) for x in range(w) if mask[i, y, x] and depth[i, y, x] > 0]
        np.testing.assert_allclose(got[i], np.percentile(vals, q), rtol=1e-6)
    assert np.all(np.isnan(got[3]))
    vals = [float(depth[i, y, x]) for i in range(n) for y in range(h) for x in range(w)
            if mask[i, y, x] and depth[i, y, x] > 0]
    np.testing.assert_allclose(M.depth_percentiles(depth, mask, q, pooled=True), np.percentile(vals, q), rtol=1e-6)
    np.testing.assert_allclose(M.depth_percentiles(depth, None, (50,))[:, 0],
                               [np.median(d[d > 0]) for d in depth], rtol=1e-6)
    rgb = np.repeat(np.where(mask[..., None], 0.8, 0.0), 3, axis=-1).astype(np.float32)
    np.testing.assert_array_equal(M.depth_percentiles(depth, rgb=rgb), M.depth_percentiles(depth, mask))
    with pytest.raises(ValueError, match="q"):
        M.depth_percentiles(depth, mask, (50, 101))
    with pytest.raises(ValueError, match="mask"):
        M.depth_percentiles(depth, mask[:2])
    with pytest.raises(ValueError, match="depth"):
        M.depth_percentiles(depth[0], mask[0])


def test_background_nearer_rate_on_constructed_depths():
    """Three images with an object and a background, one of them with the background in front, and one
    with no background surface: rate 1/3 over the 3 defined images; the rgb form finds the same object
    on a black background (breaks if foreground and background are swapped: 2/3, or undefined images
    are counted)."""
    fg = np.zeros((4, 8, 8), bool)
    fg[:, 2:6, 2:6] = True
    depth = np.where(fg, 1.0, 2.0).astype(np.float32)
    depth[1] = np.where(fg[1], 1.5, 0.8)  # background nearer than the object
    depth[2, 0, :] = 0.5  # one near row of background does not move the median
    depth[3] = np.where(fg[3], 1.0, 0.0)  # real-data style: no background surface
    res = M.background_nearer_rate(depth, fg)
    np.testing.assert_array_equal(res["nearer"], [False, True, False, False])
    np.testing.assert_array_equal(res["defined"], [True, True, True, False])
    np.testing.assert_allclose(res["rate"], 1 / 3)
    np.testing.assert_allclose(res["median_background"][:3], [2.0, 0.8, 2.0])
    assert np.isnan(res["median_background"][3]) and res["defined_count"] == 3
    rgb = np.where(fg[..., None], np.array([0.1, 0.6, 0.3], np.float32), 0.02).astype(np.float32)
    np.testing.assert_array_equal(M.foreground_mask(rgb), fg)
    assert M.background_nearer_rate(depth, rgb=rgb)["rate"] == res["rate"]
    with pytest.raises(ValueError, match="fg_mask"):
        M.background_nearer_rate(depth)
    with pytest.raises(ValueError, match="fg_mask"):
        M.background_nearer_rate(depth, fg.astype(np.int32))
    with pytest.raises(ValueError, match="threshold"):
        M.foreground_mask(rgb, threshold=1.5)


def test_foreground_mask_on_category_renders(cars):
    """On ground-truth renders (black background, depth 0 there) the colour mask finds ≥ 99 % of the
    surface pixels and little beyond the antialiased silhouette (breaks with a wrong background colour
    or threshold direction)."""
    te = cars["test"]
    m, surface = M.foreground_mask(te["rgb"]), te["depth"] > 0
    assert np.mean(m[surface]) > 0.99
    assert np.sum(m & ~surface) < 0.15 * np.sum(surface)
