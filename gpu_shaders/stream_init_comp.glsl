/* Streaming PBVR: start K repetitions. Each subpixel's depth is the surfaces' hit depth
 * (t_surf_hit, 0 = none; particles behind it lose the atomic minimum) or empty, and no particle
 * id. Params = (tiled width, tiled height, surfaces drawn, 0). */
void main()
{
  ivec2 q = ivec2(gl_GlobalInvocationID.xy);
  if (q.x >= Params.x || q.y >= Params.y) {
    return;
  }
  float hit = Params.z != 0 ? texelFetch(t_surf_hit, q, 0).r : 0.0;
  imageStore(img_depth, q, uvec4(hit > 0.0 ? floatBitsToUint(hit) : EMPTY_DEPTH));
  imageStore(img_id, q, uvec4(NO_ID));
}
