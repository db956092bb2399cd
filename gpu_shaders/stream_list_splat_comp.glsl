/* Streaming PBVR: splat given particles (tests and the splat-only benchmark). t_list holds, per
 * particle, the view-space centre and radius; t_list_id its id as two 16-bit halves (exact floats).
 * ListParams = (particles, tile, 0, 0). One invocation per particle, the same splat() as the
 * streaming kernel. */
void main()
{
  int i = int(gl_GlobalInvocationID.x + gl_GlobalInvocationID.y * gl_NumWorkGroups.x * gl_WorkGroupSize.x);
  if (i >= ListParams.x) {
    return;
  }
  vec4 c = FETCH(t_list, i);
  vec4 h = FETCH(t_list_id, i);
  uint id = (uint(h.x) << 16) | uint(h.y);
  splat(c.xyz, c.w, id, ListParams.y);
}
