"""3D convolutions that are fast on CPU: a 3D conv written as 2D convs over depth slices.

XLA's CPU backend has no fast kernel for 3D convolutions, and their gradients are slower still.
Measured forward + backward on 2 CPU cores at DeepVoxels' shapes (``experiments/bench_conv3d/``),
3x3x3 stride-1 convs at 16³-32³ ran 2.5-12x slower than the same arithmetic written as 2D convs, and
a 4x4x4 stride-2 conv and transposed conv 35x and 70x slower. DeepVoxels' 3D inpainting U-Net and occlusion
network, SynSin's voxel baselines and RGBD-GAN's 3D generator all run on 16³-64³ grids, so on a CPU
most of their time would go there.

- `conv3d` matches ``lax.conv_general_dilated`` (what ``flax.linen.Conv`` calls) and
  `conv3d_transpose` matches ``lax.conv_transpose`` with ``transpose_kernel=False`` (what
  ``flax.linen.ConvTranspose`` calls), padding semantics included.
- `Conv3D` and `ConvTranspose3D` are flax modules with the parameter tree of ``nn.Conv`` /
  ``nn.ConvTranspose`` (``kernel`` ``[kd, kh, kw, Cin, Cout]``, ``bias`` ``[Cout]``, same default
  initialisers), so a model can swap one for the other and keep its checkpoints.

``impl``: ``"xla"`` calls the lax op; ``"sliced"`` computes the same sum with 2D convolutions only;
``"auto"`` (default) takes ``"sliced"`` on the CPU backend and ``"xla"`` elsewhere, where cuDNN's 3D
kernels are fast. Both are plain differentiable jnp/lax code (no custom VJP): their gradients are the
exact gradients of the same sum, so they agree with the lax op's to float rounding.

How ``"sliced"`` computes a conv. Output depth o reads padded input depths o·s + t for the kd depth
taps t. For each tap, the strided slab ``x_pad[:, t::s]`` holds, at every output depth at once, the
input plane that tap reads; the slabs are stacked along channels and the depth axis is folded into the
batch axis, so one 2D conv with the kernel reshaped to ``[kh, kw, kd·Cin, Cout]`` does the whole 3D
conv (the sum over depth taps happens inside the conv's channel contraction). On CPU this was faster
than kd separate 2D convs summed in most shapes measured (up to ~2.5x), and about as fast as computing
all kd·Cout tap outputs from unshifted planes and summing shifted outputs, which does s times the work
at stride s. Folding stride 2 into channels (space-to-depth, then a stride-1 conv) was not faster.

A transposed conv is a conv of the input dilated with s − 1 zeros between samples. Rather than
multiplying those zeros, it is split into s³ phases: output voxels whose index is r mod s along
each axis read only the taps t ≡ lo − r (mod s) at consecutive input positions, so each phase is a
stride-1 conv of the undilated input with a sub-kernel ``kernel[td::s, th::s, tw::s]``, and the
phases are interleaved. This also keeps the backward pass off XLA's slow CPU path for 2D convs with
input dilation: a 2D ``lax.conv_transpose`` measured ~4x slower forward + backward than its phase split.
"""

from __future__ import annotations

from typing import Sequence, Union

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["conv3d", "conv3d_transpose", "Conv3D", "ConvTranspose3D", "resolve_impl"]

Padding = Union[str, Sequence[tuple[int, int]]]

_DN3 = ("NDHWC", "DHWIO", "NDHWC")
_DN2 = ("NHWC", "HWIO", "NHWC")
_IMPLS = ("auto", "xla", "sliced")


def resolve_impl(impl: str) -> str:
    """``"auto"`` → ``"sliced"`` on the CPU backend, ``"xla"`` otherwise; other values are checked and
    returned. Decided at trace time from ``jax.default_backend()``."""
    if impl not in _IMPLS:
        raise ValueError(f"impl must be one of {_IMPLS}, got {impl!r}")
    if impl == "auto":
        return "sliced" if jax.default_backend() == "cpu" else "xla"
    return impl


def _triple(v, name: str) -> tuple[int, int, int]:
    t = (v,) * 3 if isinstance(v, int) else tuple(v)
    if len(t) != 3 or not all(isinstance(i, int) and i >= 1 for i in t):
        raise ValueError(f"{name} must be a positive int or 3 positive ints, got {v!r}")
    return t


def _check(x, kernel, name: str):
    if x.ndim != 5:
        raise ValueError(f"{name}: x must be [B, D, H, W, Cin] (rank 5), got shape {x.shape}; "
                         "vmap over extra leading axes, or add a batch axis of 1")
    if kernel.ndim != 5:
        raise ValueError(f"{name}: kernel must be [kd, kh, kw, Cin, Cout] (rank 5), got shape {kernel.shape}")
    if kernel.shape[3] != x.shape[4]:
        raise ValueError(f"{name}: kernel Cin = {kernel.shape[3]} (kernel shape {kernel.shape}) does not match "
                         f"x's channels {x.shape[4]} (x shape {x.shape})")
    if x.dtype != kernel.dtype:
        raise ValueError(f"{name}: x ({x.dtype}) and kernel ({kernel.dtype}) must have the same dtype")


