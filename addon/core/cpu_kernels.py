"""The CPU engine's compiled kernels (numba): O-PBR streaming of one batch of repetitions.

The same process as the GPU kernels (``gpu_shaders/stream_lib.glsl``), operation for operation in
float32 where the GPU works in float32, so that a candidate made here has the GPU's bits:

- the counter-based hash pcg3d of (candidate id, repetition, 2·seed [+ 1]), in uint32 arithmetic
  (kept in uint64 and masked: numba has no wrapping uint32 scalars);
- the cell by the block's guide table and a forward scan of its float32 cumulative fractions,
  a uniform point (folded barycentrics; trilinear cells: uniform ξ with |det J| thinning), the
  scalar, the thinning u·A_c < a(s) by the per-bin bound table, else the TF;
- the exact coverage splat (the same cone box and per-subpixel distance test) and the
  nearest-first rule: one packed 64-bit key per subpixel, depth bits << 32 | id, kept by a
  minimum, so the winner is the nearest candidate, ties to the smallest id, as the GPU's exact
  id pass makes it; the winner's colour is written when it is made (no colour pass);
- Welford's mean and M2 over the repetitions in order, per pixel, as ``stream_accumulate_comp``.

Designed for the CPU: a batch is split into tasks of R consecutive repetitions, one thread each
(``prange``), with its own key images; a task walks the blocks in order and makes each block's
candidates for its R repetitions together, so the block's cells and nodes stay in cache. Block
counts are Poisson(Λ_b) drawn from the hash inside the kernel (:func:`block_counts`), or given
(the GPU's numpy counts, for a render bit-equal with the GPU's).

No bpy; numba is imported here only (core/cpu_engine.py imports this module lazily).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

F = np.float32
U64 = np.uint64
M32 = U64(0xFFFFFFFF)
C_MUL = U64(1664525)
C_ADD = U64(1013904223)
S16 = U64(16)
S8 = U64(8)
S32 = U64(32)
U24 = F(1.0 / 16777216.0)
ONE = F(1.0)
ZERO = F(0.0)
HALF = F(0.5)
TWO = F(2.0)
MAX_OPACITY = F(1.0 - 1.0e-6)
EPS_BOX = F(2e-3)
NO_ID = U64(0xFFFFFFFF)
EMPTY_KEY = U64((0x7F7FFFFF << 32) | 0xFFFFFFFF)
POISSON_MARK = U64(0xF0000000)  # block-count streams: ids 0xF....... are no candidate's
GOLDEN = U64(0x9E3779B9)


@njit(cache=True, inline="always")
def _f24(u):
    """A 24-bit integer held in uint64 as float32, exactly (through int64: x86 converts signed
    integers in one instruction, unsigned 64-bit ones in a branchy sequence)."""
    return F(np.int64(u))


@njit(cache=True, inline="always")
def pcg3d(x, y, z):
    """pcg3d (Jarzynski & Olano 2020) of three uint32 held in uint64, as stream_lib.glsl."""
    x = (x * C_MUL + C_ADD) & M32
    y = (y * C_MUL + C_ADD) & M32
    z = (z * C_MUL + C_ADD) & M32
    x = (x + y * z) & M32
    y = (y + z * x) & M32
    z = (z + x * y) & M32
    x ^= x >> S16
    y ^= y >> S16
    z ^= z >> S16
    x = (x + y * z) & M32
    y = (y + z * x) & M32
    z = (z + x * y) & M32
    return x, y, z


# -- block counts -----------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def _uniform53(kx, ky, kz, t):
    a, b, _ = pcg3d(kx, ky, (kz + t) & M32)
    return (float(a >> U64(5)) * 67108864.0 + float(b >> U64(6))) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def _poisson(lam, exp_neg, kx, ky, kz):
    """Poisson(lam) from the uniforms of the stream (kx, ky, kz): inversion from 0 below 10
    (exp_neg = e^-lam), else Hörmann's PTRS (transformed rejection, as numpy's), float64."""
    if lam <= 0.0:
        return 0
    t = U64(0)
    if lam < 10.0:
        u = _uniform53(kx, ky, kz, t)
        k = 0
        p = exp_neg
        c = p
        while u >= c and k < 1000:
            k += 1
            p *= lam / k
            c += p
        return k
    slam = math.sqrt(lam)
    loglam = math.log(lam)
    b = 0.931 + 2.53 * slam
    a = -0.059 + 0.02483 * b
    invalpha = 1.1239 + 1.1328 / (b - 3.4)
    vr = 0.9277 - 3.6224 / (b - 2.0)
    while True:
        U = _uniform53(kx, ky, kz, t) - 0.5
        V = _uniform53(kx, ky, kz, t + U64(1))
        t += U64(2)
        us = 0.5 - abs(U)
        k = math.floor((2.0 * a / us + b) * U + lam + 0.43)
        if us >= 0.07 and V <= vr:
            return int(k)
        if k < 0 or (us < 0.013 and V > us):
            continue
        if math.log(V) + math.log(invalpha) - math.log(a / (us * us) + b) <= -lam + k * loglam - math.lgamma(k + 1.0):
            return int(k)


@njit(cache=True, parallel=True)
def block_counts(block_lam, block_exp, seed, first_rep, count, volume_index, off):
    """off[i] = prefix sums of the block counts of repetition first_rep + i: block b's count is
    Poisson(Λ_b) from the stream pcg3d(0xF0000000 | volume << 24 | b, repetition, 2·seed)
    (no candidate id has the top nibble 0xF), so any range of repetitions gives the same counts."""
    nb = block_lam.shape[0]
    seed2 = (U64(seed) * U64(2)) & M32
    vb = POISSON_MARK | (U64(volume_index) << U64(24))
    for i in prange(count):
        rep = U64(first_rep + i) & M32
        off[i, 0] = 0
        acc = 0
        for b in range(nb):
            kx, ky, kz = pcg3d(vb | U64(b), rep, seed2)
            acc += _poisson(block_lam[b], block_exp[b], kx, ky, kz)
            off[i, b + 1] = acc


# -- the transfer function ---------------------------------------------------------------------------
@njit(cache=True, inline="always")
def _tf_lookup(tf, tfg, tfsc, row, n, s):
    """Piecewise-linear TF row at s (held at the ends): channels 1..3 mixed as llvmpipe mixes
    them, a + w·(b − a). The knot interval (the largest lo with x[lo] ≤ s) is found from the guide
    row tfg (the knot at or before each of its bins' lower edges, one bin early) and a forward
    scan: the same interval as the GPU's binary search, which is unique."""
    if not (s > tf[row, 0, 0]):
        return tf[row, 0, 1], tf[row, 0, 2], tf[row, 0, 3]
    if not (s < tf[row, n - 1, 0]):
        return tf[row, n - 1, 1], tf[row, n - 1, 2], tf[row, n - 1, 3]
    g = tfg.shape[1]
    b = int(min(max((s - tf[row, 0, 0]) * tfsc[row], ZERO), F(g - 1)))
    lo = tfg[row, b]
    while tf[row, lo + 1, 0] <= s:
        lo += 1
    hi = lo + 1
    ax = tf[row, lo, 0]
    bx = tf[row, hi, 0]
    w = (s - ax) / (bx - ax) if bx > ax else ONE
    a1 = tf[row, lo, 1]
    a2 = tf[row, lo, 2]
    a3 = tf[row, lo, 3]
    return a1 + w * (tf[row, hi, 1] - a1), a2 + w * (tf[row, hi, 2] - a2), a3 + w * (tf[row, hi, 3] - a3)


@njit(cache=True, inline="always")
def _optical_depth(tf, tfg, tfsc, n, s):
    al, om, _ = _tf_lookup(tf, tfg, tfsc, 0, n, s)
    a = min(al, MAX_OPACITY)
    if a < F(0.05):
        return a * (ONE + a * (HALF + a * (F(1.0 / 3.0) + a * (F(0.25) + a * (F(0.2) + a * F(1.0 / 6.0))))))
    if a < HALF:
        return -np.log(ONE - a)
    return -np.log(max(om, F(1.0e-6)))


@njit(cache=True, inline="always")
def _thin_accept(tf, tfg, tfsc, n, bins, x, s):
    b = min(int(min(max(s, ZERO), ONE) * F(bins)), bins - 1)
    if x < tf[2, b, 0]:
        return True
    if x >= tf[2, b, 1]:
        return False
    return x < _optical_depth(tf, tfg, tfsc, n, s)


# -- candidates ---------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def _pick_slot(first, n, r0, guide, frac):
    u = _f24(r0) * U24
    bn = int((r0 * U64(n)) >> U64(24))  # floor(u·n) exactly: the high word of (r0·2⁸)·n
    i = first + guide[first + bn]
    last = first + n - 1
    while not (u < frac[i]) and i < last:
        i += 1
    return i


@njit(cache=True, inline="always")
def _tri(n0, n1, n2, n3, n4, n5, n6, n7, r, s, t, r1, s1, t1):
    """One component of the trilinear map (VTK hexahedron order) at ξ and its ξ-derivatives, as
    hex_eval of stream_lib.glsl."""
    q = t1 * (s1 * (r1 * n0 + r * n1) + s * (r * n2 + r1 * n3)) + t * (s1 * (r1 * n4 + r * n5) + s * (r * n6 + r1 * n7))
    dr = t1 * (s1 * (n1 - n0) + s * (n2 - n3)) + t * (s1 * (n5 - n4) + s * (n6 - n7))
    ds = t1 * (r1 * (n3 - n0) + r * (n2 - n1)) + t * (r1 * (n7 - n4) + r * (n6 - n5))
    dt = s1 * (r1 * (n4 - n0) + r * (n5 - n1)) + s * (r * (n6 - n2) + r1 * (n7 - n3))
    return q, dr, ds, dt


@njit(cache=True, inline="always")
def _hex_comp(nodes, cells, cell, c, r, s, t, r1, s1, t1):
    return _tri(nodes[cells[cell, 0], c], nodes[cells[cell, 1], c], nodes[cells[cell, 2], c],
                nodes[cells[cell, 3], c], nodes[cells[cell, 4], c], nodes[cells[cell, 5], c],
                nodes[cells[cell, 6], c], nodes[cells[cell, 7], c], r, s, t, r1, s1, t1)


@njit(cache=True, inline="always")
def _cross(ax, ay, az, bx, by, bz):
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


@njit(cache=True, inline="always")
def _tet_point(r1, r2, r3):
    """Folded barycentric coordinates (Rocchini and Cignoni 2000), as make_candidate."""
    s = _f24(r1) * U24
    t = _f24(r2) * U24
    v = _f24(r3) * U24
    if s + t > ONE:
        s = ONE - s
        t = ONE - t
    if t + v > ONE:
        tmp = v
        v = ONE - s - t
        t = ONE - tmp
    elif s + t + v > ONE:
        tmp = v
        v = s + t + v - ONE
        s = ONE - t - tmp
    return s, t, v


@njit(cache=True, inline="always")
def _make_tet(nodes, cells, cellval, cell, celldata, h0y, h0z, r3, r4, slot_a, tf, tfg, tfsc, n_knots, bins, lambert):
    """A uniform point of the tetrahedron, its scalar and thinning; (accepted, p, s, gradient)."""
    ps, pt, pv = _tet_point(h0y >> S8, h0z >> S8, r3)
    a = cells[cell, 0]
    b = cells[cell, 1]
    c = cells[cell, 2]
    d = cells[cell, 3]
    px = nodes[a, 0] + ps * (nodes[b, 0] - nodes[a, 0]) + pt * (nodes[c, 0] - nodes[a, 0]) + pv * (nodes[d, 0] - nodes[a, 0])
    py = nodes[a, 1] + ps * (nodes[b, 1] - nodes[a, 1]) + pt * (nodes[c, 1] - nodes[a, 1]) + pv * (nodes[d, 1] - nodes[a, 1])
    pz = nodes[a, 2] + ps * (nodes[b, 2] - nodes[a, 2]) + pt * (nodes[c, 2] - nodes[a, 2]) + pv * (nodes[d, 2] - nodes[a, 2])
    if celldata:
        sv = cellval[cell]
    else:
        sv = nodes[a, 3] + ps * (nodes[b, 3] - nodes[a, 3]) + pt * (nodes[c, 3] - nodes[a, 3]) + pv * (nodes[d, 3] - nodes[a, 3])
    ok = _thin_accept(tf, tfg, tfsc, n_knots, bins, _f24(r4) * U24 * slot_a, sv)
    return ok, px, py, pz, sv, ZERO, ZERO, ZERO  # the gradient: made when the candidate wins


@njit(cache=True, inline="always")
def _make_hex(nodes, cells, cellval, cell, celldata, h0y, h0z, r3, r4, slot_a, tf, tfg, tfsc, n_knots, bins, lambert):
    """A uniform ξ of the trilinear cell, kept with probability |det J| a(s) / (H_c A_c)."""
    r = _f24(h0y >> S8) * U24
    s = _f24(h0z >> S8) * U24
    t = _f24(r3) * U24
    r1 = ONE - r
    s1 = ONE - s
    t1 = ONE - t
    px, xr, xs, xt = _hex_comp(nodes, cells, cell, 0, r, s, t, r1, s1, t1)
    py, yr, ys, yt = _hex_comp(nodes, cells, cell, 1, r, s, t, r1, s1, t1)
    pz, zr, zs, zt = _hex_comp(nodes, cells, cell, 2, r, s, t, r1, s1, t1)
    qw, wr, ws, wt = _hex_comp(nodes, cells, cell, 3, r, s, t, r1, s1, t1)
    sv = cellval[cell] if celldata else qw
    ax, ay, az = _cross(xs, ys, zs, xt, yt, zt)
    hj = abs(xr * ax + yr * ay + zr * az)
    ok = hj > ZERO and _thin_accept(tf, tfg, tfsc, n_knots, bins, _f24(r4) * U24 * slot_a / hj, sv)
    gx = ZERO
    gy = ZERO
    gz = ZERO
    if ok and lambert and not celldata:
        bx, by, bz = _cross(xt, yt, zt, xr, yr, zr)
        cx, cy, cz = _cross(xr, yr, zr, xs, ys, zs)
        gx = wr * ax + ws * bx + wt * cx
        gy = wr * ay + ws * by + wt * cy
        gz = wr * az + ws * bz + wt * cz
    return ok, px, py, pz, sv, gx, gy, gz


@njit(cache=True, inline="always")
def _normal_tet(nodes, i0, i1, i2, i3):
    e1x = nodes[i1, 0] - nodes[i0, 0]
    e1y = nodes[i1, 1] - nodes[i0, 1]
    e1z = nodes[i1, 2] - nodes[i0, 2]
    e2x = nodes[i2, 0] - nodes[i0, 0]
    e2y = nodes[i2, 1] - nodes[i0, 1]
    e2z = nodes[i2, 2] - nodes[i0, 2]
    e3x = nodes[i3, 0] - nodes[i0, 0]
    e3y = nodes[i3, 1] - nodes[i0, 1]
    e3z = nodes[i3, 2] - nodes[i0, 2]
    s0 = nodes[i0, 3]
    d1 = nodes[i1, 3] - s0
    d2 = nodes[i2, 3] - s0
    d3 = nodes[i3, 3] - s0
    ax, ay, az = _cross(e2x, e2y, e2z, e3x, e3y, e3z)
    bx, by, bz = _cross(e3x, e3y, e3z, e1x, e1y, e1z)
    cx, cy, cz = _cross(e1x, e1y, e1z, e2x, e2y, e2z)
    return d1 * ax + d2 * bx + d3 * cx, d1 * ay + d2 * by + d3 * cy, d1 * az + d2 * bz + d3 * cz


# -- the splat ------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def _box(cx, cy, cz, r, fw, fh, sx, sy, ox, oy, hx, hy, wx, wy, kp, ortho):
    """The subpixels [i0x, i1x] × [i0y, i1y] whose centre rays may pass within r of the view-space
    centre c (empty: i0 > i1), grown by 2·10⁻³ subpixel: a bound from c's projection where c is
    more than 2r in front of the eye, else the cone's tangent-plane box (cone_box of
    coverage_lib.glsl); the image-plane box for orthographic views. It only bounds the
    per-subpixel test, which decides; with a margin over the GPU's 10⁻³, rounding differences here
    change no decision. Subpixel x = p·sx + ox (sx = W/(2·hx), ox = W/2 − ½ − wx·sx), likewise y;
    (wx, wy) the window's centre (lens shift, core/camera.py)."""
    depth = -cz
    if ortho:
        if not (depth > ZERO):
            return 1, 1, 0, 0
        lox = cx - r
        loy = cy - r
        hix = cx + r
        hiy = cy + r
    elif depth > TWO * r:
        # |c × d̂| ≥ depth·|p − p_c| / √(1 + |p|²) for the ray through the image-plane point p
        # (p_c = c's projection): a covered subpixel has |p − p_c| ≤ r·√(1 + hx² + hy²)/depth
        # (kp = that root, with a relative margin). Two divisions instead of the cone box's eight.
        idp = ONE / depth
        e = r * kp * idp
        pcx = cx * idp
        pcy = cy * idp
        lox = pcx - e
        hix = pcx + e
        loy = pcy - e
        hiy = pcy + e
    else:
        if not (depth > -r):
            return 1, 1, 0, 0
        L2 = max(cx * cx + cy * cy + cz * cz, F(1e-37))
        sn = r * r / L2
        inv = ONE / np.sqrt(L2)
        chx = cx * inv
        chy = cy * inv
        chz = cz * inv
        den = chz * chz - sn
        if den > F(1e-7) and depth > ZERO:
            idn = ONE / den
            dx = np.sqrt(max(sn * (chz * chz + chx * chx - sn), ZERO))
            dy = np.sqrt(max(sn * (chz * chz + chy * chy - sn), ZERO))
            mx = -chx * chz
            my = -chy * chz
            lox = (mx - dx) * idn
            hix = (mx + dx) * idn
            loy = (my - dy) * idn
            hiy = (my + dy) * idn
        else:
            lox = wx - hx
            loy = wy - hy
            hix = wx + hx
            hiy = wy + hy
    p0x = min(max(np.ceil(lox * sx + ox - EPS_BOX), ZERO), fw)
    p0y = min(max(np.ceil(loy * sy + oy - EPS_BOX), ZERO), fh)
    p1x = min(max(np.floor(hix * sx + ox + EPS_BOX), F(-1.0)), fw - ONE)
    p1y = min(max(np.floor(hiy * sy + oy + EPS_BOX), F(-1.0)), fh - ONE)
    return int(p0x), int(p0y), int(p1x), int(p1y)


@njit(cache=True, parallel=True)
def splat_batch(keys, colimg, off, R, nodes, cells, cellval, slot_cell, slot_frac, slot_r, slot_a, guide,
                bfirst, bcount, tf, tfg, tfsc, n_knots, bins, mv, light, lambert, ambient, seed, first_rep, volume_index,
                is_hex, W, H, hx, hy, wx, wy, ortho, dirs, clear, shades):
    """The candidates of repetitions first_rep + [0, K) of one volume (K = off.shape[0]) splatted
    into keys[k] (W·H packed keys each), and the colour (r, g, b; α = 1) of the candidate that
    holds a subpixel's key into colimg[k] (one thread per image: no races); tasks of R
    repetitions in parallel, blocks outermost within a task. ``clear`` resets the task's key
    images first (the first volume of a batch). ``shades``: each slot's Lambert factor
    (:func:`slot_shades`, tetrahedra with node data), or empty (made per winner)."""
    K = off.shape[0]
    nb = bfirst.shape[0]
    ntask = (K + R - 1) // R
    seed2 = (U64(seed) * U64(2)) & M32
    vbits = U64(volume_index) << U64(28)
    celldata = cellval.shape[0] > 0
    for task in prange(ntask):
        k0 = task * R
        k1 = min(K, k0 + R)
        if clear:
            for k in range(k0, k1):
                keys[k, :] = EMPTY_KEY
        bits_f = np.empty(1, np.float32)
        bits_u = bits_f.view(np.uint32)
        fw = F(W)
        fh = F(H)
        # subpixel coordinate of an image-plane point: ((p − w) / h · ½ + ½) · size − ½
        sx = HALF * fw / hx
        sy = HALF * fh / hy
        ox = HALF * fw - HALF - wx * sx
        oy = HALF * fh - HALF - wy * sy
        ex = abs(wx) + hx
        ey = abs(wy) + hy
        kp = np.sqrt(ONE + ex * ex + ey * ey) * F(1.0001)
        for b in range(nb):
            first = bfirst[b]
            n = bcount[b]
            for k in range(k0, k1):
                rep = U64(first_rep + k) & M32
                j0 = off[k, b]
                j1 = off[k, b + 1]
                for j in range(j0, j1):
                    cid = vbits | U64(j)
                    h0x, h0y, h0z = pcg3d(cid, rep, seed2)
                    h1x, h1y, _ = pcg3d(cid, rep, (seed2 + U64(1)) & M32)
                    i = _pick_slot(first, n, h0x >> S8, guide, slot_frac)
                    cell = slot_cell[i]
                    if is_hex:
                        ok, px, py, pz, sv, gx, gy, gz = _make_hex(nodes, cells, cellval, cell, celldata, h0y, h0z,
                                                                   h1x >> S8, h1y >> S8, slot_a[i], tf, tfg, tfsc, n_knots,
                                                                   bins, lambert)
                    else:
                        ok, px, py, pz, sv, gx, gy, gz = _make_tet(nodes, cells, cellval, cell, celldata, h0y, h0z,
                                                                   h1x >> S8, h1y >> S8, slot_a[i], tf, tfg, tfsc, n_knots,
                                                                   bins, lambert)
                    if not ok:
                        continue
                    # view space (ModelView * vec4(p, 1))
                    vx = mv[0, 0] * px + mv[0, 1] * py + mv[0, 2] * pz + mv[0, 3]
                    vy = mv[1, 0] * px + mv[1, 1] * py + mv[1, 2] * pz + mv[1, 3]
                    vz = mv[2, 0] * px + mv[2, 1] * py + mv[2, 2] * pz + mv[2, 3]
                    i0x, i0y, i1x, i1y = _box(vx, vy, vz, slot_r[i], fw, fh, sx, sy, ox, oy, hx, hy, wx, wy, kp, ortho)
                    if i0x > i1x or i0y > i1y:
                        continue
                    # the exact coverage test per subpixel; the key: depth bits << 32 | id
                    bits_f[0] = max(-vz, F(1e-30))
                    key = (U64(bits_u[0]) << S32) | vbits | U64(j)
                    rr = slot_r[i] * slot_r[i]
                    coloured = False
                    cr = cg = cb = ZERO
                    for y in range(i0y, i1y + 1):
                        for x in range(i0x, i1x + 1):
                            if ortho:
                                ex = vx - dirs[y, x, 0]
                                ey = vy - dirs[y, x, 1]
                                d2 = ex * ex + ey * ey
                            else:
                                ux = dirs[y, x, 0]
                                uy = dirs[y, x, 1]
                                uz = dirs[y, x, 2]
                                if vx * ux + vy * uy + vz * uz <= ZERO:
                                    continue
                                qx, qy, qz = _cross(vx, vy, vz, ux, uy, uz)
                                d2 = qx * qx + qy * qy + qz * qz
                            if d2 > rr:
                                continue
                            q = y * W + x
                            if key < keys[k, q]:
                                if not coloured:  # the colour, made once the candidate wins a subpixel
                                    coloured = True
                                    cr, cg, cb = _tf_lookup(tf, tfg, tfsc, 1, n_knots, sv)
                                    if lambert and not celldata and shades.shape[0] > 0:
                                        shade = shades[i]  # the tetrahedron's (slot_shades)
                                        cr *= shade
                                        cg *= shade
                                        cb *= shade
                                    elif lambert and not celldata:
                                        if not is_hex:
                                            gx, gy, gz = _normal_tet(nodes, cells[cell, 0], cells[cell, 1],
                                                                     cells[cell, 2], cells[cell, 3])
                                        ll = np.sqrt(gx * gx + gy * gy + gz * gz)
                                        if ll > ZERO:
                                            shade = ambient + (ONE - ambient) * abs(
                                                gx / ll * light[0] + gy / ll * light[1] + gz / ll * light[2])
                                            cr *= shade
                                            cg *= shade
                                            cb *= shade
                                keys[k, q] = key
                                colimg[k, q, 0] = cr
                                colimg[k, q, 1] = cg
                                colimg[k, q, 2] = cb


@njit(cache=True, parallel=True)
def slot_shades(nodes, cells, slot_cell, light, ambient, out):
    """Per slot, the Lambert factor ambient + (1 − ambient)·|n̂·l| of its tetrahedron's field
    gradient (1 where the gradient is 0), in splat_batch's float32 operations: the factor a
    winner's colour is multiplied by, made once per camera instead of once per winner."""
    for i in prange(slot_cell.shape[0]):
        c = slot_cell[i]
        gx, gy, gz = _normal_tet(nodes, cells[c, 0], cells[c, 1], cells[c, 2], cells[c, 3])
        ll = np.sqrt(gx * gx + gy * gy + gz * gz)
        shade = ONE
        if ll > ZERO:
            shade = ambient + (ONE - ambient) * abs(gx / ll * light[0] + gy / ll * light[1] + gz / ll * light[2])
        out[i] = shade


@njit(cache=True, parallel=True)
def accumulate(keys32, keysf, colimg, ls, w, h, count0, mean, m2, aux, subvar, exact):
    """Fold repetitions [0, K) of the batch into the running mean and M2, per pixel: the Ls × Ls
    subpixels' winners' colours (transparent black where none) box-filtered. count0 repetitions
    are already in (mean, m2, aux); the first repetition of an ensemble with Ls > 1 also stores
    the variance of its subpixels. keys32/keysf: the keys as (id, depth bits) uint32 pairs and as
    floats (depth at 2i + 1). One pixel row per iteration, the repetitions outer and the row's
    pixels inner (each repetition's images read in order, the row's state in a small buffer).

    ``exact``: Welford per repetition in float32, stream_accumulate_comp's operations (the GPU's
    bits); else the batch's sums and sums of squares in float64, merged into (mean, M2) once per
    batch by Chan's parallel formula (no division per repetition: the same statistics to float32
    rounding, several times faster)."""
    K = keys32.shape[0]
    W = w * ls
    n = F(ls * ls)
    for py in prange(h):
        lm = mean[py].copy()
        lq = m2[py].copy()
        ld = aux[py].copy()
        sb = np.zeros((w, 4))
        se = np.zeros((w, 4))
        for k in range(K):
            cnt = count0 + k + 1
            fc = F(cnt)
            for px in range(w):
                s0 = ZERO
                s1 = ZERO
                s2 = ZERO
                s3 = ZERO
                t0 = ZERO
                t1 = ZERO
                t2 = ZERO
                t3 = ZERO
                dmin = ld[px]
                for jj in range(ls):
                    for ii in range(ls):
                        q = (py * ls + jj) * W + px * ls + ii
                        if keys32[k, 2 * q] != NO_ID:
                            dmin = min(dmin, keysf[k, 2 * q + 1])
                            c0 = colimg[k, q, 0]
                            c1 = colimg[k, q, 1]
                            c2 = colimg[k, q, 2]
                            s0 += c0
                            s1 += c1
                            s2 += c2
                            s3 += ONE
                            t0 += c0 * c0
                            t1 += c1 * c1
                            t2 += c2 * c2
                            t3 += ONE
                ld[px] = dmin
                x0 = s0 / n
                x1 = s1 / n
                x2 = s2 / n
                x3 = s3 / n
                if cnt == 1 and ls > 1:
                    subvar[py, px, 0] = max((t0 - s0 * s0 / n) / (n - ONE), ZERO)
                    subvar[py, px, 1] = max((t1 - s1 * s1 / n) / (n - ONE), ZERO)
                    subvar[py, px, 2] = max((t2 - s2 * s2 / n) / (n - ONE), ZERO)
                    subvar[py, px, 3] = max((t3 - s3 * s3 / n) / (n - ONE), ZERO)
                if exact:
                    for c, x in ((0, x0), (1, x1), (2, x2), (3, x3)):
                        d = x - lm[px, c]
                        lm[px, c] += d / fc
                        lq[px, c] += d * (x - lm[px, c])
                else:
                    sb[px, 0] += x0
                    sb[px, 1] += x1
                    sb[px, 2] += x2
                    sb[px, 3] += x3
                    se[px, 0] += float(x0) * x0
                    se[px, 1] += float(x1) * x1
                    se[px, 2] += float(x2) * x2
                    se[px, 3] += float(x3) * x3
        if not exact:  # Chan et al.: (n_a, mean_a, M2_a) + the batch (K, B/K, E − B²/K)
            na = float(count0)
            nn = na + K
            fb = float(K) / nn
            ab = na * K / nn
            for px in range(w):
                for c in range(4):
                    b = sb[px, c]
                    d = b / K - lm[px, c]
                    lm[px, c] = F(lm[px, c] + d * fb)
                    lq[px, c] = F(lq[px, c] + (se[px, c] - b * b / K) + d * d * ab)
        mean[py] = lm
        m2[py] = lq
        aux[py] = ld


# -- the per-camera tables (core/streaming.py's view_tables and sampling_tables, compiled) ------------
@njit(cache=True, parallel=True)
def cell_pass(pv, conn, planes, k, z_floor, per_cell, ortho, od, dl, taus, cut, s, truncate, out_state, rc):
    """Per cell: its radius rc (k·max(z_max, (z_max − z_min)/2, z_floor), or k), outside the frustum
    by more than rc with every node (out_state 1), else hidden behind more optical depth than
    ``cut`` (2), else visible with A_c > 0 (0) or inactive (3); numpy's float64 operations in
    numpy's order, so the same decisions as view_tables'. pv: the nodes' view positions (numpy's
    product); conn: the node ids as the volume holds them (float32, exact below 2²⁴); dl: the
    interior depths (float32, widened as numpy widens them). The frustum distances
    (streaming.frustum_distances, no lens) are made per node here from ``planes``: the window's
    side planes x1, x0, y1, y0 (perspective: x = x1·depth, ...; orthographic: x = x1, ...) and
    the perspective ones' norms √(1 + x1²), ...)."""
    n = conn.shape[0]
    w = conn.shape[1]
    nl = taus.shape[0]
    x1, x0, y1, y0 = planes[0], planes[1], planes[2], planes[3]
    for c in prange(n):
        # one pass over the nodes: z range, the least distance outside each frustum plane, the centroid
        zmax = -np.inf
        zlo = np.inf
        m0 = m1 = m2 = m3 = m4 = np.inf
        cx = cy = cz = 0.0
        for i in range(w):
            q = int(conn[c, i])
            x = pv[q, 0]
            y = pv[q, 1]
            z = pv[q, 2]
            depth = -z
            zmax = max(zmax, depth)
            zlo = min(zlo, depth)
            if ortho:
                m0 = min(m0, x - x1)
                m1 = min(m1, x0 - x)
                m2 = min(m2, y - y1)
                m3 = min(m3, y0 - y)
            else:  # the numerators: dividing by the norm > 0 after the minimum is the same (monotone rounding)
                m0 = min(m0, x - x1 * depth)
                m1 = min(m1, x0 * depth - x)
                m2 = min(m2, y - y1 * depth)
                m3 = min(m3, y0 * depth - y)
            m4 = min(m4, -depth)
            if i == 0:
                cx = x
                cy = y
                cz = z
            else:
                cx += x
                cy += y
                cz += z
        if not ortho:
            m0 /= planes[4]
            m1 /= planes[5]
            m2 /= planes[6]
            m3 /= planes[7]
        r = k * max(max(zmax, 0.5 * (zmax - zlo)), z_floor) if per_cell else k
        rc[c] = r
        outside = m0 > r or m1 > r or m2 > r or m3 > r or m4 > r
        if outside:
            out_state[c] = 1
            continue
        if not od[c] > 0:
            out_state[c] = 3
            continue
        hidden = False
        if truncate:
            if ortho:
                e = max(zmax, 0.0) / s  # max(−min z, 0): −min z = max depth
            else:
                cx /= w
                cy /= w
                cz /= w
                rad2 = 0.0
                for i in range(w):
                    q = int(conn[c, i])
                    dx = pv[q, 0] - cx
                    dy = pv[q, 1] - cy
                    dz = pv[q, 2] - cz
                    rad2 = max(rad2, dx * dx + dy * dy + dz * dz)
                rad = math.sqrt(rad2)  # the largest root is the root of the largest (monotone rounding)
                e = max(math.sqrt(cx * cx + cy * cy + cz * cz) - rad, 0.0) / s
            r_loc = r / s
            for li in range(nl):
                if taus[li] * (min(float(dl[c, li]), e) - r_loc) > cut:
                    hidden = True
        out_state[c] = 2 if hidden else 0


@njit(cache=True, parallel=True)
def visible_rates(vis, rc, volume, od_mean, od, jac, is_hex, ulpi, s, slots, lam, part):
    """streaming.sampling_tables per visible cell, numpy's float64 operations: λ_c, the expected
    particles' terms and the slots' cell, radius and thinning bound columns."""
    for j in prange(vis.shape[0]):
        c = vis[j]
        q = rc[c] / s
        den = ulpi * (q * q)
        per_od = volume[c] / den
        part[j] = od_mean[c] * per_od
        if is_hex:
            thin = od[c] * jac[c]
            lam[j] = thin * (1.0 / den)
        else:
            thin = od[c]
            lam[j] = thin * per_od
        slots[j, 0] = np.float32(c)
        slots[j, 2] = np.float32(rc[c])
        slots[j, 3] = np.float32(thin)


@njit(cache=True)
def block_starts(lam, cum, target, block_cells):
    """cum = cumsum(λ) (sequential, numpy's order) and the first cell of each block: a new block
    where floor((cum − λ)/target) changes or every block_cells cells of a run."""
    n = lam.shape[0]
    first = np.empty(n, np.int64)
    nb = 0
    acc = 0.0
    prev = -1
    local = 0
    for i in range(n):
        if i == 0:
            acc = lam[0]
        else:
            acc = acc + lam[i]
        cum[i] = acc
        key = np.int64(math.floor((acc - lam[i]) / target))
        if i == 0 or key != prev:
            local = 0
        if local % block_cells == 0:
            first[nb] = i
            nb += 1
        local += 1
        prev = key
    return first[:nb]


@njit(cache=True, parallel=True)
def block_fractions(cum, lam, first, counts, block_lam, frac, guide):
    """streaming.block_fractions per block in parallel, with numpy's float64 operations: the
    cumulative fractions (float32, the last of a block exactly 1) and the guide tables (the first
    cell whose 2b + F reaches 2b + g/n·(1 − 10⁻¹²) − 10⁻¹², by a forward scan instead of a search)."""
    for b in prange(first.shape[0]):
        f = first[b]
        n = counts[b]
        base = cum[f] - lam[f]
        den = block_lam[b] if block_lam[b] > 0 else 1.0
        for i in range(f, f + n):
            v = 1.0 if i == f + n - 1 else (cum[i] - base) / den
            frac[i] = np.float32(min(v, 1.0))
        twob = 2.0 * b
        j = f
        for g in range(n):
            q = twob + g / n * (1.0 - 1e-12) - 1e-12
            while j < f + n and twob + float(frac[j]) < q:
                j += 1
            guide[f + g] = min(j - f, n - 1)
