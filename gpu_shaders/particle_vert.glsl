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
 * The sprite is sized to cover the particle's whole projected disc (with a margin for the
 * elongation of off-axis spheres under perspective); the fragment shader then keeps exactly the
 * (sub)pixels whose centre ray passes within r of the particle centre.
 */
void main()
{
  vec4 c = ModelView * vec4(pos, 1.0);
  float hx = ProjParams.x, hy = ProjParams.y, near = ProjParams.z, far = ProjParams.w;
  bool ortho = ViewParams.w > 0.5;
  float depth = -c.z;
  float r_px;
  if (ortho) {
    gl_Position = vec4(c.x / hx, c.y / hy, (-2.0 * c.z - (far + near)) / (far - near), 1.0);
    r_px = ViewParams.z * ViewParams.x / (2.0 * hx);
  }
  else {
    float A = -(far + near) / (far - near);
    float B = -2.0 * far * near / (far - near);
    gl_Position = vec4(c.x / hx, c.y / hy, A * c.z + B, depth);
    /* pixels per world unit at this depth, and 1/cos^2 of the off-axis angle for the ellipse */
    float cos_a = depth / max(length(c.xyz), 1e-30);
    r_px = ViewParams.z * ViewParams.x / (2.0 * hx * max(depth, 1e-30)) / max(cos_a * cos_a, 0.05);
  }
  gl_PointSize = clamp(2.0 * r_px + 2.0, 1.0, 255.0);
  v_center = c.xyz;
  float shade = 1.0;
  if (LightParams.w > 0.5 && dot(normal, normal) > 0.0) {
    shade = AMBIENT + (1.0 - AMBIENT) * abs(dot(normalize(normal), LightParams.xyz));
  }
  v_color = color * shade;
}
