/* Streaming PBVR: start K repetitions. Each subpixel's depth is the surfaces' hit depth
 * (t_surf_hit, 0 = none; particles behind it lose the atomic minimum) or empty, and no particle
 * id. Params = (tiled width, tiled height, surfaces drawn, ids only): with ids only, the depths
 * stay and only the tiles of t_mask are reset (before the exact id pass). TileParams = (tiles per
 * row, tiles, W, H). */
void main()
{
  ivec2 q = ivec2(gl_GlobalInvocationID.xy);
  if (q.x >= Params.x || q.y >= Params.y) {
    return;
  }
  int tile = (q.y / TileParams.w) * TileParams.x + q.x / TileParams.z;
  if (Params.w != 0 && (q.x >= TileParams.x * TileParams.z || tile >= TileParams.y ||
                        texelFetch(t_mask, ivec2(tile, 0), 0).x == 0.0)) {
    return;
  }
  if (Params.w == 0) {
    float hit = Params.z != 0 ? texelFetch(t_surf_hit, q, 0).r : 0.0;
    imageStore(img_depth, q, uvec4(hit > 0.0 ? floatBitsToUint(hit) : EMPTY_DEPTH));
  }
  imageStore(img_id, q, uvec4(NO_ID));
}
