/* Streaming PBVR, one pass over every candidate of K repetitions (stream_lib.glsl).
 * One work group per (repetition tile, run of blocks: t_groups holds each run's first block and,
 * at the end, the number of blocks): its candidates are [off[b0], off[b1]) of that repetition's
 * prefix sums of the Poisson block counts (t_offsets, one row of blocks + 1 values per tile),
 * strided over the group's invocations, each finding its block by stepping forward. Pass 0 splats depths and tentative ids, pass 1
 * (only after a tie or a race) the exact ids; see splat() in stream_lib.glsl. */
void main()
{
  int ng = StreamParams.z; /* work groups per tile (the other kernels get blocks here) */
  int tile, group;
  if (!group_tile(tile, group)) {
    return;
  }
  int nb = int(FETCH(t_groups, ng).x); /* blocks */
  int base = tile * (nb + 1);
  int b = int(FETCH(t_groups, group).x);
  int b1 = int(FETCH(t_groups, group + 1).x);
  int j0 = int(FETCH(t_offsets, base + b).x);
  int j1 = int(FETCH(t_offsets, base + b1).x);
  int cur = int(FETCH(t_offsets, base + b).x); /* off[b]: slots count from there */
  int next = int(FETCH(t_offsets, base + b + 1).x);
  uint rep = uint(StreamParams.y + tile);
  uint vbits = uint(TileParams.z) << 28;
  int stride = int(gl_WorkGroupSize.x * gl_WorkGroupSize.y);
  for (int j = j0 + int(gl_LocalInvocationIndex); j < j1; j += stride) {
    while (next <= j) { /* this invocation's block: forward through the group's blocks */
      b++;
      cur = next;
      next = int(FETCH(t_offsets, base + b + 1).x);
    }
    uint id = vbits | uint(j);
    Candidate cd = make_candidate(b, j - cur, id, rep);
    if (cd.accepted) {
      splat(to_view(cd.p), cd.r, id, tile);
    }
  }
}
