/* Streaming PBVR: functions shared by the stream_* kernels (tables built by
 * addon/core/streaming.py, which explains them). Only this file, tile_lib.glsl (the repetition
 * tiles and the depth/id write) and the kernels' main() bodies hold GLSL; the interface (samplers, images, push constants) is declared by the host: Blender's
 * GPUShaderCreateInfo (addon/render/ensemble.py) or the moderngl harness (bench/gpu/harness.py).
 *
 * Interface used here:
 *   samplers t_nodes (x, y, z, s'), t_cells (4 node ids), t_slots (cell, cumulative fraction,
 *            radius, A_c), t_guide (first slot of each bin), t_blocks (first slot, slots, Λ_b, 0),
 *            t_tf (row 0: s', α, 1 − α; row 2: bounds of a(s) per bin; row 1:
 *            s', r, g, b), t_cellval (s' per cell, cell data only); all TEX_WIDTH-wide, float
 *   ProjParams  = (hx, hy, cx, cy)        the image plane's window (persp: at unit depth): half
 *                                         extent and centre (lens shift), core/camera.py
 *   ViewParams  = (W, H, ortho, celldata)  tile size in subpixels, flags
 *   StreamParams = (seed, first repetition, blocks (splat: runs of blocks), pass)
 *   TileParams  = (tiles per row, tiles, volume index, TF knots)
 * and, for splat(), the R32UI images img_depth, img_id and img_flags (2 x tiles: ties,
 * mismatches per tile); t_mask (1 = this tile takes part in the pass).
 * The host defines STREAM_CANDIDATES (make_candidate and the TF) and STREAM_SPLAT (splat) for the
 * kernels that use them, and PRECISE as `precise` where the backend has it (so that the depth of
 * a candidate made again in another kernel has the same bits). With STREAM_CLIP (clip planes and
 * boxes) make_candidate also rejects candidates outside the clip region by position:
 * sampler t_clip, texel 0 = (number of half-spaces, 0, 0, 0), texel i = (n, d) of half-space i,
 * kept where n·p + d >= 0, p in the volume's local frame relative to its centre.
 * With COLOR_FIELD (the colour pass of a volume whose opacity reads another field, core/opacity.py)
 * t_nodes' s' is the opacity field (the thinning is unchanged) and sampler t_colnodes holds the
 * colour field's s' per node: color_value() and cell_normal() read it.
 */
#define EMPTY_DEPTH 0x7F7FFFFFu
#define ID_MASK 0x0FFFFFFFu
#define MAX_OPACITY (1.0 - 1.0e-6)
#define FETCH(t, i) texelFetch(t, ivec2((i) % TEX_WIDTH, (i) / TEX_WIDTH), 0)
#ifndef PRECISE
#  define PRECISE
#endif

/* Counter-based random numbers: pcg3d (Jarzynski & Olano 2020), a bijection of uvec3, keyed by
 * (candidate id, repetition, seed and draw), so every candidate of every repetition has its own
 * stream and the same seed gives the same image. */
uvec3 pcg3d(uvec3 v)
{
  v = v * 1664525u + 1013904223u;
  v.x += v.y * v.z;
  v.y += v.z * v.x;
  v.z += v.x * v.y;
  v ^= v >> 16u;
  v.x += v.y * v.z;
  v.y += v.z * v.x;
  v.z += v.x * v.y;
  return v;
}

float unit24(uint h)
{
  return float(h >> 8u) * (1.0 / 16777216.0); /* [0, 1) on a 2^-24 grid, exact in float32 */
}

/* The mask of the bits below the next power of two of l ≥ 1: 2^⌈log2 l⌉ − 1. */
uint pow2_mask(uint l)
{
  uint w = l - 1u;
  w |= w >> 1u;
  w |= w >> 2u;
  w |= w >> 4u;
  w |= w >> 8u;
  w |= w >> 16u;
  return w;
}

/* Stratified repetitions (core/streaming.py explains them): STRATA = G repetitions
 * per group; I-PBR also stratifies the subpixels of a pixel (ipbr_lib.glsl). permute() is
 * Kensler's hashed permutation of [0, l) ("Correlated Multi-Jittered Sampling", Pixar 2013): a
 * bijection of [0, 2^⌈log2 l⌉) by invertible mixing of the masked bits, cycle-walked until it
 * lands below l, then rotated by p. */
