/* Image-space PBVR (I-PBR): the event of one subpixel-centre ray in one tetrahedron
 * (addon/core/ipbr.py explains the method and the tables). Included after coverage_lib.glsl and
 * stream_lib.glsl (with STREAM_CANDIDATES: pcg3d, unit24, tf_lookup, cell_normal) and tile_lib.glsl (tile_active).
 *
 * Interface (besides stream_lib's tables):
 *   samplers t_ipbr_tf (texel 0 = (knots, 1/u, hx, hy), texel 1 + i = (s'_i, α_i, 1 − α_i, 0), then
 *            (cx, cy, 0, 0): the window's centre),
 *            t_ipbr_rec (per I-PBR cell two texels: (cell, first pair >> 16, first pair & 0xFFFF,
 *            A_c·(longest edge)/u), (x0, y0, box width, A_c) in pixels), t_ipbr_groups (first record of each
 *            group of IPBR_GROUP pairs; the last entry = the number of records)
 *   RayMatrix   = inverse(ModelView) · diag(hx, hy, 1, 1): the subpixel ray in the volume's local
 *                 frame, origin RayMatrix·(0, 0, 0, 1) and direction RayMatrix·(ndc, −1, 0)
 *                 (orthographic: origin RayMatrix·(ndc, 0, 1), direction RayMatrix·(0, 0, −1, 0));
 *                 t is the view depth, as for the reference and the particles
 *   ViewParams, StreamParams (seed, first repetition, groups per tile, pass), TileParams as for
 *   the streaming kernels; IPBR_LS (subpixels per pixel side) is defined by the host.
 */
#define IPBR_FLAG 0x08000000u
#define IPBR_CELL_MASK 0x00FFFFFFu
#define IPBR_NONE 3.0e38

struct IpbrEvent {
  bool hit;
  float t;  /* view depth of the event */
  float s;  /* normalised scalar there */
  float t0, t1, s0, s1; /* the segment */
};

/* g(q) = 1 − (1 + q) ln(1 + q)/q (reference.py's _g): its series Σ (−1)^n qⁿ/(n(n+1)) where the
 * direct form would cancel in float32 (|q| < 0.1: truncation below 1e-10). */
float ipbr_g(float q)
{
  if (abs(q) < 0.1) {
    return q * (-1.0 / 2.0 + q * (1.0 / 6.0 + q * (-1.0 / 12.0 + q * (1.0 / 20.0 +
           q * (-1.0 / 30.0 + q * (1.0 / 42.0 + q * (-1.0 / 56.0 + q * (1.0 / 72.0))))))));
  }
  return 1.0 - (1.0 + q) * log(1.0 + q) / q;
}

/* a = −ln(1 − α) from α and β = 1 − α (each kept accurate where the other would round). */
float ipbr_a(float alpha, float beta)
{
  if (alpha < 0.05) {
    float a = alpha;
    return a * (1.0 + a * (0.5 + a * (1.0 / 3.0 + a * (0.25 + a * (0.2 + a * (1.0 / 6.0))))));
  }
  return -log(max(beta, 1.0e-30));
}

vec4 ipbr_knot(int i)
{
  return texelFetch(t_ipbr_tf, ivec2(i + 1, 0), 0);
}

/* (α, β) at s on the knot interval that ends at knot i (i = 0: below the first knot, i = n: above
 * the last; α held there). */
vec2 ipbr_alpha(int i, float s)
{
  int n = int(texelFetch(t_ipbr_tf, ivec2(0, 0), 0).x);
  if (i <= 0) {
    return ipbr_knot(0).yz;
  }
  if (i >= n) {
    return ipbr_knot(n - 1).yz;
  }
  vec4 a = ipbr_knot(i - 1), b = ipbr_knot(i);
  float w = b.x > a.x ? clamp((s - a.x) / (b.x - a.x), 0.0, 1.0) : 1.0;
  return vec2(mix(a.y, b.y, w), mix(a.z, b.z, w));
}

/* The first of the n TF knots above s (n: none), by bisection. */
int ipbr_knot_above(float s, int n)
{
  int lo = 0, hi = n;
  while (lo < hi) {
    int mid = (lo + hi) >> 1;
    if (ipbr_knot(mid).x > s) {
      hi = mid;
    }
    else {
      lo = mid + 1;
    }
  }
  return lo;
}

