/* Streaming PBVR, one pass over every candidate of K repetitions (stream_lib.glsl).
 * One work group per (repetition tile, block): its candidates are [off[b], off[b+1]) of that
 * repetition's prefix sums of the Poisson block counts (t_offsets, one row of blocks + 1 values
 * per tile), strided over the group's invocations. Pass 0 splats depths and tentative ids, pass 1
 * (only after a tie or a race) the exact ids; see splat() in stream_lib.glsl. */
void main()
{
  int g = int(gl_WorkGroupID.x + gl_WorkGroupID.y * gl_NumWorkGroups.x);
  int nb = StreamParams.z;
  int tile = g / nb;
  int block = g - tile * nb;
  if (tile >= TileParams.y || !tile_active(tile)) {
    return;
  }
  int base = tile * (nb + 1);
  int j0 = int(FETCH(t_offsets, base + block).x);
  int j1 = int(FETCH(t_offsets, base + block + 1).x);
  uint rep = uint(StreamParams.y + tile);
  uint vbits = uint(TileParams.z) << 28;
  int stride = int(gl_WorkGroupSize.x * gl_WorkGroupSize.y);
  for (int j = j0 + int(gl_LocalInvocationIndex); j < j1; j += stride) {
    uint id = vbits | uint(j);
    Candidate cd = make_candidate(block, id, rep);
    if (cd.accepted) {
      splat(to_view(cd.p), cd.r, id, tile);
    }
  }
}