uint permute(uint i, uint l, uint p)
{
  uint w = pow2_mask(l);
  do {
    i ^= p;
    i *= 0xe170893du;
    i ^= p >> 16u;
    i ^= (i & w) >> 4u;
    i ^= p >> 8u;
    i *= 0x0929eb3fu;
    i ^= p >> 23u;
    i ^= (i & w) >> 1u;
    i *= 1u | p >> 27u;
    i *= 0x6935fa69u;
    i ^= (i & w) >> 11u;
    i *= 0x74dcb303u;
    i ^= (i & w) >> 2u;
    i *= 0x9e501cc3u;
    i ^= (i & w) >> 2u;
    i *= 0xc860a3dfu;
    i &= w;
    i ^= i >> 5u;
  } while (i >= l);
  return (i + p) % l;
}

/* A uniform integer in [0, l) from the hash h: its low bits under the next power of two, drawn
 * again from a rehash of h until below l (rejection: exactly uniform if the hash bits are). */
uint uniform_below(uint l, uint h)
{
  uint w = pow2_mask(l);
  while ((h & w) >= l) {
    h = pcg3d(uvec3(h, l, 0x9E3779B9u)).x;
  }
  return h & w;
}

/* The 24-bit uniform of slot i of n (n ≤ 2²⁰) in one stratified set: stratum v = (π(i) + c) mod n,
 * π Kensler's permutation for the key, c a uniform rotation of the strata (so v is exactly uniform
 * on [0, n) whatever π is), then x = floor((v·2²⁴ + j)/n) with the slot's own 24 bits j, by long
 * division in two 12-bit digits (the numerator needs up to 44 bits). x is exactly uniform on the
 * 2^-24 grid: over (v, j) the numerator runs through [0, n·2²⁴) once, n of them for each x; the n
 * slots of one set fall in n distinct strata of width 1/n. */
uint strat24n(uint i, uint n, uint key, uint rot, uint j)
{
  uint v = (permute(i, n, key) + uniform_below(n, rot)) % n;
  uint a = (v << 12u) + (j >> 12u); /* < n·2¹² */
  uint q1 = a / n;
  uint b = ((a - q1 * n) << 12u) + (j & 0xFFFu); /* < n·2¹² */
  return (q1 << 12u) + b / n;
}

#ifdef STRATA
/* The 24-bit uniform of repetition i of its group in one (block, rank, dimension): strat24n over
 * the group's G = STRATA slots, with the repetition's own 24 bits j. */
uint strat24(uint i, uint key, uint rot, uint j)
{
  return strat24n(i, uint(STRATA), key, rot, j);
}
#endif

#ifdef STREAM_CANDIDATES
/* Piecewise-linear TF row (0 opacity, 1 colour) at the normalised scalar s, held at the ends. */
vec4 tf_lookup(int row, float s)
{
  int n = TileParams.w;
  vec4 k0 = texelFetch(t_tf, ivec2(0, row), 0);
  vec4 kn = texelFetch(t_tf, ivec2(n - 1, row), 0);
  if (!(s > k0.x)) {
    return k0;
  }
  if (!(s < kn.x)) {
    return kn;
  }
  int lo = 0, hi = n - 1; /* x[lo] <= s < x[hi] */
  while (hi - lo > 1) {
    int mid = (lo + hi) >> 1;
    if (texelFetch(t_tf, ivec2(mid, row), 0).x <= s) {
      lo = mid;
    }
    else {
      hi = mid;
    }
  }
  vec4 a = texelFetch(t_tf, ivec2(lo, row), 0);
  vec4 b = texelFetch(t_tf, ivec2(hi, row), 0);
  float w = b.x > a.x ? (s - a.x) / (b.x - a.x) : 1.0;
  return vec4(s, mix(a.yzw, b.yzw, w));
}

/* a(s) = −ln(1 − α(s)), α capped at 1 − ε: a series where α is small (1 − α would round), the
 * interpolated 1 − α where α is near 1 (α would round). */