/* Optical depth of the segment from s_lo to s_hi (s linear along it, L = its length in unit
 * lengths), walked upwards in s piece by piece between TF knots; with target >= 0, the fraction
 * f_hit (from the s_lo end) where the optical depth from the s_lo end reaches target. */
float ipbr_walk(float slo, float shi, float L, float target, out float f_hit)
{
  int n = int(texelFetch(t_ipbr_tf, ivec2(0, 0), 0).x);
  PRECISE float span = shi - slo;
  int i = ipbr_knot_above(slo, n);
  PRECISE float sa = slo;
  PRECISE float total = 0.0;
  f_hit = -1.0;
  for (int guard = 0; guard <= n; guard++) {
    float kx = i < n ? ipbr_knot(i).x : 3.0e38;
    PRECISE float sb = min(kx, shi);
    if (sb > sa) {
      vec2 ea = ipbr_alpha(i, sa), eb = ipbr_alpha(i, sb);
      PRECISE float lu = L * ((sb - sa) / span);
      PRECISE float la = ipbr_a(ea.x, ea.y);
      PRECISE float qb = (eb.y - ea.y) / ea.y;
      PRECISE float tp = lu * (la + ipbr_g(qb));
      if (target >= 0.0 && total + tp > target) {
        PRECISE float want = target - total;
        PRECISE float x = clamp(want / tp, 0.0, 1.0);
        if (qb != 0.0) { /* safeguarded Newton on lu·x·(la + g(qb·x)) = want, slope lu·a(x) */
          PRECISE float xl = 0.0;
          PRECISE float xh = 1.0;
          for (int it = 0; it < 40; it++) {
            PRECISE float F = lu * x * (la + ipbr_g(qb * x)) - want;
            if (F > 0.0) {
              xh = x;
            }
            else {
              xl = x;
            }
            PRECISE float beta = ea.y * (1.0 + qb * x);
            PRECISE float slope = lu * ipbr_a(1.0 - beta, beta);
            PRECISE float xn = slope > 0.0 ? x - F / slope : 0.5 * (xl + xh);
            if (!(xn > xl && xn < xh)) {
              xn = 0.5 * (xl + xh);
            }
            if (abs(xn - x) <= 1.0e-7 || xh - xl <= 1.0e-7) {
              x = xn;
              break;
            }
            x = xn;
          }
        }
        f_hit = clamp((sa + x * (sb - sa) - slo) / span, 0.0, 1.0);
        return total + tp;
      }
      total += tp;
    }
    if (!(kx < shi)) {
      break;
    }
    sa = max(sa, kx);
    i++;
  }
  return total;
}

/* One face plane of a cell, from its three nodes sorted by node id (ids are exact floats): the same
 * plane, bit for bit, in the cell on its other side (with the opposite sign). h0 + t·h1 is the
 * plane's value along the ray, hv its value at the opposite node pk (the sign of the inside). */
struct IpbrFace {
  float h0, h1, hv;
};

IpbrFace ipbr_face(vec4 pk, vec4 p1, vec4 p2, vec4 p3, float i1, float i2, float i3, vec3 o, vec3 d)
{
  vec3 a = p1.xyz, b = p2.xyz, c = p3.xyz;
  if (i1 > i2) { vec3 v = a; a = b; b = v; float f = i1; i1 = i2; i2 = f; }
  if (i2 > i3) { vec3 v = b; b = c; c = v; float f = i2; i2 = i3; i3 = f; }
  if (i1 > i2) { vec3 v = a; a = b; b = v; }
  PRECISE vec3 nrm = cross(b - a, c - a);
  IpbrFace f;
  PRECISE float h0 = dot(nrm, o - a);
  PRECISE float h1 = dot(nrm, d);
  PRECISE float hv = dot(nrm, pk.xyz - a);
  f.h0 = h0;
  f.h1 = h1;
  f.hv = hv;
  return f;
}

/* Narrows [t0, t1] to the face's inside; false when the ray misses it (parallel and outside; in the
 * plane itself: inside for the cell on the canonical normal's positive side only). */
bool ipbr_clip(IpbrFace f, inout float t0, inout float t1)
{
  float sg = f.hv > 0.0 ? 1.0 : -1.0;
  if (sg * f.h1 > 0.0) {
    t0 = max(t0, -f.h0 / f.h1);
  }
  else if (sg * f.h1 < 0.0) {
    t1 = min(t1, -f.h0 / f.h1);
  }
  else if (sg * f.h0 < 0.0 || (f.h0 == 0.0 && sg < 0.0)) {
    return false;
  }
  return true;
}

