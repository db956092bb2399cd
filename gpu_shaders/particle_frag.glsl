/* Exact coverage test of PBVR.md §2 (coverage_d2, coverage_lib.glsl): a (sub)pixel is covered by
 * a particle exactly when the pixel-centre ray passes within r of the particle centre.
 *
 * out_color: shaded particle colour, alpha 1 (opaque particle)
 * out_albedo, out_normal (FEATURES only): the denoiser's albedo and normal (particle_vert.glsl)
 * out_depth: view depth of the centre (the attachment is cleared to 0 = no hit); the depth
 *            test keeps the front-most hit. A centre at or behind the eye plane (a particle
 *            reaching forward rays from beside the eye) reports the smallest positive depth.
 */
void main()
{
  vec2 ndc = gl_FragCoord.xy / ViewParams.xy * 2.0 - 1.0;
  float r = ViewParams.z;
  vec3 c = v_center;
#ifdef PANORAMA
  /* the pixel's own ray from the eye; the angle test: within r of c, c in front along it */
  vec3 dir;
  if (!pano_dir(vec2(gl_FragCoord.x / ViewParams.x, 1.0 - gl_FragCoord.y / ViewParams.y), dir)) {
    discard;
  }
  float d2 = -1.0;
  if (dot(c, dir) > 0.0) {
    vec3 x = cross(c, dir);
    d2 = dot(x, x);
  }
#else
  float d2 = coverage_d2(c, ndc, vec4(ProjParams.xy, ProjShift.xy), ViewParams.w > 0.5);
#endif
  if (d2 < 0.0) {
    discard;
  }
  if (d2 > r * r) {
    discard;
  }
  out_color = vec4(v_color, 1.0);
#ifdef PANORAMA
  out_depth = vec4(max(length(c), 1e-30), 0.0, 0.0, 0.0); /* the distance along the ray */
#else
  out_depth = vec4(max(-c.z, 1e-30), 0.0, 0.0, 0.0);
#endif
#ifdef FEATURES
  out_albedo = vec4(v_albedo, 1.0);
  out_normal = vec4(v_fnormal, 1.0);
#endif
}
