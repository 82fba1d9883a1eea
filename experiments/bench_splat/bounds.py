"""What bounds `splat_points` in SynSin's configuration (256^2, 65,536 points, r = 4, C = 64) on CPU.

    nice -n 10 python experiments/bench_splat/bounds.py      # ~2 min; writes bounds.json here

Times, as medians in one process, (a) streaming memory bandwidth (sum of a 256 MiB array), (b) the
gather-multiply-accumulate of K rows of C features per pixel that any slot-based composite must do
(the floor of the compositing stage), (c) the selection stage alone (fragments + ranking scan +
slot table), and (d) the whole slot-table forward, for K = 16 and K = 128; then the tiled path
(``selection="tiles"``, 4 x 4 tiles, 32 candidates per work item): (e) its work items (the static
bound and the number a uniform cloud fills), (f) the three batched products per work item that its
forward and backward do ([Q, P] x [P, C] and the two transposed products of the backward) with their
GFLOP/s, (g) the gather of every item's candidate feature rows, and (h) its whole forward and
forward+backward.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import camera
from nvs_jax.render import splat as S

HERE = Path(__file__).resolve().parent
H = W = 256
N, C, R = 65536, 64, 4.0


def med(fn, *args, reps=5):
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def main():
    rng = np.random.default_rng(0)
    kmat = camera.intrinsics_from_fov(60.0, (H, W))
    uv = np.stack([rng.uniform(-0.5, W - 0.5, N), rng.uniform(-0.5, H - 0.5, N)], -1).astype(np.float32)
    z = rng.uniform(2.0, 4.0, N).astype(np.float32)
    pts = np.asarray(camera.unproject(jnp.asarray(uv), jnp.asarray(z), kmat))
    feat = rng.uniform(size=(N, C)).astype(np.float32)
    out = dict(device=str(jax.devices()[0]), load_avg_start=list(os.getloadavg()))

    big = jnp.ones((64 * 2 ** 20,), jnp.float32)  # 256 MiB
    t = med(jax.jit(jnp.sum), big)
    out["read_bandwidth_GBps"] = big.nbytes / t / 1e9

    for k in (16, 128):
        src = jnp.asarray(rng.integers(0, N, (H * W, k)).astype(np.int32))
        contrib = jnp.asarray(rng.uniform(size=(H * W, k)).astype(np.float32))
        fpad = jnp.concatenate([jnp.asarray(feat), jnp.zeros((1, C), jnp.float32)])
        t_gather = med(jax.jit(S._gather_composite), contrib, src, fpad)
        rows = H * W * k
        out[f"k{k}_gather_composite_s"] = t_gather
        out[f"k{k}_gather_GBps"] = rows * C * 4 / t_gather / 1e9

        def select(p, k=k):
            # the selection stage of splat_points on its own: cull, rank by z, fragments, scan, table
            uv0, z0 = camera.project(p, kmat)
            order = jnp.argsort(z0, stable=True).astype(jnp.int32)
            u_s, v_s = uv0[order, 0], uv0[order, 1]
            win = S.window_size(R)
            j0 = jnp.ceil(u_s - R).astype(jnp.int32)
            i0 = jnp.ceil(v_s - R).astype(jnp.int32)
            offs = jnp.arange(win, dtype=jnp.int32)
            jj = j0[:, None, None] + offs[None, None, :]
            ii = i0[:, None, None] + offs[None, :, None]
            du = u_s[:, None, None] - jj.astype(jnp.float32)
            dv = v_s[:, None, None] - ii.astype(jnp.float32)
            cov = (du * du + dv * dv <= R * R) & (jj >= 0) & (jj < W) & (ii >= 0) & (ii < H)
            pix = jnp.where(cov, ii * W + jj, H * W).reshape(-1)
            return S._select_scan(u_s, v_s, jnp.ones((N,), bool), ii, jj, cov, pix, H * W, N, k, R)

        out[f"k{k}_selection_s"] = med(jax.jit(select), pts, reps=3)
        fwd = jax.jit(lambda p, f, k=k: S.splat_points(p, f, kmat, image_size=(H, W), radius=R, points_per_pixel=k,
                                                      selection="scan"))
        out[f"k{k}_forward_s"] = med(fwd, pts, feat, reps=3)
        print({a: b for a, b in out.items() if a.startswith(f"k{k}")}, flush=True)
    out["tiles"] = tiles_bounds(pts, feat, kmat, uv, rng)
    out["load_avg_end"] = list(os.getloadavg())
    tmp = HERE / "bounds.json.tmp"
    tmp.write_text(json.dumps(out, indent=1))
    tmp.replace(HERE / "bounds.json")
    print(out)


def tiles_bounds(pts, feat, kmat, uv, rng, t=4, cap=32, k=128):
    q = t * t
    nt = (H // t) * (W // t)
    m = (S.window_size(R) - 1 + t - 1) // t + 1
    items_bound = nt + -(-N * m * m // cap)
    # (point, tile) pairs of this cloud: tiles whose pixel-centre rectangle is within R of the point
    pairs = np.zeros(nt, np.int64)
    for ty in range(H // t):
        for tx in range(W // t):
            ex = np.maximum(np.maximum(tx * t - uv[:, 0], uv[:, 0] - (tx * t + t - 1)), 0)
            ey = np.maximum(np.maximum(ty * t - uv[:, 1], uv[:, 1] - (ty * t + t - 1)), 0)
            pairs[ty * (W // t) + tx] = np.count_nonzero(ex * ex + ey * ey <= R * R)
    items_used = int(np.sum(-(-pairs // cap)))
    res = dict(tile=t, capacity=cap, items_static=int(items_bound), items_used=items_used,
               pairs=int(pairs.sum()), pairs_per_point=float(pairs.sum() / N))
    i = items_bound
    a = jnp.asarray(rng.uniform(size=(i, q, cap)).astype(np.float32))  # weights [I, Q, P]
    f = jnp.asarray(rng.uniform(size=(i, cap, C)).astype(np.float32))  # candidate rows [I, P, C]
    g = jnp.asarray(rng.uniform(size=(i, q, C)).astype(np.float32))  # output cotangent [I, Q, C]
    flops = 2.0 * i * q * cap * C
    for name, fn, args in (("forward_product", lambda x, y: jnp.einsum("iqp,ipc->iqc", x, y), (a, f)),
                           ("backward_d_weights", lambda x, y: jnp.einsum("iqc,ipc->iqp", x, y), (g, f)),
                           ("backward_d_rows", lambda x, y: jnp.einsum("iqp,iqc->ipc", x, y), (a, g))):
        tt = med(jax.jit(fn), *args)
        res[f"{name}_s"] = tt
        res[f"{name}_GFLOPs"] = flops / tt / 1e9
    src = jnp.asarray(rng.integers(0, N, (i, cap)).astype(np.int32))
    tt = med(jax.jit(lambda x, s_: x[s_]), jnp.asarray(feat), src)
    res["gather_rows_s"] = tt
    res["gather_rows_GBps"] = i * cap * C * 4 / tt / 1e9
    kw = dict(image_size=(H, W), radius=R, points_per_pixel=k, selection="tiles", tile_size=t, tile_capacity=cap)
    res["forward_s"] = med(jax.jit(lambda p, f_: S.splat_points(p, f_, kmat, **kw)), pts, feat, reps=3)

    def loss(p, f_):
        o = S.splat_points(p, f_, kmat, **kw)
        return jnp.sum(o.features * o.features) + jnp.sum(o.depth) + jnp.sum(o.alpha)

    res["forward_backward_s"] = med(jax.jit(jax.value_and_grad(loss, argnums=(0, 1))), pts, feat, reps=3)
    print(res, flush=True)
    return res


if __name__ == "__main__":
    main()