/* The 24-bit uniform of the event of subpixel `sub` in `cell` at repetition `rep`, j its own
 * 24 random bits (core/ipbr.py, "Stratified events"): stratified over the pair's slots, with
 * IPBR_SUBPIXEL_STRATA the pixel's S = Ls² subpixels (Laine and Karras's stratification of a
 * fragment's coverage), with STRATA times the G repetitions of the group; a Kensler permutation
 * and a rotation keyed by (cell, pixel or subpixel, repetition or group, seed, volume) put the
 * slots in distinct strata of width 1/(S·G). Each slot's uniform is exactly uniform (strat24n) and
 * the keys of different cells are independent, so every ray of every repetition has the events
 * of the independent draw. */
uint ipbr_uniform24(int cell, ivec2 sub, uint rep, uint j)
{
#if defined(IPBR_SUBPIXEL_STRATA) || defined(STRATA)
#ifdef IPBR_SUBPIXEL_STRATA
  ivec2 px = sub / IPBR_LS;
  ivec2 ab = sub - px * IPBR_LS;
  uint slot = uint(ab.y * IPBR_LS + ab.x);
  uint n = uint(IPBR_LS * IPBR_LS);
  uint where = uint(px.y) * (uint(ViewParams.x) / uint(IPBR_LS)) + uint(px.x);
#else
  uint slot = 0u;
  uint n = 1u;
  uint where = uint(sub.y) * uint(ViewParams.x) + uint(sub.x);
#endif
  uint grp = rep;
#ifdef STRATA
  slot += (rep % uint(STRATA)) * n;
  n *= uint(STRATA);
  grp = rep / uint(STRATA);
#endif
  uvec3 k = pcg3d(uvec3(uint(cell), where, grp));
  k = pcg3d(k ^ uvec3(uint(StreamParams.x), 0x4C4B5354u, uint(TileParams.z)));
  return strat24n(slot, n, k.x, k.y, j);
#else
  return j;
#endif
}

/* The segment of the ray of subpixel `sub` through `cell` (t >= 0, inside the clip region) and its
 * event of repetition `rep`: E ~ Exp(1) from the hash, an event where the optical depth from t0
 * reaches E when E < τ. Two shortcuts, each taken only where the event is surely none (so the
 * colour pass, which passes +inf for both, makes the same events): E >= bound (A_c times the
 * cell's longest edge over u, before any node is read) and E >= amax·L (A_c times the segment). */