float optical_depth(float s)
{
  vec4 k = tf_lookup(0, s);
  float a = min(k.y, MAX_OPACITY);
  if (a < 0.05) {
    return a * (1.0 + a * (0.5 + a * (1.0 / 3.0 + a * (0.25 + a * (0.2 + a * (1.0 / 6.0))))));
  }
  if (a < 0.5) {
    return -log(1.0 - a);
  }
  return -log(max(k.z, 1.0e-6));
}

#ifdef STREAM_CLIP
/* Inside every clip half-space. Rejecting by the candidate's own position thins the Poisson
 * process by position: the kept particles are exactly the clipped volume's (core/clipping.py). */
bool clip_keep(vec3 p)
{
  int n = int(texelFetch(t_clip, ivec2(0, 0), 0).x);
  for (int i = 1; i <= n; i++) {
    vec4 h = texelFetch(t_clip, ivec2(i, 0), 0);
    if (dot(h.xyz, p) + h.w < 0.0) {
      return false;
    }
  }
  return true;
}
#endif

#ifdef OPACITY_EXPR
/* A combined opacity over several fields' curves (core/opacity.py, StreamVolume.opacity_nodes):
 * the opacity fields' s' at the candidate (t_onodes, interpolated with the candidate's weights),
 * each curve's α from its TF row (OPACITY_LOOKUPS), combined by the expression compiled to GLSL
 * (OPACITY_EXPR: non-decreasing in every curve, so the cell's A_c bounds it), clipped to [0, 1],
 * capped at 1 − ε: a = −ln(1 − α). */
float combined_od(int cell, vec3 xi)
{
#ifdef CELL_HEX
  vec4 ca = FETCH(t_cells, 2 * cell);
  vec4 cb = FETCH(t_cells, 2 * cell + 1);
  float r = xi.x, s = xi.y, t = xi.z;
  float r1 = 1.0 - r, s1 = 1.0 - s, t1 = 1.0 - t;
  vec4 o = t1 * (s1 * (r1 * FETCH(t_onodes, int(ca.x)) + r * FETCH(t_onodes, int(ca.y))) +
                 s * (r * FETCH(t_onodes, int(ca.z)) + r1 * FETCH(t_onodes, int(ca.w)))) +
           t * (s1 * (r1 * FETCH(t_onodes, int(cb.x)) + r * FETCH(t_onodes, int(cb.y))) +
                s * (r * FETCH(t_onodes, int(cb.z)) + r1 * FETCH(t_onodes, int(cb.w))));
#else
  vec4 cn = FETCH(t_cells, cell);
  vec4 o0 = FETCH(t_onodes, int(cn.x));
  vec4 o = o0 + xi.x * (FETCH(t_onodes, int(cn.y)) - o0) + xi.y * (FETCH(t_onodes, int(cn.z)) - o0) +
           xi.z * (FETCH(t_onodes, int(cn.w)) - o0);
#endif
  float al[OPACITY_CURVES];
  OPACITY_LOOKUPS
  float a = min(clamp(OPACITY_EXPR, 0.0, 1.0), MAX_OPACITY);
  if (a < 0.05) {
    return a * (1.0 + a * (0.5 + a * (1.0 / 3.0 + a * (0.25 + a * (0.2 + a * (1.0 / 6.0))))));
  }
  return -log(1.0 - a);
}
#endif

struct Candidate {
  bool accepted;
  vec3 xi; /* parametric point (trilinear cells) */
  vec3 p;  /* object space, relative to the volume centre */
  float s; /* normalised scalar */
  float r; /* radius (view units) */
  int cell;
};

/* The thinning decision x < a(s), x = u·A_c: decided by the bin's bounds of a(s) (one read)
 * unless x falls between them, then by evaluating the TF. */
bool thin_accept(float x, float s)
{
  int b = min(int(clamp(s, 0.0, 1.0) * float(TF_BINS)), TF_BINS - 1);
  vec2 bound = texelFetch(t_tf, ivec2(b, 2), 0).xy;
  if (x < bound.x) {
    return true;
  }
  if (x >= bound.y) {
    return false;
  }
  return x < optical_depth(s);
}

/* The block of candidate j of the repetition in `tile`: the largest b with off[b] <= j, by a
 * binary search of that repetition's row of block offsets (off[0] = 0 <= j < off[blocks]). */
