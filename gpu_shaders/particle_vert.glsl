/* Opaque particle as a point sprite (PBVR.md §2).
 *
 * Inputs (create-info in addon/render/gpu_renderer.py):
 *   pos, color, normal           per particle, object space relative to the volume centre
 *   corner                       (PARTICLE_QUAD only) quad corner in {0,1}²
 *   ModelView                    object -> view space (OpenGL: camera looks down -Z)
 *   ProjParams  = (hx, hy, near, far)   half extent of the image plane at unit depth (persp)
 *                                       or in world units (ortho)
 *   ProjShift   = (cx, cy, 0, 0)        the image plane window's centre (lens shift, core/camera.py)
 *   ViewParams  = (W, H, radius, ortho) framebuffer size in (sub)pixels, particle radius r
 *   LightParams = (lx, ly, lz, shading) light direction in object space; shading 0 none, 1 Lambert
 *
 * The sprite is a square around the exact set of (sub)pixels whose centre ray passes within r of
 * the particle centre, clipped to the viewport; the fragment shader keeps exactly those.
 *
 * Perspective: the tangent-plane box of the cone of those rays (cone_box, coverage_lib.glsl);
 * when the cone reaches the horizon (or the eye is inside the particle) the whole viewport is a
 * candidate.
 *
 * Because the sprite is placed at the centre of that clipped box (not at the particle's own
 * projection), particles whose centre projects off screen still cover the pixels they should
 * (OpenGL drops a point whose centre vertex is outside the view volume). Depth is the particle's.
 *
 * Near the eye (PBVR.md §2 counts a ray as hit when the particle's centre projects onto it at
 * t > 0 within r, whatever the centre's view depth): a particle whose centre lies behind the eye
 * plane but whose cone still reaches forward rays (c_z² ≤ s, the whole-viewport case, for cones
 * wide enough to reach the view) is kept, and a centre nearer than the near plane is drawn at the
 * near plane (its depth-test value is clamped to −1 instead of being clipped away).
 *
 * With PARTICLE_QUAD defined (input `corner` in {0,1}²) the same box is drawn as two triangles:
 * for the few particles near the eye whose box is wider than MAX_POINT_SIZE (a driver limit; the
 * renderer selects them on the CPU). They are also drawn as points, which is harmless: the same
 * opaque fragment twice.
 *
 * With FEATURES (the denoiser's passes): v_albedo is the unshaded TF colour and
 * v_fnormal the gradient direction turned to face the eye, in Cycles' camera space (x right, y up,
 * z into the view: OpenGL view space with z negated); the view direction where the gradient is 0.
 */