IpbrEvent ipbr_event(int cell, ivec2 sub, uint rep, float bound, float amax)
{
  IpbrEvent ev;
  ev.hit = false;
  ev.t = IPBR_NONE;
  ev.s = 0.0;
  ev.t0 = ev.t1 = ev.s0 = ev.s1 = 0.0;
  vec2 size = ViewParams.xy;
  uvec3 hsh = pcg3d(uvec3(uint(cell), uint(sub.y) * uint(size.x) + uint(sub.x), rep));
  hsh = pcg3d(hsh ^ uvec3(uint(StreamParams.x), 0x49504252u, uint(TileParams.z)));
  PRECISE float E = -log(1.0 - float(ipbr_uniform24(cell, sub, rep, hsh.x >> 8u)) * (1.0 / 16777216.0));
  if (E >= bound) {
    return ev;
  }
  PRECISE vec2 ndc = (vec2(sub) + 0.5) / size * 2.0 - 1.0;
  PRECISE vec3 o, d;
  if (ViewParams.z > 0.5) {
    o = (RayMatrix * vec4(ndc, 0.0, 1.0)).xyz;
    d = (RayMatrix * vec4(0.0, 0.0, -1.0, 0.0)).xyz;
  }
  else {
    o = RayMatrix[3].xyz;
    d = (RayMatrix * vec4(ndc, -1.0, 0.0)).xyz;
  }
  vec4 cn = FETCH(t_cells, cell);
  vec4 n0 = FETCH(t_nodes, int(cn.x));
  vec4 n1 = FETCH(t_nodes, int(cn.y));
  vec4 n2 = FETCH(t_nodes, int(cn.z));
  vec4 n3 = FETCH(t_nodes, int(cn.w));
  IpbrFace f0 = ipbr_face(n0, n1, n2, n3, cn.y, cn.z, cn.w, o, d);
  IpbrFace f1 = ipbr_face(n1, n2, n3, n0, cn.z, cn.w, cn.x, o, d);
  IpbrFace f2 = ipbr_face(n2, n3, n0, n1, cn.w, cn.x, cn.y, o, d);
  IpbrFace f3 = ipbr_face(n3, n0, n1, n2, cn.x, cn.y, cn.z, o, d);
  PRECISE float t0 = 0.0;
  PRECISE float t1 = 3.0e38;
  if (!ipbr_clip(f0, t0, t1) || !ipbr_clip(f1, t0, t1) || !ipbr_clip(f2, t0, t1) || !ipbr_clip(f3, t0, t1)) {
    return ev;
  }
#ifdef STREAM_CLIP
  int ncl = int(texelFetch(t_clip, ivec2(0, 0), 0).x);
  for (int i = 1; i <= ncl; i++) {
    vec4 hc = texelFetch(t_clip, ivec2(i, 0), 0);
    PRECISE float c0 = dot(hc.xyz, o) + hc.w;
    PRECISE float c1 = dot(hc.xyz, d);
    if (c1 > 0.0) {
      t0 = max(t0, -c0 / c1);
    }
    else if (c1 < 0.0) {
      t1 = min(t1, -c0 / c1);
    }
    else if (c0 < 0.0) {
      return ev;
    }
  }
#endif
  if (!(t1 > t0)) {
    return ev;
  }
  PRECISE float s0, s1;
  if (ViewParams.w > 0.5) {
    s0 = s1 = FETCH(t_cellval, cell).x;
  }
  else {
    /* barycentric coordinates: each face's plane value over its value at the opposite node */
    s0 = n0.w * ((f0.h0 + t0 * f0.h1) / f0.hv) + n1.w * ((f1.h0 + t0 * f1.h1) / f1.hv) +
         n2.w * ((f2.h0 + t0 * f2.h1) / f2.hv) + n3.w * ((f3.h0 + t0 * f3.h1) / f3.hv);
    s1 = n0.w * ((f0.h0 + t1 * f0.h1) / f0.hv) + n1.w * ((f1.h0 + t1 * f1.h1) / f1.hv) +
         n2.w * ((f2.h0 + t1 * f2.h1) / f2.hv) + n3.w * ((f3.h0 + t1 * f3.h1) / f3.hv);
    float smin = min(min(n0.w, n1.w), min(n2.w, n3.w));
    float smax = max(max(n0.w, n1.w), max(n2.w, n3.w));
    s0 = clamp(s0, smin, smax);
    s1 = clamp(s1, smin, smax);
  }
  ev.t0 = t0;
  ev.t1 = t1;
  ev.s0 = s0;
  ev.s1 = s1;
  float inv_u = texelFetch(t_ipbr_tf, ivec2(0, 0), 0).y;
  PRECISE float L = length(d) * (t1 - t0) * inv_u;
  if (E >= amax * L) {
    return ev;
  }
  PRECISE float f;
  PRECISE float tau;
  bool asc = s1 >= s0;
  float slo = min(s0, s1), shi = max(s0, s1);
  if (shi > slo) {
    float fh;
    if (asc) { /* one walk: it stops where the optical depth reaches E, if it does */
      tau = ipbr_walk(slo, shi, L, E, fh);
      if (!(fh >= 0.0)) {
        return ev;
      }
      f = fh;
    }
    else { /* from the s_hi end: the total first, then where the depth from s_lo reaches τ − E */
      tau = ipbr_walk(slo, shi, L, -1.0, fh);
      if (!(E < tau)) {
        return ev;
      }
      ipbr_walk(slo, shi, L, tau - E, fh);
      f = 1.0 - fh;
    }
  }
  else {
    vec2 ab = ipbr_alpha(0, slo);
    int n = int(texelFetch(t_ipbr_tf, ivec2(0, 0), 0).x);
    int lo = ipbr_knot_above(slo, n); /* the knot interval of slo */
    ab = ipbr_alpha(lo, slo);
    tau = L * ipbr_a(ab.x, ab.y);
    if (!(E < tau)) {
      return ev;
    }
    f = E / tau;
  }
  f = clamp(f, 0.0, 1.0);
  ev.hit = true;
  ev.t = t0 + f * (t1 - t0);
  ev.s = mix(s0, s1, f);
  return ev;
}
