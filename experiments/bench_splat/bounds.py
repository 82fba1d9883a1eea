"""What bounds `splat_points` in SynSin's configuration (256^2, 65,536 points, r = 4, C = 64) on CPU.

    nice -n 10 python experiments/bench_splat/bounds.py      # ~2 min; writes bounds.json here

Times, as medians in one process, (a) streaming memory bandwidth (sum of a 256 MiB array), (b) the
gather-multiply-accumulate of K rows of C features per pixel that any slot-based composite must do
(the floor of the compositing stage), (c) the selection stage alone (fragments + ranking scan +
slot table), and (d) the whole slot-table forward, for K = 16 and K = 128; then the tiled path
(``SplatOptions(selection="tiles")``, 4 x 4 tiles, 32 candidates per work item): (e) its work items
(the static bound and the number a uniform cloud fills), (f) the three batched products per work
item that its forward and backward do ([Q, P] x [P, C] and the two transposed products of the
backward) with their GFLOP/s, (g) the gather of every item's candidate feature rows, and (h) its
whole forward and forward+backward.
"""

from __future__ import annotations

import gzip
import json
import os
import re
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nvs_jax import camera
from nvs_jax.render import _splat_select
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
            return _splat_select.select_scan(u_s, v_s, jnp.ones((N,), bool), ii, jj, cov, pix, H * W, N, k, R)

        out[f"k{k}_selection_s"] = med(jax.jit(select), pts, reps=3)
        fwd = jax.jit(lambda p, f, k=k: S.splat_points(p, f, kmat, image_size=(H, W), radius=R, points_per_pixel=k,
                                                      options=S.SplatOptions(selection="scan")))
        out[f"k{k}_forward_s"] = med(fwd, pts, feat, reps=3)
        print({a: b for a, b in out.items() if a.startswith(f"k{k}")}, flush=True)
    out["tiles"] = tiles_bounds(pts, feat, kmat, uv, rng)
    out["load_avg_end"] = list(os.getloadavg())
    tmp = HERE / "bounds.json.tmp"
    tmp.write_text(json.dumps(out, indent=1))
    tmp.replace(HERE / "bounds.json")
    print(out)