int block_of(int tile, int j)
{
  int nb = StreamParams.z;
  int base = tile * (nb + 1);
  int lo = 0, hi = nb; /* off[lo] <= j < off[hi] */
  while (hi - lo > 1) {
    int mid = (lo + hi) >> 1;
    if (int(FETCH(t_offsets, base + mid).x) <= j) {
      lo = mid;
    }
    else {
      hi = mid;
    }
  }
  return lo;
}

#ifdef CELL_HEX
/* The trilinear map of a cell (VTK hexahedron order, two texels of node ids) at ξ: position and
 * scalar q, and their derivatives along r, s, t. */
void hex_eval(int cell, vec3 xi, out vec4 q, out vec4 dr, out vec4 ds, out vec4 dt)
{
  vec4 ca = FETCH(t_cells, 2 * cell);
  vec4 cb = FETCH(t_cells, 2 * cell + 1);
  vec4 n0 = FETCH(t_nodes, int(ca.x)), n1 = FETCH(t_nodes, int(ca.y));
  vec4 n2 = FETCH(t_nodes, int(ca.z)), n3 = FETCH(t_nodes, int(ca.w));
  vec4 n4 = FETCH(t_nodes, int(cb.x)), n5 = FETCH(t_nodes, int(cb.y));
  vec4 n6 = FETCH(t_nodes, int(cb.z)), n7 = FETCH(t_nodes, int(cb.w));
  float r = xi.x, s = xi.y, t = xi.z;
  float r1 = 1.0 - r, s1 = 1.0 - s, t1 = 1.0 - t;
  PRECISE vec4 qq = t1 * (s1 * (r1 * n0 + r * n1) + s * (r * n2 + r1 * n3)) +
                    t * (s1 * (r1 * n4 + r * n5) + s * (r * n6 + r1 * n7));
  q = qq;
  dr = t1 * (s1 * (n1 - n0) + s * (n2 - n3)) + t * (s1 * (n5 - n4) + s * (n6 - n7));
  ds = t1 * (r1 * (n3 - n0) + r * (n2 - n1)) + t * (r1 * (n7 - n4) + r * (n6 - n5));
  dt = s1 * (r1 * (n4 - n0) + r * (n5 - n1)) + s * (r * (n6 - n2) + r1 * (n7 - n3));
}
#endif

/* Candidate `id` of repetition `rep`, the `rank`-th of block `block`: its cell (the first of the block whose
 * cumulative fraction exceeds u: from the guide table's bin floor(u·n), computed exactly in
 * integers, then forward), a uniform point in it (folded barycentric coordinates, Rocchini and
 * Cignoni 2000), its scalar and the thinning decision u·A_c < a(s). */