def _padding_string(padding: str, name: str) -> str:
    if padding.upper() not in ("SAME", "VALID"):
        raise ValueError(f"{name}: padding must be 'SAME', 'VALID' or 3 (lo, hi) int pairs, got {padding!r}")
    return padding.upper()


def _lax_padding(padding: Padding, name: str) -> Padding:
    """``padding`` checked, as lax takes it: "SAME" or "VALID" (upper case), or 3 (lo, hi) int pairs."""
    if isinstance(padding, str):
        return _padding_string(padding, name)
    pads = [tuple(p) for p in padding]
    if len(pads) != 3 or not all(len(p) == 2 and all(isinstance(i, int) for i in p) for p in pads):
        raise ValueError(f"{name}: padding must be 'SAME', 'VALID' or 3 (lo, hi) int pairs, got {padding!r}")
    return pads


def _conv_pads(in_spatial, k_spatial, strides, padding: Padding) -> list[tuple[int, int]]:
    """(lo, hi) per spatial axis, exactly as ``lax.conv_general_dilated`` resolves ``padding``
    (SAME: output ceil(n / s), the odd pad element at the high end)."""
    if isinstance(padding, str):
        mode = _padding_string(padding, "conv3d")
        return [tuple(p) for p in lax.padtype_to_pads(in_spatial, k_spatial, strides, mode)]
    return _lax_padding(padding, "conv3d")