void main()
{
  vec4 c4 = ModelView * vec4(pos, 1.0);
  vec3 c = c4.xyz;
  float hx = ProjParams.x, hy = ProjParams.y, near = ProjParams.z, far = ProjParams.w;
  vec2 cw = ProjShift.xy;
  float W = ViewParams.x, H = ViewParams.y, r = ViewParams.z;
  bool ortho = ViewParams.w > 0.5;
  float depth = -c.z;
#ifdef PANORAMA
  /* every ray from the eye: the directions within asin(r/|c|) of the centre's (pano_box); depth
   * the distance |c|, between near and far distances */
  float L = length(c);
  bool visible = L > 0.0;
  vec2 size = vec2(W, H);
  vec2 ulo, uhi;
  pano_box(c / max(L, 1e-37), r >= L ? 1.5708 : asin(r / L), ulo, uhi);
  /* uv (v from the top) to framebuffer pixels (y from the bottom), one pixel to spare */
  vec2 p0 = clamp(vec2(ulo.x, 1.0 - uhi.y) * size - 1.0, vec2(0.0), size);
  vec2 p1 = clamp(vec2(uhi.x, 1.0 - ulo.y) * size + 1.0, vec2(0.0), size);
  float z_ndc = clamp(2.0 * (L - near) / (far - near) - 1.0, -1.0, 1.0);
#else
  vec2 lo, hi; /* candidate box in image-plane units: unit depth (persp) or world (ortho) */
  float z_ndc;
  bool visible = depth > 0.0;
  if (ortho) {
    lo = c.xy - vec2(r);
    hi = c.xy + vec2(r);
    z_ndc = max((-2.0 * c.z - (far + near)) / (far - near), -1.0);
  }
  else {
    float sn;
    if (!cone_box(c, r, lo, hi, sn)) {
      lo = cw - vec2(hx, hy);
      hi = cw + vec2(hx, hy);
      if (c.z * c.z / max(dot(c, c), 1e-37) - sn <= 1e-7) {
        /* the cone reaches (or nearly reaches) the eye plane: no tangent-plane bounds. It can still
         * reach forward rays, even from a centre behind the eye plane; it reaches the view only if
         * its centre direction is within ψ + θ of the axis (ψ: the viewport corner's angle), and
         * since that direction is at least π/2 − θ − 3e-4/cos θ from the axis here, only if
         * θ ≥ (π/2 − ψ)/2 (less a margin). Elsewhere it is behind the eye or out of view. */
        float theta = asin(min(sqrt(sn), 1.0));
        visible = theta >= 0.5 * (1.5707963 - atan(length(abs(cw) + vec2(hx, hy)))) - 0.01;
      }
    }
    float A = -(far + near) / (far - near);
    float B = -2.0 * far * near / (far - near);
    /* nearer than the near plane (or behind the eye): at the near plane, not clipped */
    z_ndc = max((A * c.z + B) / max(depth, 1e-37), -1.0);
  }
  /* to pixels, clipped to the viewport */
  vec2 size = vec2(W, H);
  vec2 p0 = clamp(((lo - cw) / vec2(hx, hy) * 0.5 + 0.5) * size, vec2(0.0), size);
  vec2 p1 = clamp(((hi - cw) / vec2(hx, hy) * 0.5 + 0.5) * size, vec2(0.0), size);
#endif
  vec2 ext = p1 - p0;
  if (!visible || ext.x < 0.0 || ext.y < 0.0 || p0.x >= size.x || p0.y >= size.y || p1.x <= 0.0 ||
      p1.y <= 0.0) {
    gl_Position = vec4(2.0, 2.0, 2.0, 1.0); /* outside: culled */
#ifndef PARTICLE_QUAD
    gl_PointSize = 1.0;
#endif
  }
  else {
#ifdef PARTICLE_QUAD
    /* half a pixel beyond the box: every candidate centre is strictly inside the quad */
    vec2 q = mix(p0 - 0.5, p1 + 0.5, corner);
    gl_Position = vec4(q / size * 2.0 - 1.0, z_ndc, 1.0);
#else
    vec2 mid = 0.5 * (p0 + p1);
    gl_Position = vec4(mid / size * 2.0 - 1.0, z_ndc, 1.0);
    /* a point of size S covers the pixel centres within S/2 of its centre; every candidate centre
     * is within ext/2 of it, so an integer S > ext covers them all with the fewest fragments */
    gl_PointSize = clamp(floor(max(ext.x, ext.y)) + 1.0, 1.0, MAX_POINT_SIZE);
#endif
  }
  v_center = c;
  float shade = 1.0;
  if (LightParams.w > 0.5 && dot(normal, normal) > 0.0) {
    shade = AMBIENT + (1.0 - AMBIENT) * abs(dot(normalize(normal), LightParams.xyz));
  }
  v_color = color * shade;
#ifdef FEATURES
  v_albedo = color;
  vec3 eye = ortho ? vec3(0.0, 0.0, 1.0) : -c;
  vec3 nv = transpose(inverse(mat3(ModelView))) * normal;
  nv = dot(nv, nv) > 0.0 ? normalize(nv) : normalize(eye);
  nv = dot(nv, eye) < 0.0 ? -nv : nv;
  v_fnormal = vec3(nv.x, nv.y, -nv.z);
#endif
}