def tiles_bounds(pts, feat, kmat, uv, rng, t=4, cap=32, blk=512, k=128):
    q = t * t
    nt = (H // t) * (W // t)
    m = (S.window_size(R) - 1 + t - 1) // t + 1
    items_bound = nt + -(-N * m * m // cap)
    blocks_static = -(-items_bound // blk)
    # (point, tile) pairs of this cloud: tiles whose pixel-centre rectangle is within R of the point
    pairs = np.zeros(nt, np.int64)
    for ty in range(H // t):
        for tx in range(W // t):
            ex = np.maximum(np.maximum(tx * t - uv[:, 0], uv[:, 0] - (tx * t + t - 1)), 0)
            ey = np.maximum(np.maximum(ty * t - uv[:, 1], uv[:, 1] - (ty * t + t - 1)), 0)
            pairs[ty * (W // t) + tx] = np.count_nonzero(ex * ex + ey * ey <= R * R)
    items_used = int(np.sum(-(-pairs // cap)))
    blocks_used = -(-items_used // blk)
    res = dict(tile=t, capacity=cap, block=blk, items_static=int(items_bound), items_used=items_used,
               blocks_static=int(blocks_static), blocks_run=int(blocks_used), items_run=int(blocks_used * blk),
               pairs=int(pairs.sum()), pairs_per_point=float(pairs.sum() / N),
               slot_fill=float(pairs.sum() / (items_used * cap)))
    big = jnp.asarray(rng.uniform(size=(2048, 2048)).astype(np.float32))
    res["large_matmul_GFLOPs"] = 2 * 2048 ** 3 / med(jax.jit(lambda x: x @ x), big) / 1e9
    kw = dict(image_size=(H, W), radius=R, points_per_pixel=k,
              options=S.SplatOptions(selection="tiles", tile_size=t, tile_capacity=cap, tile_block=blk))
    res["forward_s"] = med(jax.jit(lambda p, f_: S.splat_points(p, f_, kmat, **kw)), pts, feat, reps=5)

    def loss(p, f_):
        o = S.splat_points(p, f_, kmat, **kw)
        return jnp.sum(o.features * o.features) + jnp.sum(o.depth) + jnp.sum(o.alpha)

    fwdbwd = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    res["forward_backward_s"] = med(fwdbwd, pts, feat, reps=5)
    ops = op_breakdown(fwdbwd, pts, feat)
    res["forward_backward_op_time"] = ops
    # The three batched products per work item that runs (forward [Q, P] x [P, C]; backward
    # d weights = g_out . rows^T and d rows = weights^T . g_out), as they run inside splat_points.
    flops = 3 * 2.0 * res["items_run"] * q * cap * C
    res["products_GFLOP"] = flops / 1e9
    res["products_GFLOPs"] = flops / ops["product"] / 1e9
    print(res, flush=True)
    return res


def _categories(hlo_text):
    """Map each instruction of an optimised HLO module to what it does: sort, product (dot), gather,
    scatter, control (while / conditional: their own time is loop overhead) or elementwise."""
    comps, cur = {}, None
    for line in hlo_text.splitlines():
        head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if head:
            cur = head.group(1)
            comps[cur] = []
        elif cur is not None:
            comps[cur].append(line)
    cats = {}
    for body in comps.values():
        for line in body:
            mm = re.match(r"^\s*(?:ROOT )?%?([\w.\-]+) = \S+ (\w[\w\-]*)\(", line)
            if not mm:
                continue
            name, op = mm.groups()
            called = re.findall(r"(?:calls|to_apply)=%?([\w.\-]+)", line)
            text = op + " " + " ".join(" ".join(comps.get(c, [])) for c in called)
            if op in ("while", "conditional"):
                cats[name] = "control"
            elif "sort(" in text or op == "sort":
                cats[name] = "sort"
            elif " dot(" in text or op == "dot":
                cats[name] = "product"
            elif "scatter(" in text or op == "scatter":
                cats[name] = "scatter"
            elif "gather(" in text or op == "gather":
                cats[name] = "gather"
            else:
                cats[name] = "elementwise"
    return cats


def op_breakdown(fn, *args, runs=2):
    """Self time of each XLA op over ``runs`` calls (jax.profiler trace), summed by category, in
    seconds per call. Ops on the two threads overlap, so the sum can exceed the wall time."""
    cats = _categories(fn.lower(*args).compile().as_text())
    jax.block_until_ready(fn(*args))
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d, create_perfetto_trace=True)
        for _ in range(runs):
            jax.block_until_ready(fn(*args))
        jax.profiler.stop_trace()
        trace = next(Path(d).rglob("perfetto_trace.json.gz"))
        events = json.load(gzip.open(trace))
    events = [e for e in (events["traceEvents"] if isinstance(events, dict) else events) if e.get("ph") == "X"]
    by_thread = {}
    for e in events:
        by_thread.setdefault((e.get("pid"), e.get("tid")), []).append(e)
    own = {}
    for evs in by_thread.values():
        evs.sort(key=lambda e: (e["ts"], -e["dur"]))
        stack = []
        for e in evs:
            while stack and stack[-1]["ts"] + stack[-1]["dur"] <= e["ts"]:
                stack.pop()
            if stack:
                own[stack[-1]["name"]] = own.get(stack[-1]["name"], 0.0) - e["dur"]
            own[e["name"]] = own.get(e["name"], 0.0) + e["dur"]
            stack.append(e)
    out = {}
    for name, us in own.items():
        if name in cats:
            out[cats[name]] = out.get(cats[name], 0.0) + us / runs / 1e6
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


if __name__ == "__main__":
    main()