def _transpose_pads(k_spatial, strides, padding: Padding) -> list[tuple[int, int]]:
    """(lo, hi) of the input-dilated conv that ``lax.conv_transpose`` runs, for each spatial axis.
    For SAME the output is n·s; for k = 4, s = 2 the pads are (2, 2)."""
    if not isinstance(padding, str):
        return _lax_padding(padding, "conv3d_transpose")
    mode = _padding_string(padding, "conv3d_transpose")
    pads = []
    for k, s in zip(k_spatial, strides):
        # the same rule as jax's conv_transpose padding
        if mode == "SAME":
            total = k + s - 2
            lo = k - 1 if s > k - 1 else -(-total // 2)
        else:
            total = k + s - 2 + max(k - s, 0)
            lo = k - 1
        pads.append((lo, total - lo))
    return pads


def _sliced(x, kernel, strides, pads, precision):
    """The 3D conv ``lax.conv_general_dilated(x, kernel, strides, pads)`` as one 2D conv over depth
    slabs stacked along channels. x: [B, D, H, W, Cin], kernel [kd, kh, kw, Cin, Cout]; pads may be
    negative (a crop), as in lax."""
    b, _, _, _, cin = x.shape
    kd, kh, kw, _, cout = kernel.shape
    sd = strides[0]
    (lo, hi), pad_h, pad_w = pads
    # Negative in-plane pads (crops) are applied here, not by the 2D conv: XLA's CPU conv can return
    # garbage for a negative low pad together with a positive high pad (jax 0.10, e.g. W pads (-1, 1)).
    crop = [(min(p_lo, 0), min(p_hi, 0), 0) for p_lo, p_hi in (pad_h, pad_w)]
    pad_h, pad_w = [(max(p_lo, 0), max(p_hi, 0)) for p_lo, p_hi in (pad_h, pad_w)]
    x = lax.pad(x, jnp.zeros((), x.dtype), [(0, 0, 0), (lo, hi, 0)] + crop + [(0, 0, 0)])
    dp, h, w = x.shape[1:4]
    if dp < kd or h + sum(pad_h) < kh or w + sum(pad_w) < kw:
        raise ValueError(f"conv3d: the padded input {(dp, h + sum(pad_h), w + sum(pad_w))} is smaller than "
                         f"the kernel {(kd, kh, kw)}, so the output would be empty")
    do = (dp - kd) // sd + 1
    # slab t holds, for every output depth o, the padded input plane o·sd + t that tap t reads
    slabs = [lax.slice_in_dim(x, t, t + (do - 1) * sd + 1, sd, axis=1) for t in range(kd)]
    stacked = jnp.stack(slabs, axis=4).reshape(b * do, h, w, kd * cin)  # [B·Do, H, W, kd·Cin], tap-major
    k2 = jnp.transpose(kernel, (1, 2, 0, 3, 4)).reshape(kh, kw, kd * cin, cout)
    y = lax.conv_general_dilated(stacked, k2, strides[1:], [pad_h, pad_w], dimension_numbers=_DN2,
                                 precision=precision)
    return y.reshape((b, do) + y.shape[1:])


def _phases(n: int, k: int, s: int, lo: int, hi: int):
    """Split one axis of an input-dilated conv (input length n, dilation s, pads lo/hi, kernel k)
    into its s output phases. Returns (output length, [(first tap, pad_lo, pad_hi, phase length)]):
    phase r holds outputs r, r + s, ...; it is the stride-1 conv of the undilated input, padded by
    (pad_lo, pad_hi), with the taps first, first + s, ... (first is None when no tap reaches it)."""
    out_len = (n - 1) * s + 1 + lo + hi - k + 1
    phases = []
    for r in range(s):
        m = len(range(r, max(out_len, 0), s))
        first = (lo - r) % s
        if first >= k or m == 0:
            phases.append((None, 0, 0, m))
            continue
        ntaps = len(range(first, k, s))
        q0 = (r + first - lo) // s  # input index read by the first tap at the phase's first output
        phases.append((first, -q0, m + q0 + ntaps - 1 - n, m))
    return out_len, phases


def _sliced_transpose(x, kernel, strides, pads, precision):
    """``lax.conv_transpose(x, kernel, strides, pads, transpose_kernel=False)``, phase by phase."""
    b = x.shape[0]
    cout = kernel.shape[-1]
    axes = [_phases(x.shape[1 + i], kernel.shape[i], strides[i], *pads[i]) for i in range(3)]
    out_shape = tuple(a[0] for a in axes)
    if min(out_shape) <= 0:
        raise ValueError(f"conv3d_transpose: empty output {out_shape} for input {x.shape}, kernel {kernel.shape}")
    m = tuple(-(-n // s) for n, s in zip(out_shape, strides))  # phase length, padded to the longest
    blocks = []
    for fd, pdl, pdh, md in axes[0][1]:
        for fh, phl, phh, mh in axes[1][1]:
            for fw, pwl, pwh, mw in axes[2][1]:
                if fd is None or fh is None or fw is None:  # no tap lands on these outputs
                    y = jnp.zeros((b, md, mh, mw, cout), x.dtype)
                else:
                    sub = kernel[fd::strides[0], fh::strides[1], fw::strides[2]]
                    y = _sliced(x, sub, (1, 1, 1), [(pdl, pdh), (phl, phh), (pwl, pwh)], precision)
                blocks.append(jnp.pad(y, ((0, 0), (0, m[0] - md), (0, m[1] - mh), (0, m[2] - mw), (0, 0))))
    # [sd·sh·sw, B, Md, Mh, Mw, C] -> [B, Md, sd, Mh, sh, Mw, sw, C]: phase (rd, rh, rw) of block
    # (i, j, l) is output voxel (i·sd + rd, j·sh + rh, l·sw + rw)
    y = jnp.stack(blocks).reshape(strides + (b,) + m + (cout,))
    y = jnp.transpose(y, (3, 4, 0, 5, 1, 6, 2, 7))
    y = y.reshape((b,) + tuple(mi * si for mi, si in zip(m, strides)) + (cout,))
    return y[:, :out_shape[0], :out_shape[1], :out_shape[2]]


def conv3d(x, kernel, *, stride: int | Sequence[int] = 1, padding: Padding = "SAME", impl: str = "auto",
           precision=None):
    """3D convolution (cross-correlation, as in flax and lax), batched over B.

    Args:
      x: ``[B, D, H, W, Cin]``.
      kernel: ``[kd, kh, kw, Cin, Cout]`` (flax's layout).
      stride: int or (sd, sh, sw).
      padding: ``"SAME"`` (output ceil(n / s) per axis; for an even kernel or stride 2 the extra pad
        element goes at the high end, as in lax), ``"VALID"``, or 3 explicit (lo, hi) pairs.
      impl: ``"xla"``, ``"sliced"`` (2D convs over depth slabs) or ``"auto"``, see the module docstring.
      precision: passed to every lax conv.

    Returns:
      ``[B, Do, Ho, Wo, Cout]``, equal to ``lax.conv_general_dilated(x, kernel, stride, padding,
      dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))``.
    """
    _check(x, kernel, "conv3d")
    strides = _triple(stride, "stride")
    impl = resolve_impl(impl)
    if impl == "xla":
        pad = _lax_padding(padding, "conv3d")
        return lax.conv_general_dilated(x, kernel, strides, pad, dimension_numbers=_DN3, precision=precision)
    pads = _conv_pads(x.shape[1:4], kernel.shape[:3], strides, padding)
    return _sliced(x, kernel, strides, pads, precision)


def conv3d_transpose(x, kernel, *, stride: int | Sequence[int] = 2, padding: Padding = "SAME",
                     impl: str = "auto", precision=None):
    """Transposed 3D convolution as ``lax.conv_transpose`` computes it (``transpose_kernel=False``,
    the ``flax.linen.ConvTranspose`` default): the input dilated by ``stride`` (s − 1 zeros between
    samples) and correlated with ``kernel``. Batched over B.

    Args:
      x: ``[B, D, H, W, Cin]``.
      kernel: ``[kd, kh, kw, Cin, Cout]``.
      stride: int or (sd, sh, sw).
      padding: ``"SAME"`` (output n·s per axis), ``"VALID"``, or 3 explicit (lo, hi) pairs applied to the
        dilated input, as in ``lax.conv_transpose``.
      impl: ``"xla"``, ``"sliced"`` (phase-split 2D convs) or ``"auto"``.
      precision: passed to every lax conv.

    Returns:
      ``[B, Do, Ho, Wo, Cout]``; with SAME, Do = D·sd and so on.
    """
    _check(x, kernel, "conv3d_transpose")
    strides = _triple(stride, "stride")
    impl = resolve_impl(impl)
    if impl == "xla":
        pad = _lax_padding(padding, "conv3d_transpose")
        return lax.conv_transpose(x, kernel, strides, pad, dimension_numbers=_DN3, transpose_kernel=False,
                                  precision=precision)
    pads = _transpose_pads(kernel.shape[:3], strides, padding)
    return _sliced_transpose(x, kernel, strides, pads, precision)


def _flatten_batch(x):
    """Like flax's Conv: x is ``[..., D, H, W, C]`` with any number of leading batch axes (none too)."""
    if x.ndim < 4:
        raise ValueError(f"expected [..., D, H, W, C] (rank >= 4), got shape {x.shape}")
    lead = x.shape[:-4]
    return x.reshape((-1,) + x.shape[-4:]), lead


class _VolumeConv(nn.Module):
    """The parameters and batching shared by `Conv3D` and `ConvTranspose3D`; ``_op`` is the convolution."""

    features: int
    kernel_size: int | Sequence[int] = (3, 3, 3)
    strides: int | Sequence[int] = 1
    padding: Padding = "SAME"
    use_bias: bool = True
    impl: str = "auto"
    dtype: jnp.dtype | None = None
    param_dtype: jnp.dtype = jnp.float32
    precision: lax.Precision | None = None
    kernel_init: nn.initializers.Initializer = nn.initializers.lecun_normal()
    bias_init: nn.initializers.Initializer = nn.initializers.zeros_init()

    @staticmethod
    def _op(x, kernel, **kw):
        raise NotImplementedError

    @nn.compact
    def __call__(self, x):
        x, lead = _flatten_batch(x)
        ks = _triple(self.kernel_size, "kernel_size")
        kernel = self.param("kernel", self.kernel_init, ks + (x.shape[-1], self.features), self.param_dtype)
        bias = self.param("bias", self.bias_init, (self.features,), self.param_dtype) if self.use_bias else None
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        y = self._op(x, kernel, stride=self.strides, padding=self.padding, impl=self.impl, precision=self.precision)
        if bias is not None:
            y = y + bias.reshape((1, 1, 1, 1, -1))
        return y.reshape(lead + y.shape[1:])


class Conv3D(_VolumeConv):
    """Drop-in for ``nn.Conv(features, kernel_size, strides, padding)`` on volumes, computed by
    `conv3d`. Parameters: ``kernel`` ``[kd, kh, kw, Cin, features]`` (lecun normal) and ``bias``
    ``[features]`` (zeros), as in ``nn.Conv``.

    Input ``[..., D, H, W, Cin]`` with any number of leading batch axes (as ``nn.Conv``); output
    ``[..., Do, Ho, Wo, features]``. ``padding``: ``"SAME"``, ``"VALID"`` or 3 (lo, hi) pairs (not
    flax's ``"CIRCULAR"`` or int forms); no kernel dilation, feature groups or masks.
    """

    _op = staticmethod(conv3d)


class ConvTranspose3D(_VolumeConv):
    """Drop-in for ``nn.ConvTranspose(features, kernel_size, strides, padding)`` on volumes (its default
    ``transpose_kernel=False``), computed by `conv3d_transpose`. Defaults are DeepVoxels' upsampling
    layer: 4x4x4, stride 2, SAME (output 2·D x 2·H x 2·W). Parameters: ``kernel``
    ``[kd, kh, kw, Cin, features]`` (lecun normal) and ``bias`` ``[features]`` (zeros), as in
    ``nn.ConvTranspose``.

    Input ``[..., D, H, W, Cin]`` with any number of leading batch axes; output ``[..., Do, Ho, Wo, features]``.
    ``padding``: ``"SAME"``, ``"VALID"`` or 3 (lo, hi) pairs; no kernel dilation or masks.
    """

    kernel_size: int | Sequence[int] = (4, 4, 4)
    strides: int | Sequence[int] = 2
    _op = staticmethod(conv3d_transpose)
