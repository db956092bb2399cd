/* Streaming PBVR: write out the candidates of one repetition (tests and the harness's checks).
 * Invocation j is candidate j of the repetition in tile ListParams.y (its block by the same
 * binary search of the offsets as the colour pass): img_out (j) = (x, y, z, s'),
 * img_out2 (j) = (cell, accepted, radius, block). ListParams = (candidates, tile, 0, 0). */
void main()
{
  int j = int(gl_GlobalInvocationID.x + gl_GlobalInvocationID.y * gl_NumWorkGroups.x * gl_WorkGroupSize.x);
  if (j >= ListParams.x) {
    return;
  }
  int tile = ListParams.y;
  int lo = block_of(tile, j);
  uint id = (uint(TileParams.z) << 28) | uint(j);
  int slot = j - int(FETCH(t_offsets, tile * (StreamParams.z + 1) + lo).x);
  Candidate cd = make_candidate(lo, slot, id, uint(StreamParams.y + tile));
  ivec2 q = ivec2(j % TEX_WIDTH, j / TEX_WIDTH);
  imageStore(img_out, q, vec4(cd.p, cd.s));
  imageStore(img_out2, q, vec4(float(cd.cell), cd.accepted ? 1.0 : 0.0, cd.r, float(lo)));
}
