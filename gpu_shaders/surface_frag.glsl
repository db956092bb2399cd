/* Stochastic transparency: a fragment of opacity a survives with probability a, decided by a
 * hash of (subpixel, repetition, object, primitive, seed). Surviving fragments are opaque and
 * depth-tested with the particles, so the ensemble average equals sorted alpha blending of the
 * surfaces with the volume, with no sorting (Enderton et al. 2010; PBVR.md §6).
 */
uint pcg_hash(uint v)
{
  uint state = v * 747796405u + 2891336453u;
  uint word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
  return (word >> 22u) ^ word;
}

void main()
{
  float a = v_color.a;
  if (a < 1.0) {
    uvec2 p = uvec2(gl_FragCoord.xy);
    uint h = pcg_hash(p.x ^ pcg_hash(p.y ^ pcg_hash(uint(SurfParams.x) ^
             pcg_hash(uint(SurfParams.y) ^ pcg_hash(uint(gl_PrimitiveID) ^ pcg_hash(uint(SurfParams.z)))))));
    if (float(h) * (1.0 / 4294967296.0) >= a) {
      discard;
    }
  }
  float shade = 1.0;
  if (LightParams.w > 0.5 && dot(v_normal, v_normal) > 0.0) {
    shade = AMBIENT + (1.0 - AMBIENT) * abs(dot(normalize(v_normal), LightParams.xyz));
  }
  out_color = vec4(v_color.rgb * shade, 1.0);
  out_depth = vec4(v_depth, 0.0, 0.0, 0.0);
#ifdef FEATURES
  /* the denoiser's passes: the surface colour, and its normal facing the camera
   * axis in Cycles' camera space (z into the view) */
  vec3 nv = dot(v_normal, v_normal) > 0.0 ? normalize(v_normal) : vec3(0.0, 0.0, 1.0);
  nv = nv.z < 0.0 ? -nv : nv;
  out_albedo = vec4(v_color.rgb, 1.0);
  out_normal = vec4(nv.x, nv.y, -nv.z, 1.0);
#endif
}
