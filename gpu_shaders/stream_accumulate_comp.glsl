/* Streaming PBVR: K repetitions into the ensemble, one invocation per output pixel.
 *
 * For each tile k in order: the Ls x Ls subpixels' colours (the winning particle's, else the
 * surface's where a surface was hit, else transparent black) box-filtered into x, then Welford's
 *   delta = x - mean;  mean += delta / n;  M2 += delta * (x - mean)   (n = first + k + 1)
 * exactly as accumulate_comp.glsl does per repetition. The first repetition of the ensemble also
 * stores the variance of its subpixels (the error estimate when Lr = 1); aux.x keeps the nearest
 * hit depth. Params = (Ls, first repetition, w, h); TileParams = (tiles per row, tiles, W, H).
 *
 * With STREAM_FEATURES the winners' albedo and normal (t_albedo, t_normal; a surface hit counts
 * its shaded colour as albedo and faces the camera axis, (0, 0, -1) in Cycles' camera space; a
 * miss is 0) are box-filtered and averaged the same way, mean only, into img_feat_albedo and
 * img_feat_normal: the Denoising Albedo and Denoising Normal passes.
 *
 * With STRATA = G (stratified repetitions) it also keeps the group means' Welford
 * state in img_group (3w x h: at x the sum of the current group's repetitions, at x + w the mean
 * of the complete groups' means, at x + 2w their M2): the absolute repetition index is
 * StrataParams.x + count - 1, groups of G counted from 0, and a group lying whole in the
 * ensemble is folded in when its last repetition arrives (core/streaming.py,
 * grouped_standard_error).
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
#ifdef STRATA
  vec4 gsum = vec4(0.0), gmean = vec4(0.0), gm2 = vec4(0.0);
  if (Params.y > 0) {
    gsum = imageLoad(img_group, p);
    gmean = imageLoad(img_group, p + ivec2(Params.z, 0));
    gm2 = imageLoad(img_group, p + ivec2(2 * Params.z, 0));
  }
#endif
  float n = float(ls * ls);
#ifdef STREAM_FEATURES
  vec4 f_alb = Params.y > 0 ? imageLoad(img_feat_albedo, p) : vec4(0.0);
  vec4 f_nor = Params.y > 0 ? imageLoad(img_feat_normal, p) : vec4(0.0);
#endif
  for (int k = 0; k < TileParams.y; k++) {
    ivec2 origin = ivec2((k % TileParams.x) * TileParams.z, (k / TileParams.x) * TileParams.w);
    vec4 s = vec4(0.0);
    vec4 s2 = vec4(0.0);
#ifdef STREAM_FEATURES
    vec4 sa = vec4(0.0);
    vec4 sn = vec4(0.0);
#endif
    for (int j = 0; j < ls; j++) {
      for (int i = 0; i < ls; i++) {
        ivec2 q = origin + p * ls + ivec2(i, j);
        uint id = texelFetch(t_id, q, 0).r;
        uint d = texelFetch(t_depth, q, 0).r;
        vec4 c = vec4(0.0);
        if (id != NO_ID) {
          c = texelFetch(t_color, q, 0);
#ifdef STREAM_FEATURES
          sa += texelFetch(t_albedo, q, 0);
          sn += texelFetch(t_normal, q, 0);
#endif
        }
        else if (d != EMPTY_DEPTH) {
          c = texelFetch(t_surf_color, q, 0);
#ifdef STREAM_FEATURES
          sa += c;
          sn += vec4(0.0, 0.0, -1.0, 1.0);
#endif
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
#ifdef STREAM_FEATURES
    f_alb += (sa / n - f_alb) / float(count);
    f_nor += (sn / n - f_nor) / float(count);
#endif
#ifdef STRATA
    int kabs = StrataParams.x + count - 1;
    if (kabs % STRATA == 0) {
      gsum = vec4(0.0);
    }
    gsum += x;
    if ((kabs + 1) % STRATA == 0 && count >= STRATA) {
      /* complete groups so far: those starting at or after the ensemble's first repetition */
      int ng = (kabs + 1) / STRATA - (StrataParams.x + STRATA - 1) / STRATA;
      vec4 y = gsum / float(STRATA);
      vec4 dg = y - gmean;
      gmean += dg / float(ng);
      gm2 += dg * (y - gmean);
    }
#endif
  }
#ifdef STREAM_FEATURES
  imageStore(img_feat_albedo, p, f_alb);
  imageStore(img_feat_normal, p, f_nor);
#endif
  imageStore(img_mean, p, mean);
  imageStore(img_m2, p, m2);
  imageStore(img_aux, p, aux);
#ifdef STRATA
  imageStore(img_group, p, gsum);
  imageStore(img_group, p + ivec2(Params.z, 0), gmean);
  imageStore(img_group, p + ivec2(2 * Params.z, 0), gm2);
#endif
}
