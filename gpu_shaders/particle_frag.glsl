/* Exact coverage test of PBVR.md §2: a (sub)pixel is covered by a particle exactly when the
 * pixel-centre ray passes within r of the particle centre. The distance uses a cross product,
 * not |c|^2 - (c.d)^2, which would lose the disc edge to float32 cancellation at large depth.
 *
 * out_color: shaded particle colour, alpha 1 (opaque particle)
 * out_depth: view depth of the centre (the attachment is cleared to 0 = no hit); the depth
 *            test keeps the front-most hit. A centre at or behind the eye plane (a particle
 *            reaching forward rays from beside the eye) reports the smallest positive depth.
 */
void main()
{
  float hx = ProjParams.x, hy = ProjParams.y;
  vec2 ndc = gl_FragCoord.xy / ViewParams.xy * 2.0 - 1.0;
  float r = ViewParams.z;
  vec3 c = v_center;
  float d2;
  if (ViewParams.w > 0.5) {
    vec2 o = ndc * vec2(hx, hy);
    vec2 e = c.xy - o;
    d2 = dot(e, e);
  }
  else {
    vec3 d = normalize(vec3(ndc.x * hx, ndc.y * hy, -1.0));
    if (dot(c, d) <= 0.0) {
      discard;
    }
    vec3 x = cross(c, d);
    d2 = dot(x, x);
  }
  if (d2 > r * r) {
    discard;
  }
  out_color = vec4(v_color, 1.0);
  out_depth = vec4(max(-c.z, 1e-30), 0.0, 0.0, 0.0);
}
