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

#ifdef PANORAMA
/* Panoramic cameras (core/camera.py Camera.pano_directions), view space with −Z forward. A panorama
 * has no window: its parameters take ProjShift's place (push constants stay within 128 bytes),
 * PanoParams = (kind, fov, 4·lens/sensor, aspect) for kind 1 (equidistant fisheye) and 2
 * (equisolid), (0, longitude min, longitude max, 0) for kind 0 (equirectangular), whose latitude
 * range is ProjParams.xy (gpu_renderer.projection_params). uv: the image position in [0, 1]², v
 * from the top. Returns false where the pixel sees nothing (outside a fisheye). */
#define PanoParams ProjShift
bool pano_dir(vec2 uv, out vec3 d)
{
  int kind = int(PanoParams.x + 0.5);
  d = vec3(0.0, 0.0, -1.0);
  if (kind == 0) {
    float lon = mix(PanoParams.y, PanoParams.z, uv.x);
    float lat = ProjParams.y - uv.y * (ProjParams.y - ProjParams.x);
    d = vec3(cos(lat) * sin(lon), sin(lat), -cos(lat) * cos(lon));
    return true;
  }
  vec2 xy = vec2(2.0 * uv.x - 1.0, (1.0 - 2.0 * uv.y) * PanoParams.w);
  float r = length(xy);
  vec2 e = r > 0.0 ? xy / r : vec2(1.0, 0.0);
  if (kind == 1) {
    float theta = r * PanoParams.y * 0.5;
    if (r > 1.0 || theta > 3.14159265) {
      return false;
    }
    d = vec3(sin(theta) * e, -cos(theta));
    return true;
  }
  /* equisolid: sin(θ/2) = q, no inverse trigonometry (its float32 error would move the rays) */
  float q = r / PanoParams.z;
  if (q > 1.0) {
    return false;
  }
  float cq = sqrt(max(1.0 - q * q, 0.0));
  float ct = 1.0 - 2.0 * q * q;
  if (ct < cos(PanoParams.y * 0.5)) {
    return false;
  }
  d = vec3(2.0 * q * cq * e, -ct);
  return true;
}

/* A fisheye's image radius (x units: the width spans [−1, 1]) of the angle θ from the axis. */
float pano_radius(float theta)
{
  return int(PanoParams.x + 0.5) == 1 ? theta / (0.5 * PanoParams.y) : PanoParams.z * sin(0.5 * theta);
}

/* The box [lo, hi] in image units (uv, v from the top) holding every direction within the angle
 * alpha of the unit direction ch: the spherical cap's latitude and longitude ranges
 * (equirectangular; the whole width across the seam or a pole), or the fisheye's sector
 * (|P − Pc| ≤ max(R2 − Rc, Rc − R1) + Rc·Δψ, the image radius R monotone in θ). */
void pano_box(vec3 ch, float alpha, out vec2 lo, out vec2 hi)
{
  int kind = int(PanoParams.x + 0.5);
  if (alpha >= 1.5707) {
    lo = vec2(0.0);
    hi = vec2(1.0);
    return;
  }
  if (kind == 0) {
    float lat = asin(clamp(ch.y, -1.0, 1.0));
    float span = PanoParams.z - PanoParams.y;
    float lon = atan(ch.x, -ch.z);
    lon = PanoParams.y + mod(lon - PanoParams.y, 6.28318531);
    float la0 = lat - alpha, la1 = lat + alpha;
    float v0 = (ProjParams.y - la1) / (ProjParams.y - ProjParams.x);
    float v1 = (ProjParams.y - la0) / (ProjParams.y - ProjParams.x);
    lo = vec2(0.0, v0);
    hi = vec2(1.0, v1);
    if (la1 < 1.5707 && la0 > -1.5707) {
      float dl = asin(min(sin(alpha) / cos(lat), 1.0)) + 1e-4;
      if (lon - dl > PanoParams.y && lon + dl < PanoParams.y + 6.28318531) {
        lo.x = (lon - dl - PanoParams.y) / span;
        hi.x = (lon + dl - PanoParams.y) / span;
      }
    }
    return;
  }
  float theta = acos(clamp(-ch.z, -1.0, 1.0));
  float R2 = pano_radius(min(theta + alpha, 3.14159265));
  vec2 pc, h;
  if (theta <= alpha) {
    pc = vec2(0.0);
    h = vec2(R2);
  }
  else {
    float Rc = pano_radius(theta), R1 = pano_radius(theta - alpha);
    float dpsi = sin(alpha) >= sin(theta) ? 3.14159265 : asin(sin(alpha) / sin(theta));
    pc = Rc * normalize(ch.xy);
    h = vec2(max(R2 - Rc, Rc - R1) + Rc * dpsi + 1e-4);
  }
  /* x units to uv: u = (x + 1)/2, v = (1 − y/aspect)/2 */
  lo = vec2((pc.x - h.x + 1.0) * 0.5, (1.0 - (pc.y + h.y) / PanoParams.w) * 0.5);
  hi = vec2((pc.x + h.x + 1.0) * 0.5, (1.0 - (pc.y - h.y) / PanoParams.w) * 0.5);
}
#endif
