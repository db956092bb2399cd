/* I-PBR: the colour of each subpixel whose winner is an I-PBR event of this volume, made again
 * from its id (the cell) and the subpixel's ray: the same ipbr_event() as the splat, so the same
 * depth bits; TF colour at the event's scalar, Lambert by the cell's gradient. An event made again
 * whose depth is not the stored one (a raced id write) is counted in img_flags.y, and the host
 * runs the exact id pass; its colour is then taken at the stored depth meanwhile. One invocation
 * per subpixel of all tiles. */
void main()
{
  ivec2 q;
  int tile;
  uint id;
  if (!tile_winner(q, tile, id) || (id & IPBR_FLAG) == 0u) {
    return;
  }
  int cell = int(id & IPBR_CELL_MASK);
  ivec2 sub = q - tile_origin(tile);
  IpbrEvent ev = ipbr_event(cell, sub, uint(StreamParams.y + tile), 3.0e38, 3.0e38);
  uint stored = texelFetch(t_depth, q, 0).r;
  float s = ev.s;
  if (!ev.hit || floatBitsToUint(max(ev.t, 1e-30)) != stored) {
    imageAtomicAdd(img_flags, ivec2(1, tile), 1u);
    float t = uintBitsToFloat(stored);
    float f = ev.t1 > ev.t0 ? clamp((t - ev.t0) / (ev.t1 - ev.t0), 0.0, 1.0) : 0.0;
    s = mix(ev.s0, ev.s1, f);
  }
  vec3 rgb = tf_lookup(1, s).yzw;
  float shade = 1.0;
#ifdef STREAM_FEATURES
  {
    /* as stream_color_comp.glsl: the gradient to view space by ModelView's inverse transpose n;
     * mat3(RayMatrix) = mat3(ModelView)⁻¹·W (core/ipbr.py window_matrix: W = [hx 0 −cx; 0 hy −cy;
     * 0 0 1] in perspective, diag(hx, hy, 1) orthographic), so v = mat3(RayMatrix)ᵀ·g = Wᵀ·n:
     * n.xy = v.xy / (hx, hy) and, in perspective, n.z = v.z + (cx, cy)·n.xy (hx, hy in
     * t_ipbr_tf's header, the window's centre cx, cy in its texel after the knots) */
    vec4 hdr = texelFetch(t_ipbr_tf, ivec2(0, 0), 0);
    vec2 he = hdr.zw;
    vec2 cw = texelFetch(t_ipbr_tf, ivec2(int(hdr.x) + 1, 0), 0).xy;
    vec3 g = cell_normal(cell, vec3(0.0));
    vec3 nv = (transpose(mat3(RayMatrix)) * g) / vec3(he, 1.0);
    vec2 ndc = (vec2(sub) + 0.5) / ViewParams.xy * 2.0 - 1.0;
    bool ortho = ViewParams.z > 0.5;
    nv.z += ortho ? 0.0 : dot(cw, nv.xy);
    vec3 eye = ortho ? vec3(0.0, 0.0, 1.0) : vec3(-(ndc * he + cw), 1.0);
    write_features(q, rgb, nv, eye);
  }
#endif
  if (LightParams.w > 0.5) {
    shade = lambert_shade(cell_normal(cell, vec3(0.0)));
  }
  imageStore(img_color, q, vec4(rgb * shade, 1.0));
}
