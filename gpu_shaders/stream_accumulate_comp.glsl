/* Streaming PBVR: K repetitions into the ensemble, one invocation per output pixel.
 *
 * For each tile k in order: the Ls x Ls subpixels' colours (the winning particle's, else the
 * surface's where a surface was hit, else transparent black) box-filtered into x, then Welford's
 *   delta = x - mean;  mean += delta / n;  M2 += delta * (x - mean)   (n = first + k + 1)
 * exactly as accumulate_comp.glsl does per repetition. The first repetition of the ensemble also
 * stores the variance of its subpixels (the error estimate when Lr = 1); aux.x keeps the nearest
 * hit depth. Params = (Ls, first repetition, w, h); TileParams = (tiles per row, tiles, W, H).
 */
void main()
{
  ivec2 p = ivec2(gl_GlobalInvocationID.xy);
  int ls = Params.x;
  if (p.x >= Params.z || p.y >= Params.w) {
    return;
  }
  vec4 mean = vec4(0.0);
  vec4 m2 = vec4(0.0);
  vec4 aux = vec4(NO_HIT_DEPTH, 0.0, 0.0, 0.0);
  if (Params.y > 0) {
    mean = imageLoad(img_mean, p);
    m2 = imageLoad(img_m2, p);
    aux = imageLoad(img_aux, p);
  }
  float n = float(ls * ls);
  for (int k = 0; k < TileParams.y; k++) {
    ivec2 origin = ivec2((k % TileParams.x) * TileParams.z, (k / TileParams.x) * TileParams.w);
    vec4 s = vec4(0.0);
    vec4 s2 = vec4(0.0);
    for (int j = 0; j < ls; j++) {
      for (int i = 0; i < ls; i++) {
        ivec2 q = origin + p * ls + ivec2(i, j);
        uint id = texelFetch(t_id, q, 0).r;
        uint d = texelFetch(t_depth, q, 0).r;
        vec4 c = vec4(0.0);
        if (id != NO_ID) {
          c = texelFetch(t_color, q, 0);
        }
        else if (d != EMPTY_DEPTH) {
          c = texelFetch(t_surf_color, q, 0);
        }
        if (d != EMPTY_DEPTH) {
          aux.x = min(aux.x, uintBitsToFloat(d));
        }
        s += c;
        s2 += c * c;
      }
    }
    vec4 x = s / n;
    int count = Params.y + k + 1;
    if (count == 1 && ls > 1) {
      imageStore(img_subvar, p, max((s2 - s * s / n) / (n - 1.0), vec4(0.0)));
    }
    vec4 delta = x - mean;
    mean += delta / float(count);
    m2 += delta * (x - mean);
  }
  imageStore(img_mean, p, mean);
  imageStore(img_m2, p, m2);
  imageStore(img_aux, p, aux);
}
