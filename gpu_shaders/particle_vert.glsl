/* Opaque particle as a point sprite (PBVR.md §2).
 *
 * Inputs (create-info in addon/gpu_renderer.py):
 *   pos, color, normal           per particle, object space relative to the volume centre
 *   ModelView                    object -> view space (OpenGL: camera looks down -Z)
 *   ProjParams  = (hx, hy, near, far)   half extent of the image plane at unit depth (persp)
 *                                       or in world units (ortho)
 *   ViewParams  = (W, H, radius, ortho) framebuffer size in (sub)pixels, particle radius r
 *   LightParams = (lx, ly, lz, shading) light direction in object space; shading 0 none, 1 Lambert
 *
 * The sprite is a square around the exact set of (sub)pixels whose centre ray passes within r of
 * the particle centre, clipped to the viewport; the fragment shader keeps exactly those.
 *
 * Perspective: those rays are the directions d within the angle θ of the centre direction ĉ,
 * sin θ = r/|c|. On the image plane z = -1, the extreme x of that cone is where a plane through the
 * eye containing the y axis, n = (1, 0, x), is tangent to it: (a + x c_z)² = sin²θ (1 + x²), i.e.
 *   (c_z² − s) x² + 2 a c_z x + (a² − s) = 0,   s = sin²θ,   discriminant/4 = s (c_z² + a² − s),
 * and likewise in y with b: no cancellation for tiny θ. When c_z² ≤ s the cone reaches the
 * horizon (or the eye is inside the particle) and the whole viewport is a candidate.
 *
 * Because the sprite is placed at the centre of that clipped box (not at the particle's own
 * projection), particles whose centre projects off screen still cover the pixels they should
 * (OpenGL drops a point whose centre vertex is outside the view volume). Depth is the particle's.
 */
void main()
{
  vec4 c4 = ModelView * vec4(pos, 1.0);
  vec3 c = c4.xyz;
  float hx = ProjParams.x, hy = ProjParams.y, near = ProjParams.z, far = ProjParams.w;
  float W = ViewParams.x, H = ViewParams.y, r = ViewParams.z;
  bool ortho = ViewParams.w > 0.5;
  float depth = -c.z;
  vec2 lo, hi; /* candidate box in image-plane units: unit depth (persp) or world (ortho) */
  float z_ndc;
  bool visible = depth > 0.0;
  if (ortho) {
    lo = c.xy - vec2(r);
    hi = c.xy + vec2(r);
    z_ndc = (-2.0 * c.z - (far + near)) / (far - near);
  }
  else {
    float L2 = dot(c, c);
    float s = r * r / max(L2, 1e-37);
    vec3 ch = c * inversesqrt(max(L2, 1e-37));
    float den = ch.z * ch.z - s;
    if (den > 1e-7 && visible) {
      vec2 ab = ch.xy;
      vec2 disc = sqrt(max(s * (ch.z * ch.z + ab * ab - s), vec2(0.0)));
      vec2 m = -ab * ch.z;
      lo = (m - disc) / den;
      hi = (m + disc) / den;
    }
    else {
      lo = vec2(-hx, -hy);
      hi = vec2(hx, hy);
    }
    float A = -(far + near) / (far - near);
    float B = -2.0 * far * near / (far - near);
    z_ndc = (A * c.z + B) / max(depth, 1e-37);
  }
  /* to pixels, clipped to the viewport */
  vec2 size = vec2(W, H);
  vec2 p0 = clamp((lo / vec2(hx, hy) * 0.5 + 0.5) * size, vec2(0.0), size);
  vec2 p1 = clamp((hi / vec2(hx, hy) * 0.5 + 0.5) * size, vec2(0.0), size);
  vec2 ext = p1 - p0;
  if (!visible || ext.x < 0.0 || ext.y < 0.0 || p0.x >= size.x || p0.y >= size.y || p1.x <= 0.0 ||
      p1.y <= 0.0) {
    gl_Position = vec4(2.0, 2.0, 2.0, 1.0); /* outside: culled */
    gl_PointSize = 1.0;
  }
  else {
    vec2 mid = 0.5 * (p0 + p1);
    gl_Position = vec4(mid / size * 2.0 - 1.0, z_ndc, 1.0);
    /* a point of size S covers the pixel centres within S/2 of its centre; every candidate centre
     * is within ext/2 of it, so an integer S > ext covers them all with the fewest fragments */
    gl_PointSize = clamp(floor(max(ext.x, ext.y)) + 1.0, 1.0, MAX_POINT_SIZE);
  }
  v_center = c;
  float shade = 1.0;
  if (LightParams.w > 0.5 && dot(normal, normal) > 0.0) {
    shade = AMBIENT + (1.0 - AMBIENT) * abs(dot(normalize(normal), LightParams.xyz));
  }
  v_color = color * shade;
}