Candidate make_candidate(int block, int rank, uint id, uint rep)
{
  uint seed2 = uint(StreamParams.x) * 2u;
  uvec3 h0 = pcg3d(uvec3(id, rep, seed2));
  uvec3 h1 = pcg3d(uvec3(id, rep, seed2 + 1u));
  /* five 24-bit uniforms: the cell's, three of position, the thinning's */
  uint r0 = h0.x >> 8u, r1 = h0.y >> 8u, r2 = h0.z >> 8u, r3 = h1.x >> 8u, r4 = h1.y >> 8u;
#ifdef STRATA
  /* stratified over the repetitions of the group: per (block, rank within the block) and
   * dimension, a permutation key (ka, kb) and a rotation of the strata (sa, sb) of the group; the repetition's
   * own bits above are the jitter (rank < 2²⁴: bits 28-29 tell the four hashes apart) */
  uint gi = rep % uint(STRATA);
  uvec3 gk = pcg3d(uvec3(rep / uint(STRATA), uint(StreamParams.x), 0x5752A7E5u + uint(TileParams.z)));
  uvec3 ka = pcg3d(uvec3(uint(rank), uint(block), gk.x));
  uvec3 kb = pcg3d(uvec3(uint(rank) | 0x10000000u, uint(block), gk.x));
  uvec3 sa = pcg3d(uvec3(uint(rank) | 0x20000000u, uint(block), gk.x));
  uvec3 sb = pcg3d(uvec3(uint(rank) | 0x30000000u, uint(block), gk.x));
  r0 = strat24(gi, ka.x, sa.x, r0);
  r1 = strat24(gi, ka.y, sa.y, r1);
  r2 = strat24(gi, ka.z, sa.z, r2);
  r3 = strat24(gi, kb.x, sb.x, r3);
  r4 = strat24(gi, kb.y, sb.y, r4);
#endif
  vec4 blk = FETCH(t_blocks, block);
  int first = int(blk.x);
  uint ui = r0;
  float u = float(ui) * (1.0 / 16777216.0);
  int n = int(blk.y);
  uint bin, low; /* floor(u·n) exactly: the high word of (ui·2⁸)·n */
  umulExtended(ui << 8u, uint(n), bin, low);
  int i = first + int(FETCH(t_guide, first + int(bin)).x);
  int last = first + n - 1;
  vec4 slot = FETCH(t_slots, i);
  while (!(u < slot.y) && i < last) {
    i++;
    slot = FETCH(t_slots, i);
  }
  Candidate c;
  c.cell = int(slot.x);
  c.r = slot.z;
#ifdef CELL_HEX
  /* trilinear cell (hexahedra, and wedges and pyramids with repeated nodes): ξ uniform in the
   * unit cube, kept with probability |det J(ξ)| a(s) / (H_c A_c) (slot.w = A_c·H_c) */
  const float U24 = 1.0 / 16777216.0;
  vec3 xi = vec3(float(r1), float(r2), float(r3)) * U24;
  vec4 q, dr, ds, dt;
  hex_eval(c.cell, xi, q, dr, ds, dt);
  float h = abs(dot(dr.xyz, cross(ds.xyz, dt.xyz)));
  c.xi = xi;
  c.p = q.xyz;
  c.s = ViewParams.w > 0.5 ? FETCH(t_cellval, c.cell).x : q.w;
#ifdef OPACITY_EXPR
  c.accepted = h > 0.0 && float(r4) * U24 * slot.w / h < combined_od(c.cell, xi);
#else
  c.accepted = h > 0.0 && thin_accept(float(r4) * U24 * slot.w / h, c.s);
#endif
#else
  vec4 cn = FETCH(t_cells, c.cell);
  vec4 n0 = FETCH(t_nodes, int(cn.x));
  vec4 n1 = FETCH(t_nodes, int(cn.y));
  vec4 n2 = FETCH(t_nodes, int(cn.z));
  vec4 n3 = FETCH(t_nodes, int(cn.w));
  const float U24 = 1.0 / 16777216.0;
  float s = float(r1) * U24, t = float(r2) * U24, v = float(r3) * U24;
  if (s + t > 1.0) {
    s = 1.0 - s;
    t = 1.0 - t;
  }
  if (t + v > 1.0) {
    float tmp = v;
    v = 1.0 - s - t;
    t = 1.0 - tmp;
  }
  else if (s + t + v > 1.0) {
    float tmp = v;
    v = s + t + v - 1.0;
    s = 1.0 - t - tmp;
  }
  PRECISE vec4 q = n0 + s * (n1 - n0) + t * (n2 - n0) + v * (n3 - n0);
  c.xi = vec3(s, t, v);
  c.p = q.xyz;
  c.s = ViewParams.w > 0.5 ? FETCH(t_cellval, c.cell).x : q.w;
#ifdef OPACITY_EXPR
  c.accepted = float(r4) * U24 * slot.w < combined_od(c.cell, c.xi);
#else
  c.accepted = thin_accept(float(r4) * U24 * slot.w, c.s);
#endif
#endif
#ifdef STREAM_CLIP
  c.accepted = c.accepted && clip_keep(c.p);
#endif
  return c;
}

#ifdef COLOR_FIELD
/* The colour field's nodal values of a trilinear cell, nodes 0-3 and 4-7 (hex_eval's order). */
void hex_colors(int cell, out vec4 lo, out vec4 hi)
{
  vec4 ca = FETCH(t_cells, 2 * cell);
  vec4 cb = FETCH(t_cells, 2 * cell + 1);
  lo = vec4(FETCH(t_colnodes, int(ca.x)).x, FETCH(t_colnodes, int(ca.y)).x, FETCH(t_colnodes, int(ca.z)).x,
            FETCH(t_colnodes, int(ca.w)).x);
  hi = vec4(FETCH(t_colnodes, int(cb.x)).x, FETCH(t_colnodes, int(cb.y)).x, FETCH(t_colnodes, int(cb.z)).x,
            FETCH(t_colnodes, int(cb.w)).x);
}

