/* Streaming PBVR: the colour of each subpixel's winning particle of this volume, made again from
 * its id (its block by a binary search of the tile's offsets, then make_candidate), with the TF
 * colour and Lambert shading by the cell's gradient. One invocation per subpixel of all tiles.
 * A particle made again whose depth is not the subpixel's depth (a raced write of pass 0) is
 * counted in img_flags.y, and the host runs the exact id pass.
 *
 * With STREAM_FEATURES (the denoiser's passes) it also writes the winner's unshaded
 * TF colour (img_albedo) and its normal (img_normal): the cell's gradient direction turned to face
 * the eye, in Cycles' camera space (x right, y up, z into the view: OpenGL view space with z
 * negated), the view direction where the gradient is zero; w = 1 marks a particle. */
void main()
{
  ivec2 q;
  int tile;
  uint id;
  if (!tile_winner(q, tile, id) || (id & 0x08000000u) != 0u) { /* I-PBR ids: ipbr_color */
    return;
  }
  int j = int(id & ID_MASK);
  int lo = block_of(tile, j);
  int slot = j - int(FETCH(t_offsets, tile * (StreamParams.z + 1) + lo).x);
  Candidate cd = make_candidate(lo, slot, id, uint(StreamParams.y + tile));
  if (floatBitsToUint(max(-to_view(cd.p).z, 1e-30)) != texelFetch(t_depth, q, 0).r) {
    imageAtomicAdd(img_flags, ivec2(1, tile), 1u);
    return;
  }
#ifdef COLOR_FIELD
  vec3 rgb = tf_lookup(1, color_value(cd)).yzw; /* colour by another field than the opacity's */
#else
  vec3 rgb = tf_lookup(1, cd.s).yzw;
#endif
  float shade = 1.0;
#ifdef STREAM_FEATURES
  {
    vec3 g = cell_normal(cd.cell, cd.xi); /* local frame: to view space by the inverse transpose */
    vec3 eye = ViewParams.z > 0.5 ? vec3(0.0, 0.0, 1.0) : -to_view(cd.p);
    write_features(q, rgb, transpose(inverse(mat3(ModelView))) * g, eye);
  }
#endif
  if (LightParams.w > 0.5) {
    shade = lambert_shade(cell_normal(cd.cell, cd.xi));
  }
  imageStore(img_color, q, vec4(rgb * shade, 1.0));
}
