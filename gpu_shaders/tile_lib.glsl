/* Repetition tiles: a dispatch draws K repetitions, repetition k of it into tile k of the
 * tiled images (TileParams = (tiles per row, tiles, ...), ViewParams.xy = a tile's size in
 * subpixels, t_mask = 1 for the tiles taking part). Shared by the streaming kernels (stream_*.glsl)
 * and I-PBR's (ipbr_*.glsl): how a kernel finds its tile, and how a hit takes its subpixel
 * (depth_id_write), so particles, I-PBR events and surfaces share the depth and id images.
 * Included before stream_lib.glsl (addon/render/gpu_resources.py, STREAM_LIBS). */
#define NO_ID 0xFFFFFFFFu /* an empty subpixel's id */
#if defined(STREAM_CANDIDATES) || defined(STREAM_SPLAT)
bool tile_active(int tile)
{
  return texelFetch(t_mask, ivec2(tile, 0), 0).x != 0.0;
}

ivec2 tile_origin(int tile)
{
  int tx = TileParams.x;
  return ivec2((tile % tx) * int(ViewParams.x), (tile / tx) * int(ViewParams.y));
}

/* For the kernels with StreamParams.z work groups per tile: this work group's tile and its group
 * in the tile; false where the tile is not drawn in this pass. */
bool group_tile(out int tile, out int group)
{
  int g = int(gl_WorkGroupID.x + gl_WorkGroupID.y * gl_NumWorkGroups.x);
  int ng = StreamParams.z;
  tile = g / ng;
  group = g - tile * ng;
  return tile < TileParams.y && tile_active(tile);
}

/* For the kernels with one invocation per subpixel of all tiles: this invocation's subpixel q of
 * the tiled images and its tile; false outside the tiles or where the tile is not drawn. */
bool subpixel_tile(out ivec2 q, out int tile)
{
  q = ivec2(gl_GlobalInvocationID.xy);
  int W = int(ViewParams.x), H = int(ViewParams.y);
  tile = (q.y / H) * TileParams.x + q.x / W;
  return !(q.x >= W * TileParams.x || tile >= TileParams.y || !tile_active(tile));
}

#ifdef STREAM_COLOR
/* For the colour kernels (one invocation per subpixel): also the id of the subpixel's winner; false
 * as subpixel_tile(), or where nothing won or the winner is another volume's (TileParams.z). */
bool tile_winner(out ivec2 q, out int tile, out uint id)
{
  if (!subpixel_tile(q, tile)) {
    return false;
  }
  id = texelFetch(t_id, q, 0).r;
  return id != NO_ID && (id >> 28) == uint(TileParams.z);
}

/* The winner's shade: Lambert by its cell's normal n (LightParams = (light, on)), ambient AMBIENT. */
float lambert_shade(vec3 n)
{
  return dot(n, n) > 0.0 ? AMBIENT + (1.0 - AMBIENT) * abs(dot(n, LightParams.xyz)) : 1.0;
}

#ifdef STREAM_FEATURES
/* The denoiser's passes of the winner at q: its unshaded colour, and its view-space normal nv
 * turned to face the eye (the view direction `eye` where nv is zero), in Cycles' camera space
 * (z negated); w = 1 marks a hit. */
void write_features(ivec2 q, vec3 rgb, vec3 nv, vec3 eye)
{
  nv = dot(nv, nv) > 0.0 ? normalize(nv) : normalize(eye);
  nv = dot(nv, eye) < 0.0 ? -nv : nv;
  imageStore(img_albedo, q, vec4(rgb, 1.0));
  imageStore(img_normal, q, vec4(nv.x, nv.y, -nv.z, 1.0));
}
#endif
#endif

#endif

#if defined(STREAM_SPLAT) || defined(IPBR_SPLAT)
/* The nearest-first write of a hit at subpixel q of `tile` (particles, I-PBR events): pass 0
 * (StreamParams.w == 0) keeps the least depth bits by an atomic minimum with a tentative id, and
 * counts ties and raced id writes in img_flags; pass 1 writes the least id among the hits whose
 * depth won, so the winner does not depend on the order of the invocations. */
void depth_id_write(ivec2 q, uint bits, uint id, int tile)
{
  if (StreamParams.w == 0) {
    uint old = imageAtomicMin(img_depth, q, bits);
    if (old > bits) {
      imageStore(img_id, q, uvec4(id));
    }
    else if (old == bits) {
      imageAtomicAdd(img_flags, ivec2(0, tile), 1u);
    }
  }
  else if (imageLoad(img_depth, q).r == bits) {
    imageAtomicMin(img_id, q, id);
  }
}
#endif