/* The colour field at a candidate: its nodal values interpolated with the candidate's weights
 * (barycentric in a tetrahedron, trilinear in ξ otherwise), as s' is from t_nodes. */
float color_value(Candidate c)
{
#ifdef CELL_HEX
  vec4 a, b;
  hex_colors(c.cell, a, b);
  float r = c.xi.x, s = c.xi.y, t = c.xi.z;
  float r1 = 1.0 - r, s1 = 1.0 - s, t1 = 1.0 - t;
  return t1 * (s1 * (r1 * a.x + r * a.y) + s * (r * a.z + r1 * a.w)) +
         t * (s1 * (r1 * b.x + r * b.y) + s * (r * b.z + r1 * b.w));
#else
  vec4 cn = FETCH(t_cells, c.cell);
  float c0 = FETCH(t_colnodes, int(cn.x)).x;
  return c0 + c.xi.x * (FETCH(t_colnodes, int(cn.y)).x - c0) + c.xi.y * (FETCH(t_colnodes, int(cn.z)).x - c0) +
         c.xi.z * (FETCH(t_colnodes, int(cn.w)).x - c0);
#endif
}
#endif

/* View-space centre of a candidate: the same operations (PRECISE) wherever it is made. */
vec3 to_view(vec3 p)
{
  PRECISE vec4 c = ModelView * vec4(p, 1.0);
  return c.xyz;
}

/* Direction of the field's gradient at a particle (zero for cell data or a constant field): in a
 * tetrahedron ∇s ∝ Δs₁ (e₂ × e₃) + Δs₂ (e₃ × e₁) + Δs₃ (e₁ × e₂), up to the volume's sign. */
vec3 cell_normal(int cell, vec3 xi)
{
  if (ViewParams.w > 0.5) {
    return vec3(0.0);
  }
#ifdef CELL_HEX
  /* ∇s = J⁻ᵀ ∇_ξ s ∝ s_r (x_s × x_t) + s_s (x_t × x_r) + s_t (x_r × x_s) */
  vec4 q, dr, ds, dt;
  hex_eval(cell, xi, q, dr, ds, dt);
#ifdef COLOR_FIELD
  { /* the colour field's derivatives instead of the opacity field's (hex_eval's formulas) */
    vec4 a, b;
    hex_colors(cell, a, b);
    float r = xi.x, s = xi.y, t = xi.z;
    float r1 = 1.0 - r, s1 = 1.0 - s, t1 = 1.0 - t;
    dr.w = t1 * (s1 * (a.y - a.x) + s * (a.z - a.w)) + t * (s1 * (b.y - b.x) + s * (b.z - b.w));
    ds.w = t1 * (r1 * (a.w - a.x) + r * (a.z - a.y)) + t * (r1 * (b.w - b.x) + r * (b.z - b.y));
    dt.w = s1 * (r1 * (b.x - a.x) + r * (b.y - a.y)) + s * (r * (b.z - a.z) + r1 * (b.w - a.w));
  }
#endif
  vec3 g = dr.w * cross(ds.xyz, dt.xyz) + ds.w * cross(dt.xyz, dr.xyz) + dt.w * cross(dr.xyz, ds.xyz);
#else
  vec4 cn = FETCH(t_cells, cell);
  vec4 n0 = FETCH(t_nodes, int(cn.x));
  vec4 n1 = FETCH(t_nodes, int(cn.y));
  vec4 n2 = FETCH(t_nodes, int(cn.z));
  vec4 n3 = FETCH(t_nodes, int(cn.w));
  vec3 e1 = n1.xyz - n0.xyz, e2 = n2.xyz - n0.xyz, e3 = n3.xyz - n0.xyz;
#ifdef COLOR_FIELD /* Lambert normals from the colour field, as the stored sampler's */
  n0.w = FETCH(t_colnodes, int(cn.x)).x;
  n1.w = FETCH(t_colnodes, int(cn.y)).x;
  n2.w = FETCH(t_colnodes, int(cn.z)).x;
  n3.w = FETCH(t_colnodes, int(cn.w)).x;
#endif
  vec3 g = (n1.w - n0.w) * cross(e2, e3) + (n2.w - n0.w) * cross(e3, e1) + (n3.w - n0.w) * cross(e1, e2);
#endif
  float l = length(g);
  return l > 0.0 ? g / l : vec3(0.0);
}

