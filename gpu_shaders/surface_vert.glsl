/* Surfaces and lines (as camera-facing ribbons) in the PBVR passes (PBVR.md §6).
 *
 *   pos, nor           object space
 *   col                linear RGB and the primitive's opacity a in .a
 *   ModelView, ProjParams, ProjShift, ViewParams as in particle_vert.glsl
 *   LightParams = (light direction in view space, shading 0/1)
 *   SurfParams  = (repetition, object id, seed, 0)
 */
void main()
{
  vec4 c = ModelView * vec4(pos, 1.0);
  float hx = ProjParams.x, hy = ProjParams.y, near = ProjParams.z, far = ProjParams.w;
  vec2 cw = ProjShift.xy;
  if (ViewParams.w > 0.5) {
    gl_Position = vec4((c.x - cw.x) / hx, (c.y - cw.y) / hy, (-2.0 * c.z - (far + near)) / (far - near), 1.0);
  }
  else {
    float A = -(far + near) / (far - near);
    float B = -2.0 * far * near / (far - near);
    /* the off-axis frustum: x/(−z) − cx, over hx, is the NDC x */
    gl_Position = vec4((c.x + cw.x * c.z) / hx, (c.y + cw.y * c.z) / hy, A * c.z + B, -c.z);
  }
  v_normal = mat3(ModelView) * nor;
  v_color = col;
  v_depth = -c.z;
}
