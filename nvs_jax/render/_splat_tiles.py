"""The tiled selection and composite behind `nvs_jax.render.splat.splat_points` (``selection="tiles"``):
selection and alpha compositing tile by tile with no [H W, K] slot table, and its hand-written VJP.
Private: `splat_points` is the interface and hands in its influence kernel (``weights``), so the
kernel and its custom VJP live once, in `nvs_jax.render.splat`."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from nvs_jax import camera
from nvs_jax.render._splat_select import sort_pairs, window_size


def _segmented_exclusive_product(x, start):
    """Exclusive running product of x [W, Q] along W within segments that begin where start [W] is
    True. Multiplications only (exact gradients where a factor is 0)."""

    def combine(a, b):
        fa, va = a
        fb, vb = b
        return fa | fb, jnp.where(fb[:, None], vb, va * vb)

    _, incl = jax.lax.associative_scan(combine, (start, x))
    prev = jnp.concatenate([jnp.ones_like(incl[:1]), incl[:-1]], axis=0)
    return jnp.where(start[:, None], jnp.ones_like(x), prev)


def composite_tiles(u_s, v_s, valid_s, order, pts_pad, feat_pad, kmat, *, image_size, k, radius, falloff,
                    gamma, compositor, clamp, tile, capacity, block, weights, norm_eps):
    """Selection and compositing at once, tile by tile, with no [H W, K] slot table.

    The image is cut into ``tile`` x ``tile`` pixel tiles. Every (point, tile) pair whose footprint
    can reach a pixel centre of the tile is listed; one sort of packed (tile, z-rank) keys groups the
    lists by tile in z order. A tile's list is cut into work items of ``capacity`` candidates (a tile
    with more candidates gets several consecutive items, so nothing is ever dropped; the number of
    items is bounded statically by tiles + pairs / capacity). Items run in blocks of ``block``; the
    used items are a prefix, and the blocks past it are skipped by a `lax.cond` (a cloud fills far
    fewer pairs than the bound of m^2 tiles per point). Each item is processed densely: a scan over
    its candidates, front to back, keeps the running per-pixel count (the K-nearest rule, started
    from the counts of the tile's earlier items) and the running transmittance, and emits each
    candidate's compositing weight; the features are one batched product per item
    [tile^2, capacity] x [capacity, C], which reads each candidate's feature row once per tile
    instead of once per covered pixel. Items of a tile combine exactly because alpha compositing is
    associative: out = sum_c (prod_{c' < c} T_c') out_c (see `_tile_composite`).

    Returns features [H, W, C], depth [H, W], coverage [H, W].
    """
    h, w = image_size
    n = u_s.shape[0]
    geo = u_s.dtype
    t = tile
    nty, ntx = -(-h // t), -(-w // t)
    nt = nty * ntx
    q = t * t

    # (point, tile) pairs: the tiles overlapped by the point's pixel window, clipped to the image, and
    # whose pixel-centre rectangle is within the radius of the point.
    x_lo = jnp.maximum(jnp.ceil(u_s - radius), 0.0).astype(jnp.int32)
    x_hi = jnp.minimum(jnp.floor(u_s + radius), w - 1.0).astype(jnp.int32)
    y_lo = jnp.maximum(jnp.ceil(v_s - radius), 0.0).astype(jnp.int32)
    y_hi = jnp.minimum(jnp.floor(v_s + radius), h - 1.0).astype(jnp.int32)
    ok = valid_s & (x_lo <= x_hi) & (y_lo <= y_hi)
    win = window_size(radius)
    m = (win - 1 + t - 1) // t + 1  # most tiles a window of `win` pixels spans per axis
    off = jnp.arange(m, dtype=jnp.int32)
    tx = (x_lo // t)[:, None, None] + off[None, None, :]  # [N, 1, m]
    ty = (y_lo // t)[:, None, None] + off[None, :, None]  # [N, m, 1]
    ex = jnp.maximum(jnp.maximum((tx * t).astype(geo) - u_s[:, None, None],
                                 u_s[:, None, None] - jnp.minimum(tx * t + t - 1, w - 1).astype(geo)), 0.0)
    ey = jnp.maximum(jnp.maximum((ty * t).astype(geo) - v_s[:, None, None],
                                 v_s[:, None, None] - jnp.minimum(ty * t + t - 1, h - 1).astype(geo)), 0.0)
    pair_ok = (ok[:, None, None] & (tx <= (x_hi // t)[:, None, None]) & (ty <= (y_hi // t)[:, None, None])
               & (ex * ex + ey * ey <= radius * radius))
    tile_id = jnp.where(pair_ok, ty * ntx + tx, nt).reshape(-1)
    rank = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None, None], pair_ok.shape).reshape(-1)
    n_pairs = tile_id.shape[0]
    tile_sorted, rank_sorted = sort_pairs(tile_id, rank, nt, n)

    # Work items: ceil(count / capacity) consecutive items per tile; a static bound on their number.
    first = jnp.searchsorted(tile_sorted, jnp.arange(nt + 1, dtype=jnp.int32), side="left").astype(jnp.int32)
    count = first[1:] - first[:-1]  # [nt]
    chunks = (count + capacity - 1) // capacity
    ends = jnp.cumsum(chunks)
    n_items = nt + -(-n_pairs // capacity)
    ib = min(block, n_items)  # items run in nb blocks of ib (see _tile_composite)
    nb = -(-n_items // ib)
    n_items = nb * ib
    item = jnp.arange(n_items, dtype=jnp.int32)
    item_tile = jnp.searchsorted(ends, item, side="right").astype(jnp.int32)  # nt = unused item
    used = item_tile < nt
    item_tile_c = jnp.minimum(item_tile, nt - 1)
    chunk = item - (ends[item_tile_c] - chunks[item_tile_c])
    start = used & (chunk == 0)
    pos = first[item_tile_c][:, None] + chunk[:, None] * capacity + jnp.arange(capacity, dtype=jnp.int32)[None]
    in_list = used[:, None] & (pos < first[item_tile_c + 1][:, None])
    cand = jnp.where(in_list, rank_sorted[jnp.minimum(pos, n_pairs - 1)], n)  # [I, P] z-rank, n = none
    order_pad = jnp.concatenate([order, jnp.full((1,), n, jnp.int32)])
    src = jax.lax.stop_gradient(order_pad[cand])  # original point index, n = the padding row

    # Pixel centres of each item's tile.
    a = jnp.arange(q, dtype=jnp.int32)
    pix_i = (item_tile_c // ntx)[:, None] * t + (a // t)[None]  # [I, Q]
    pix_j = (item_tile_c % ntx)[:, None] * t + (a % t)[None]
    in_img = used[:, None] & (pix_i < h) & (pix_j < w)
    fi, fj = pix_i.astype(geo), pix_j.astype(geo)

    # Candidate geometry, differentiable through the points.
    uv, z = camera.project(pts_pad[src], kmat)  # [I, P, 2], [I, P]
    u, v = uv[..., 0], uv[..., 1]

    def blocked(x):  # [I, ...] -> [nb, ib, ...]
        return x.reshape((nb, ib) + x.shape[1:])

    # Items are handed to tiles in order, so the used ones are a prefix (ends[-1] of them): blocks
    # past it are skipped, in the forward and in the backward pass.
    block_used = jnp.arange(nb, dtype=jnp.int32) * ib < ends[-1]
    pix_b = (blocked(fi), blocked(fj), blocked(in_img))

    # The counts of a tile's earlier items start each item's K-nearest rule (no gradient).
    if k < n:
        def count(fi_b, fj_b, img_b, list_b, u_b, v_b):
            cov = (u_b[:, None, :] - fj_b[:, :, None]) ** 2 + (v_b[:, None, :] - fi_b[:, :, None]) ** 2 <= radius * radius
            return jnp.sum(cov & list_b[:, None, :] & img_b[:, :, None], axis=-1, dtype=jnp.int32)  # [ib, Q]

        def body(_, x):
            return None, jax.lax.cond(x[0], count, lambda *a: jnp.zeros((ib, q), jnp.int32), *x[1:])

        us, vs = jax.lax.stop_gradient(u), jax.lax.stop_gradient(v)
        cnt = jax.lax.scan(body, None, (block_used,) + pix_b + (blocked(in_list), blocked(us), blocked(vs)))[1]
        cnt = cnt.reshape(n_items, q)
        csum = jnp.cumsum(cnt, axis=0) - cnt
        base = csum[jnp.maximum(item - chunk, 0)]  # the tile's first item
        count0 = jnp.where(used[:, None], csum - base, 0)
    else:
        count0 = jnp.zeros((n_items, q), jnp.int32)

    # A tile's items in one block form a segment: where it starts and ends inside the block.
    tile_of = jnp.where(used, item_tile, nt)
    pos_in_block = item % ib
    seg_start = start | (pos_in_block == 0)
    nxt = jnp.concatenate([tile_of[1:], jnp.full((1,), -1, jnp.int32)])
    seg_last = (tile_of != nxt) | (pos_in_block == ib - 1)
    plan = (block_used, pix_b, tuple(blocked(x) for x in (src, in_list, count0, tile_of, seg_start, seg_last)))
    cfg = (nt, k, radius, falloff, gamma, clamp, weights, compositor)
    out_t, z_t, trans_t, ws = _tile_composite(blocked(u), blocked(v), blocked(z), feat_pad, plan, cfg)
    cov_t = 1.0 - trans_t  # a tile no point reaches keeps transmittance 1
    if compositor == "norm_wsum":
        norm = jnp.maximum(ws, norm_eps)
        out_t = out_t / norm[:, :, None]
        z_t = z_t / norm

    def to_image(x):  # [nt, Q, ...] -> [H, W, ...]
        x = x.reshape((nty, ntx, t, t) + x.shape[2:])
        x = jnp.moveaxis(x, 2, 1).reshape((nty * t, ntx * t) + x.shape[4:])
        return x[:h, :w]

    return to_image(out_t), to_image(z_t), to_image(cov_t)


def _item_geometry(u_b, v_b, z_b, list_b, count0_b, fi, fj, img, *, k, radius, falloff, gamma, clamp, weights,
                   compositor):
    """Front-to-back pass over the candidates of a block of work items (no features).

    u_b, v_b, z_b, list_b: [ib, P] candidate projections, depths and presence; count0_b [ib, Q] the
    covering candidates of the tile's earlier items (the K-nearest rule); fi, fj, img: [ib, Q] the
    item's pixel centres and whether they are in the image. A checkpointed scan over P keeps the
    running count and transmittance. Returns contrib [P, ib, Q] (the weight of candidate p in pixel
    q, Eq. 2), the item's transmittance [ib, Q], its depth sum_p contrib z and its weight sum_p
    contrib (norm_wsum only; 0 otherwise).
    """

    @functools.partial(jax.checkpoint, prevent_cse=False)
    def step(carry, x):
        cnt, trans, zacc, wacc = carry
        u_p, v_p, z_p, e_p = x  # [ib] each
        du, dv = u_p[:, None] - fj, v_p[:, None] - fi
        dus, dvs = jax.lax.stop_gradient(du), jax.lax.stop_gradient(dv)
        cov = (dus * dus + dvs * dvs <= radius * radius) & e_p[:, None] & img
        wgt = weights(du, dv, cov & (cnt < k), radius, falloff, clamp, gamma)
        contrib = wgt * trans if compositor == "alpha" else wgt
        wacc = wacc + contrib if compositor == "norm_wsum" else wacc  # only norm_wsum divides by it
        carry = (cnt + cov.astype(jnp.int32), trans * (1.0 - wgt), zacc + contrib * z_p[:, None], wacc)
        return carry, contrib

    zero = jnp.zeros(count0_b.shape, u_b.dtype)
    init = (count0_b, jnp.ones_like(zero), zero, zero)
    xs = tuple(jnp.moveaxis(x, 1, 0) for x in (u_b, v_b, z_b, list_b))
    (_, trans, zacc, wacc), contrib = jax.lax.scan(step, init, xs)
    return contrib, trans, zacc, wacc


def _reverse_affine_scan(c, m):
    """x_j = c_j + m_j x_{j+1} along axis 0 (x past the end is 0): an associative scan of affine maps,
    multiplications and additions only."""

    def combine(later, earlier):  # with reverse=True the first argument is the later element
        c_l, m_l = later
        c_e, m_e = earlier
        return c_e + m_e * c_l, m_e * m_l

    return jax.lax.associative_scan(combine, (c, m), reverse=True)[0]


def _geometry(cfg):
    """`_item_geometry` with the static options of a `_tile_composite` cfg."""
    _, k, radius, falloff, gamma, clamp, weights, compositor = cfg
    return functools.partial(_item_geometry, k=k, radius=radius, falloff=falloff, gamma=gamma, clamp=clamp,
                             weights=weights, compositor=compositor)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5,))
def _tile_composite(u, v, z, feat_pad, plan, cfg):
    """Composite every tile from its work items, block by block.

    u, v, z: [nb, ib, P] candidate geometry (differentiable); feat_pad: [N + 1, C] features (row N
    = empty); plan: (block_used [nb], (fi, fj, img) [nb, ib, Q], (src, in_list [nb, ib, P],
    count0 [nb, ib, Q], tile [nb, ib], seg_start, seg_last [nb, ib])), static cfg.

    Blocks run in order under a `lax.cond` that skips the unused ones. In each block the candidate
    features are gathered, composited by one batched product [Q, P] x [P, C] per item, scaled by the
    transmittance of the tile's earlier items (carried from block to block per tile, and a segmented
    product inside the block) and added into the tile's output, which lives in the loop carry: no
    per-item [I, Q, C] or [I, P, C] array is ever stored. The backward runs the blocks in reverse
    with the adjoint of each tile's running transmittance in the carry (below).

    Returns per tile [nt, Q, ...]: features, depth, transmittance (1 - coverage) and weight sum.
    """
    return _tile_composite_fwd(u, v, z, feat_pad, plan, cfg)[0]


def _tile_composite_fwd(u, v, z, feat_pad, plan, cfg):
    nt, *_, compositor = cfg
    geom = _geometry(cfg)
    ib, q = plan[1][0].shape[1:]
    geo = u.dtype
    alpha = compositor == "alpha"

    # Under vmap, one image after another (everything it uses is an argument): the conds stay real.
    @jax.custom_batching.sequential_vmap
    def run_blocks(feat_pad, xs):
        def work(carry, x):
            out, zs, ws, run = carry
            u_b, v_b, z_b, (fi, fj, img), src_b, list_b, count0_b, tile_b, start_b, last_b = x
            contrib, trans, zacc, wacc = geom(u_b, v_b, z_b, list_b, count0_b, fi, fj, img)
            out_b = jnp.einsum("piq,ipc->iqc", contrib, feat_pad[src_b])
            prev = run[tile_b] * _segmented_exclusive_product(trans, start_b)  # the tile's earlier items
            if alpha:
                out_b, zacc = out_b * prev[:, :, None], zacc * prev
            out = out.at[tile_b].add(out_b, indices_are_sorted=True)
            zs = zs.at[tile_b].add(zacc, indices_are_sorted=True)
            ws = ws.at[tile_b].add(wacc, indices_are_sorted=True)
            run = run.at[jnp.where(last_b, tile_b, nt + 1)].set(prev * trans, mode="drop")
            return (out, zs, ws, run), prev

        def skip(carry, x):
            return carry, jnp.ones((ib, q), geo)

        def body(carry, x):
            return jax.lax.cond(x[0], work, skip, carry, x[1:])

        zero = jnp.zeros((nt + 1, q), geo)
        init = (jnp.zeros((nt + 1, q, feat_pad.shape[1]), feat_pad.dtype), zero, zero, jnp.ones_like(zero))
        return jax.lax.scan(body, init, xs)

    block_used, pix_b, (src, in_list, count0, tile, seg_start, seg_last) = plan
    (out, zs, ws, run), prev = run_blocks(
        feat_pad, (block_used, u, v, z, pix_b, src, in_list, count0, tile, seg_start, seg_last))
    return (out[:nt], zs[:nt], run[:nt], ws[:nt]), (u, v, z, feat_pad, plan, prev)


def _tile_composite_bwd(cfg, res, g):
    # Per tile, with P_j the transmittance before item j (P_{j+1} = P_j tau_j) and D the product
    # g_out . features: d P_j = sum_p contrib D + g_z zacc_j (alpha), and the adjoint a_j of P_j
    # obeys a_j = d P_j + tau_j a_{j+1}, a_{last+1} = g_trans, so d tau_j = a_{j+1} P_j. Blocks
    # run in reverse; inside a block the recurrence is an associative scan of affine maps, and the
    # adjoint at the tile's first item in the block is carried to the blocks before it.
    nt, *_, compositor = cfg
    geom = _geometry(cfg)
    alpha = compositor == "alpha"

    @jax.custom_batching.sequential_vmap
    def run_blocks(feat_pad, g, xs):
        g_out, g_z, g_trans, g_w = (jnp.concatenate([x, jnp.zeros_like(x[:1])]) for x in g)  # row nt: no tile

        def work(carry, x):
            d_feat, adj = carry
            u_b, v_b, z_b, (fi, fj, img), src_b, list_b, count0_b, tile_b, start_b, last_b, prev_b = x
            (contrib, trans, zacc, _), vjp = jax.vjp(
                lambda u_, v_, z_: geom(u_, v_, z_, list_b, count0_b, fi, fj, img), u_b, v_b, z_b)
            g_out_b, g_z_b = g_out[tile_b], g_z[tile_b]
            d = jnp.einsum("iqc,ipc->piq", g_out_b, feat_pad[src_b])  # [P, ib, Q]
            if alpha:
                d_prev = jnp.sum(contrib * d, axis=0) + g_z_b * zacc
                g_out_b, g_z_b, d = g_out_b * prev_b[:, :, None], g_z_b * prev_b, d * prev_b[None]
            else:
                d_prev = jnp.zeros_like(trans)
            after = jnp.where(last_b[:, None], adj[tile_b], 0.0)  # a_{j+1} from later blocks
            a = _reverse_affine_scan(d_prev + trans * after, jnp.where(last_b[:, None], 0.0, trans))
            a_next = jnp.where(last_b[:, None], after, jnp.concatenate([a[1:], jnp.zeros_like(a[:1])]))
            adj = adj.at[jnp.where(start_b, tile_b, nt + 1)].set(a, mode="drop")
            d_u, d_v, d_z = vjp((d, a_next * prev_b, g_z_b, g_w[tile_b]))
            d_feat = d_feat.at[src_b].add(jnp.einsum("piq,iqc->ipc", contrib, g_out_b))
            return (d_feat, adj), (d_u, d_v, d_z)

        def skip(carry, x):
            zero = jnp.zeros_like(x[0])
            return carry, (zero, zero, zero)

        def body(carry, x):
            return jax.lax.cond(x[0], work, skip, carry, x[1:])

        return jax.lax.scan(body, (jnp.zeros_like(feat_pad), g_trans), xs, reverse=True)

    u, v, z, feat_pad, plan, prev = res
    block_used, pix_b, (src, in_list, count0, tile, seg_start, seg_last) = plan
    (d_feat, _), (d_u, d_v, d_z) = run_blocks(
        feat_pad, tuple(g), (block_used, u, v, z, pix_b, src, in_list, count0, tile, seg_start, seg_last, prev))
    return d_u, d_v, d_z, d_feat, None


_tile_composite.defvjp(_tile_composite_fwd, _tile_composite_bwd)