#endif

#ifdef STREAM_SPLAT
/* Exact coverage (PBVR.md §2): every subpixel of the tile at `origin` whose centre ray passes
 * within r of the view-space centre c.
 *
 * Pass 0 keeps the nearest depth by an atomic minimum of the depth's bits (positive floats order
 * like their bits), and a candidate that lowered it writes its id. Those writes can race (a
 * farther candidate's write may land after a nearer one's), and equal depths are counted as ties
 * of the tile in img_flags (0, tile); the colour pass makes each stored id again and counts in
 * img_flags (1, tile) the subpixels whose id does not have the stored depth. Only the tiles with
 * a tie or a mismatch (2 of 192 repetitions at 1M cells, 256², in bench/results/gpu_harness_llvmpipe.md) then run pass 1: with their ids reset,
 * every candidate at the winning depth takes the atomic minimum of its id, so the winner is the
 * nearest candidate, ties to the smallest id, whatever the order the candidates arrive in.
 *
 * The candidate box is the tangent-plane box of the cone of rays within r (cone_box, shared with
 * particle_vert.glsl in coverage_lib.glsl), grown by 1e-3 subpixel against rounding; the
 * per-subpixel test (coverage_d2) decides. */
void splat(vec3 c, float r, uint id, int tile)
{
  float depth = -c.z;
  float hx = ProjParams.x, hy = ProjParams.y;
  vec2 cw = ProjParams.zw;
#ifdef STREAM_LENS
  /* depth of field (core/camera.py Lens): this repetition's lens point o in the eye's plane and the
   * window's move o/F, texel `tile` of t_lens = (o, o/F); the view depth is unchanged */
  vec4 lens = texelFetch(t_lens, ivec2(tile, 0), 0);
  c.xy -= lens.xy;
  cw -= lens.zw;
#endif
  vec4 win = vec4(hx, hy, cw);
  vec2 size = ViewParams.xy;
  bool ortho = ViewParams.z > 0.5;
  vec2 lo, hi;
  if (ortho) {
    if (!(depth > 0.0)) {
      return; /* behind the camera plane, where no ray goes */
    }
    lo = c.xy - vec2(r);
    hi = c.xy + vec2(r);
  }
  else {
    /* A centre up to r behind the eye plane can still be within r of a ray whose direction has
     * dot(c, d) > 0 (the per-subpixel test below); its cone box does not apply: whole tile. */
    if (!(depth > -r)) {
      return;
    }
    float sn;
    if (!cone_box(c, r, lo, hi, sn)) {
      lo = cw - vec2(hx, hy);
      hi = cw + vec2(hx, hy);
    }
  }
  vec2 p0 = ((lo - cw) / vec2(hx, hy) * 0.5 + 0.5) * size - 0.5 - 1e-3;
  vec2 p1 = ((hi - cw) / vec2(hx, hy) * 0.5 + 0.5) * size - 0.5 + 1e-3;
  p0 = clamp(ceil(p0), vec2(0.0), size);
  p1 = clamp(floor(p1), vec2(-1.0), size - 1.0);
  ivec2 i0 = ivec2(p0), i1 = ivec2(p1);
  /* the depth key: a centre at or behind the eye plane is within r of the eye, nearest of all */
  uint bits = floatBitsToUint(max(depth, 1e-30));
  float r2 = r * r;
  ivec2 origin = tile_origin(tile);
  for (int y = i0.y; y <= i1.y; y++) {
    for (int x = i0.x; x <= i1.x; x++) {
      vec2 ndc = (vec2(x, y) + 0.5) / size * 2.0 - 1.0;
      float d2 = coverage_d2(c, ndc, win, ortho);
      if (d2 < 0.0) {
        continue;
      }
      if (d2 > r2) {
        continue;
      }
      depth_id_write(origin + ivec2(x, y), bits, id, tile);
    }
  }
}
#endif
