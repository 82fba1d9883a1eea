"""SynSin's Im2Im baseline (appearance flow, `nvs_jax.synsin_baselines`) and the pixel-regression baseline:
the flow sampler against a NumPy loop, np.roll and torch's grid_sample; the output is the input sampled;
the losses recomputed by hand with their signs and weights, down to the parameter update; predict sees
only its inputs; a few steps on a fixed batch lower the loss; the official network's sizes; the presets'
losses and learning rates are SynSin's."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nvs_jax import synsin_baselines as B
from nvs_jax import models, synsin, train
from test_train import room_dataset  # tiny 16² room pairs, no rendering

# --------------------------------------------------------------------------------------------------
# Naive reference: grid_sample(bilinear, zeros, align_corners=False), one output pixel at a time


def ref_grid_sample(img, flow):
    """img [H, W, C], flow [h, w, 2] normalised (x, y) -> [h, w, C], float64 loops."""
    h, w, c = img.shape
    out = np.zeros(flow.shape[:2] + (c,))
    for a in range(flow.shape[0]):
        for b in range(flow.shape[1]):
            u = ((float(flow[a, b, 0]) + 1) * w - 1) / 2  # column
            v = ((float(flow[a, b, 1]) + 1) * h - 1) / 2  # row
            j0, i0 = math.floor(u), math.floor(v)
            for i, wi in ((i0, 1 - (v - i0)), (i0 + 1, v - i0)):
                for j, wj in ((j0, 1 - (u - j0)), (j0 + 1, u - j0)):
                    if 0 <= i < h and 0 <= j < w:
                        out[a, b] += wi * wj * img[i, j]
    return out


sample = jax.jit(B.sample_at_flow)


def _image(shape, seed=0):
    return np.random.default_rng(seed).random(shape).astype(np.float32)


# --------------------------------------------------------------------------------------------------
# The flow sampler


def test_identity_flow_reproduces_the_input_and_a_one_pixel_shift_is_a_roll():
    img = _image((2, 12, 16, 3))  # H != W: a swapped x / y would show
    ident = jnp.broadcast_to(B.identity_flow((12, 16)), (2, 12, 16, 2))
    np.testing.assert_allclose(np.asarray(sample(jnp.asarray(img), ident)), img, atol=1e-6)
    # x + one pixel (2 / W in normalised units): out[i, j] = img[i, j + 1]; the last column reads padding
    right = np.asarray(sample(jnp.asarray(img), ident + jnp.array([2.0 / 16, 0.0]).reshape(1, 1, 1, 2)))
    np.testing.assert_allclose(right[:, :, :-1], np.roll(img, -1, axis=2)[:, :, :-1], atol=1e-5)
    np.testing.assert_allclose(right[:, :, -1], 0.0, atol=1e-5)
    # y - one pixel: out[i, j] = img[i - 1, j]; the first row reads padding
    up = np.asarray(sample(jnp.asarray(img), ident - jnp.array([0.0, 2.0 / 12]).reshape(1, 1, 1, 2)))
    np.testing.assert_allclose(up[:, 1:], np.roll(img, 1, axis=1)[:, 1:], atol=1e-5)
    np.testing.assert_allclose(up[:, 0], 0.0, atol=1e-5)


def test_flow_sampling_matches_a_numpy_loop_and_torch_grid_sample():
    img = _image((2, 6, 8, 3), seed=1)
    flow = np.random.default_rng(2).uniform(-1.3, 1.3, (2, 5, 7, 2)).astype(np.float32)  # in and outside
    flow[0, 0, 0] = [-1.0, -1.0]  # the image's corner: a quarter of pixel (0, 0)
    got = np.asarray(sample(jnp.asarray(img), jnp.asarray(flow)))
    for b in range(2):
        np.testing.assert_allclose(got[b], ref_grid_sample(img[b].astype(np.float64), flow[b]), atol=1e-5)
    np.testing.assert_allclose(got[0, 0, 0], img[0, 0, 0] / 4, atol=1e-6)
    torch = pytest.importorskip("torch")
    ref = torch.nn.functional.grid_sample(torch.from_numpy(img.transpose(0, 3, 1, 2)), torch.from_numpy(flow),
                                          mode="bilinear", padding_mode="zeros", align_corners=False)
    np.testing.assert_allclose(got, ref.numpy().transpose(0, 2, 3, 1), atol=1e-5)


def test_an_image_of_one_colour_samples_to_that_colour_at_any_in_bounds_flow():
    colour = np.array([0.2, 0.7, 0.4], np.float32)
    img = np.broadcast_to(colour, (2, 16, 16, 3))
    lo, hi = -1 + 1 / 16, 1 - 1 / 16  # the outer pixel centres
    flow = np.random.default_rng(3).uniform(lo, hi, (2, 16, 16, 2)).astype(np.float32)
    out = np.asarray(sample(jnp.asarray(img), jnp.asarray(flow)))
    np.testing.assert_allclose(out, np.broadcast_to(colour, out.shape), atol=1e-6)


# --------------------------------------------------------------------------------------------------
# The network and its training step at the smoke size, on one fixed batch of 16² pairs (G's learning
# rate raised so that a dozen steps show learning)


CFG = dataclasses.replace(B.IM2IM_PRESETS["smoke"], lr_g=1e-2)


@pytest.fixture(scope="module")
def batch():
    return {k: jnp.asarray(v) for k, v in train.get_batch(room_dataset(), np.arange(2)).items()}


def _init(spec, cfg, batch):
    # the trainer's init key (XLA's RngBitGenerator: initialisers compile far faster than with threefry)
    return jax.jit(lambda b, k: train.init_state(spec, cfg, b, k))(batch, train.root_keys(0)[0])


@pytest.fixture(scope="module")
def state0(batch):
    return _init(B.IM2IM, CFG, batch)


@pytest.fixture(scope="module")
def step():
    return jax.jit(train.step_function(B.IM2IM, CFG))


def test_the_output_is_the_input_sampled_at_the_predicted_flow(batch, state0):
    """No other path to the output: it equals the sampler on the input at the network's own flow, and an
    input of one colour comes out in that colour wherever the flow stays inside the image."""
    g = state0.params["g"]  # at initialisation the flow already spreads over (and beyond) the image
    gen = B.AppearanceFlow(CFG)
    code = B.pose_code(batch["tgt_from_src"])

    @jax.jit
    def run(image):
        with train.dtype_policy():
            (out, flow), _ = gen.apply({"params": g, **state0.collections["g"]}, image, code, train=True,
                                       mutable=["batch_stats"])
            return out, flow, (B.sample_at_flow(image * 2.0 - 1.0, flow) + 1.0) * 0.5

    colour = np.array([0.9, 0.1, 0.5], np.float32)
    for image in (batch["src_image"], jnp.asarray(np.broadcast_to(colour, batch["src_image"].shape))):
        out, flow, ref = (np.asarray(x) for x in run(image))
        np.testing.assert_allclose(out, ref, atol=1e-6)
    uv = np.asarray(B.flow_to_pixels(jnp.asarray(flow), (16, 16)))
    inside = np.all((uv >= 0) & (uv <= 15), axis=-1)
    assert 0.2 < inside.mean() < 0.98, inside.mean()  # both kinds of pixel occur
    np.testing.assert_allclose(out[inside], np.broadcast_to(colour, out[inside].shape), atol=1e-5)
    assert np.abs(out[~inside] - colour).max() > 0.05  # outside it fades towards grey


def test_losses_are_synsins_terms_with_their_signs_and_weights_down_to_the_update(batch, state0, step):
    """L_G = λ_l1 L1 + λ_GAN (hinge_G + λ_feat FM) with FM summed over D's layers and averaged over its
    two scales; L_D = hinge_D. Each term is recomputed here; the gradients of the hand-written losses
    give the step's gradient norms and, through Adam's first step (β1 = 0: Δθ = −lr g / (|g| + ε)),
    its parameter updates of G and D."""
    state = state0
    new, m = step(state, batch, jax.random.PRNGKey(1))
    m = {k: float(v) for k, v in m.items()}
    gen, disc = B._im2im_nets(CFG)
    src, tgt = batch["src_image"], batch["tgt_image"]
    code = B.pose_code(batch["tgt_from_src"])
    real = tgt * 2.0 - 1.0
    b = real.shape[0]

    def g_out(gp):
        (img, _), _ = gen.apply({"params": gp, **state.collections["g"]}, src, code, train=True,
                                mutable=["batch_stats"])
        return img

    def d_out(dp, fake):
        outs, _ = disc.apply({"params": dp, **state.collections["d"]}, jnp.concatenate([real, fake]), train=True,
                             mutable=["batch_stats"])
        return outs

    def hand_g(gp):
        img = g_out(gp)
        outs = d_out(state.params["d"], img * 2.0 - 1.0)
        l1 = jnp.mean(jnp.abs(img - tgt))
        gan = sum(-jnp.mean(s[-1][b:]) for s in outs) / len(outs)
        fm = sum(sum(jnp.mean(jnp.abs(a[:b] - a[b:])) for a in s[:-1]) for s in outs) / len(outs)
        return CFG.l1_weight * l1 + CFG.gan_weight * (gan + CFG.fm_weight * fm)

    @jax.jit
    def hand(gp, dp):
        with train.dtype_policy():
            fake = jax.lax.stop_gradient(g_out(gp) * 2.0 - 1.0)

            def hand_d(dp):
                outs = d_out(dp, fake)
                return sum(jnp.mean(jax.nn.relu(1 - s[-1][:b])) + jnp.mean(jax.nn.relu(1 + s[-1][b:]))
                           for s in outs) / len(outs)

            return (jax.value_and_grad(hand_g)(gp), jax.value_and_grad(hand_d)(dp), (fake + 1.0) * 0.5,
                    d_out(dp, fake))

    (loss_g, grad_g), (loss_d, grad_d), img, outs = hand(state.params["g"], state.params["d"])
    # each term from the networks' outputs, in NumPy
    logits = [np.asarray(s[-1], np.float64) for s in outs]
    l1_ref = np.abs(np.asarray(img, np.float64) - np.asarray(tgt)).mean()
    gan_ref = np.mean([-lg[b:].mean() for lg in logits])
    d_ref = np.mean([np.maximum(0, 1 - lg[:b]).mean() + np.maximum(0, 1 + lg[b:]).mean() for lg in logits])
    fm_ref = np.mean([np.sum([np.abs(np.asarray(a[:b]) - np.asarray(a[b:])).mean() for a in s[:-1]]) for s in outs])
    np.testing.assert_allclose(m["loss/l1"], l1_ref, rtol=1e-4)
    np.testing.assert_allclose(m["loss/gan_g"], gan_ref, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(m["loss/feature_matching"], fm_ref, rtol=1e-4)
    np.testing.assert_allclose(m["loss/d"], d_ref, rtol=1e-4)
    assert m["loss/feature_matching"] > 1e-3 and abs(m["loss/gan_g"]) > 1e-4  # no term is vacuous here
    assert (CFG.l1_weight, CFG.gan_weight, CFG.fm_weight) == (1.0, 1.0, 10.0)
    np.testing.assert_allclose(m["loss"], l1_ref + gan_ref + 10.0 * fm_ref, rtol=1e-4)
    np.testing.assert_allclose(m["loss"], float(loss_g), rtol=1e-5)
    np.testing.assert_allclose(m["loss/d"], float(loss_d), rtol=1e-5)
    # the gradients that were applied are those of the hand-written losses
    norm = lambda t: float(np.sqrt(sum(np.sum(np.square(np.asarray(x, np.float64))) for x in jax.tree.leaves(t))))
    np.testing.assert_allclose(m["grad_norm/g"], norm(grad_g), rtol=1e-3)
    np.testing.assert_allclose(m["grad_norm/d"], norm(grad_d), rtol=1e-3)
    assert (CFG.b1, CFG.b2) == (0.0, 0.9)
    for net, grads, lr in (("g", grad_g, CFG.lr_g), ("d", grad_d, CFG.lr_d)):
        g = np.concatenate([np.asarray(x, np.float64).ravel() for x in jax.tree.leaves(grads)])
        delta = np.concatenate([(np.asarray(u) - np.asarray(o)).ravel() for o, u in
                                zip(jax.tree.leaves(state.params[net]), jax.tree.leaves(new.params[net]), strict=True)])
        # a gradient within float32 rounding of zero (|g| ~ ε) has no reliable Adam step; these are left
        # out, and a few elements may sit on a kink (a ReLU at 0, a sample on a pixel boundary) where the
        # two compiled programs round to different sides
        clear = np.abs(g) > 1e-6
        assert clear.mean() > 0.2, (net, clear.mean())
        agree = np.abs(delta[clear] + lr * g[clear] / (np.abs(g[clear]) + 1e-8)) <= 1e-2 * lr
        assert agree.mean() > 0.999, (net, agree.mean())


def test_predict_sees_only_its_inputs(batch, state0):
    spec = models.get("im2im")
    assert spec.inputs == ("src_image", "tgt_from_src") and spec.needs_pairs and spec.family == "room"
    assert sorted(train.strip_inputs(spec, batch)) == ["src_image", "tgt_from_src"]

    @jax.jit
    def predict(state, inputs):
        with train.dtype_policy():
            return spec.predict(CFG, state, inputs)

    only = predict(state0, {k: batch[k] for k in spec.inputs})  # exactly the declared inputs are enough
    a = np.asarray(only["image"])
    assert set(only) == {"image"} and a.shape == (2, 16, 16, 3)
    assert 0.0 <= a.min() and a.max() <= 1.0
    # at evaluation batch norm uses its running averages: the prediction of one pair is its own
    b = np.asarray(predict(state0, {k: batch[k][::-1] for k in spec.inputs})["image"])
    np.testing.assert_allclose(b[::-1], a, atol=1e-6)


def test_a_few_steps_on_a_fixed_batch_lower_the_loss(batch, state0, step, monkeypatch):
    state = state0
    l1, loss = [], []
    for i in range(12):
        state, m = step(state, batch, jax.random.PRNGKey(i))
        assert all(np.isfinite(float(v)) for v in m.values()), m
        l1.append(float(m["loss/l1"]))
        loss.append(float(m["loss"]))
    assert np.mean(l1[-3:]) < 0.9 * l1[0], l1
    assert np.mean(loss[-3:]) < loss[0], loss
    # SynSin's evaluator: Both / Vis / InVis
    from nvs_jax import evaluation

    monkeypatch.setattr(evaluation, "view_synthesis_evaluator", lambda **kw: kw)
    assert models.get("im2im").evaluator(CFG) == {"vis_masks": True}


def test_the_pixel_regression_baseline_still_trains(batch):
    """L1 only: the reported loss is mean |prediction − target| (recomputed from predict), and a dozen
    steps on a fixed batch lower it."""
    spec = models.get("im2im_pixels")
    assert spec.inputs == ("src_image", "tgt_from_src") and spec.family == "room"
    assert "pixel-regression" in B.__doc__ and "L1 only" in spec.description
    cfg = spec.presets["smoke"][1]
    state = _init(spec, cfg, batch)
    step = jax.jit(train.step_function(spec, cfg))

    @jax.jit
    def l1(state):
        with train.dtype_policy():
            pred = spec.predict(cfg, state, {k: batch[k] for k in spec.inputs})["image"]
        return jnp.mean(jnp.abs(pred - batch["tgt_image"]))

    first = float(l1(state))
    for i in range(12):
        state, m = step(state, batch, jax.random.PRNGKey(i))
        assert set(m) == {"loss", "loss/l1", "grad_norm/g"} and m["loss"] == m["loss/l1"]
        if i == 0:
            np.testing.assert_allclose(float(m["loss/l1"]), first, rtol=1e-5)
    assert float(l1(state)) < 0.8 * first, (first, float(l1(state)))


# --------------------------------------------------------------------------------------------------
# Sizes, presets, config errors


def test_the_paper_preset_is_the_official_network_and_presets_share_synsins_recipe():
    spec = models.get("im2im")
    paper = spec.presets["paper"][1]
    shapes = jax.eval_shape(lambda b, k: train.init_state(spec, paper, b, k),
                            {"src_image": jax.ShapeDtypeStruct((2, 256, 256, 3), jnp.float32),
                             "tgt_from_src": jax.ShapeDtypeStruct((2, 4, 4), jnp.float32)},
                            jax.random.PRNGKey(0)).params["g"]
    dense = [shapes[f"Dense_{i}"]["kernel"].shape for i in range(6)]
    # encoder FC (4 x 4 x 512 = 8192 -> 4096 -> 4096), angle encoder 12 -> 128 -> 256,
    # decoder (4096 + 256 -> 4096 -> 8 x 8 x 64)
    assert dense == [(8192, 4096), (4096, 4096), (12, 128), (128, 256), (4352, 4096), (4096, 4096)]
    convs = [shapes[f"Conv_{i}"]["kernel"].shape for i in range(12)]
    assert convs[:6] == [(3, 3, 3, 16), (3, 3, 16, 32), (3, 3, 32, 64), (3, 3, 64, 128), (3, 3, 128, 256),
                         (3, 3, 256, 512)]
    assert convs[6:] == [(3, 3, 64, 256), (3, 3, 256, 128), (3, 3, 128, 64), (3, 3, 64, 32), (3, 3, 32, 16),
                         (3, 3, 16, 2)]
    for preset in ("smoke", "cpu", "paper"):
        overrides, cfg = spec.presets[preset]
        assert overrides == train.schedule("room", preset)
        s = synsin.variant_config("synsin", preset)
        for k in ("lr_g", "lr_d", "b1", "b2", "l1_weight", "gan_weight", "fm_weight", "content_weight",
                  "disc_features", "disc_layers"):
            assert getattr(cfg, k) == getattr(s, k), (preset, k)
        assert cfg.content_weights == "" and not cfg.uses_content_loss
    assert (paper.lr_g, paper.lr_d, paper.b1, paper.b2) == (1e-4, 1e-2, 0.0, 0.9)
    with pytest.raises(ValueError, match="divisible by 4"):
        B.im2im_init(B.Im2ImConfig(decoder_features=(8, 8)),
                     {"src_image": np.zeros((1, 18, 18, 3), np.float32),
                      "tgt_from_src": np.zeros((1, 4, 4), np.float32)}, key=jax.random.PRNGKey(0))
    for bad, message in (({"encoder_features": ()}, "encoder_features"), ({"fc_features": 0}, "fc_features"),
                         ({"fm_weight": -1.0}, "fm_weight"), ({"b1": 1.0}, "betas"),
                         ({"content_weights": "/no/such/vgg.npz"}, "content_weights")):
        with pytest.raises(ValueError, match=message):
            B.Im2ImConfig(**bad)
    with pytest.raises(train.ConfigError, match="decoder_features"):
        train.resolve_config(spec, "smoke", {"decoder_features": "(8, 'x')"})
