/* The exact coverage rule of PBVR.md §2, shared by the point-sprite path (particle_vert/frag.glsl)
 * and the streaming kernels (stream_lib.glsl): a (sub)pixel is covered by a particle of radius r
 * exactly when its centre ray passes within r of the particle's view-space centre c, in front of
 * the eye (the centre projects onto the ray at t > 0).
 *
 * Perspective candidate box: the rays within r are the directions within the angle θ of ĉ,
 * sin θ = r/|c|. On the image plane z = -1, the extreme x of that cone is where a plane through the
 * eye containing the y axis, n = (1, 0, x), is tangent to it: (a + x c_z)² = sin²θ (1 + x²), i.e.
 *   (c_z² − s) x² + 2 a c_z x + (a² − s) = 0,   s = sin²θ,   discriminant/4 = s (c_z² + a² − s),
 * and likewise in y with b: no cancellation for tiny θ. When c_z² ≤ s the cone reaches the eye
 * plane (or the eye is inside the particle): there is no such box.
 */

/* Squared distance from c to the ray of the (sub)pixel at ndc ∈ [-1, 1]², or -1 when the ray does
 * not pass c in front. win = (hx, hy, cx, cy): the image plane's window (at unit depth, or in world
 * units for ortho) is [cx − hx, cx + hx] × [cy − hy, cy + hy] (core/camera.py: cx, cy the lens
 * shift), so the ray goes through ndc·(hx, hy) + (cx, cy). A cross product, not |c|² − (c·d)², which
 * would lose the disc edge to float32 cancellation at large depth. */
float coverage_d2(vec3 c, vec2 ndc, vec4 win, bool ortho)
{
  vec2 q = ndc * win.xy + win.zw;
  if (ortho) {
    vec2 e = c.xy - q;
    return dot(e, e);
  }
  vec3 d = normalize(vec3(q, -1.0));
  if (dot(c, d) <= 0.0) {
    return -1.0;
  }
  vec3 x = cross(c, d);
  return dot(x, x);
}

/* Perspective: the tangent-plane box [lo, hi] (image-plane units at unit depth) of the cone of
 * rays within r of c; false when the cone reaches the eye plane (den = c_z² − s ≤ 1e-7, s = r²/|c|²
 * returned in sn) or the centre is not in front. */
bool cone_box(vec3 c, float r, out vec2 lo, out vec2 hi, out float sn)
{
  float L2 = dot(c, c);
  sn = r * r / max(L2, 1e-37);
  vec3 ch = c * inversesqrt(max(L2, 1e-37));
  float den = ch.z * ch.z - sn;
  lo = vec2(0.0);
  hi = vec2(0.0);
  if (!(den > 1e-7 && -c.z > 0.0)) {
    return false;
  }
  vec2 ab = ch.xy;
  vec2 disc = sqrt(max(sn * (ch.z * ch.z + ab * ab - sn), vec2(0.0)));
  vec2 m = -ab * ch.z;
  lo = (m - disc) / den;
  hi = (m + disc) / den;
  return true;
}
