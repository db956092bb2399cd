/* I-PBR, one pass over every (cell, pixel) pair of K repetitions (ipbr_lib.glsl): work group g of
 * tile g / groups takes IPBR_GROUP consecutive pairs, strided over its invocations, each pair's
 * record found by stepping forward from the group's first (t_ipbr_groups), its pixel in the cell's
 * box, and the
 * events of the pixel's IPBR_LS² subpixel rays in the cell. Each event's depth goes into the
 * streaming path's depth image by an atomic minimum (pass 0, tentative ids, ties and races
 * counted in img_flags), or, in the exact id pass (pass 1), its id where its depth won:
 * tile_lib.glsl's depth_id_write, as for particles, so particles, surfaces and I-PBR events share
 * the buffers.
 * Ids: volume << 28 | IPBR_FLAG | cell. */
int ipbr_first(int r)
{
  vec4 a = FETCH(t_ipbr_rec, 2 * r);
  return int(a.y) * 65536 + int(a.z);
}

void main()
{
  int ng = StreamParams.z;
  int tile, grp;
  if (!group_tile(tile, grp)) {
    return;
  }
  int nrec = int(FETCH(t_ipbr_groups, ng).x);
  int j0 = grp * IPBR_GROUP;
  int j1 = min(j0 + IPBR_GROUP, ipbr_first(nrec));
  int r = int(FETCH(t_ipbr_groups, grp).x); /* the record of pair j0 */
  int next = ipbr_first(r + 1);
  uint rep = uint(StreamParams.y + tile);
  ivec2 origin = tile_origin(tile);
  int stride = int(gl_WorkGroupSize.x);
  /* few big groups: llvmpipe pays tens of µs per work group, so each strides over IPBR_GROUP pairs,
   * stepping forward through their records */
  for (int j = j0 + int(gl_LocalInvocationIndex); j < j1; j += stride) {
    while (next <= j) {
      r++;
      next = ipbr_first(r + 1);
    }
    vec4 ra = FETCH(t_ipbr_rec, 2 * r);
    vec4 rb = FETCH(t_ipbr_rec, 2 * r + 1);
    int l = j - ipbr_first(r);
    int bw = int(rb.z);
    ivec2 px = ivec2(int(rb.x) + l % bw, int(rb.y) + l / bw);
    int cell = int(ra.x);
    uint id = (uint(TileParams.z) << 28) | IPBR_FLAG | uint(cell);
    for (int b = 0; b < IPBR_LS; b++) {
      for (int a = 0; a < IPBR_LS; a++) {
        ivec2 sub = px * IPBR_LS + ivec2(a, b);
        IpbrEvent ev = ipbr_event(cell, sub, rep, ra.w, rb.w);
        if (!ev.hit) {
          continue;
        }
        depth_id_write(origin + sub, floatBitsToUint(max(ev.t, 1e-30)), id, tile);
      }
    }
  }
}
