/* One repetition into the ensemble (PBVR.md §3), one invocation per output pixel.
 *
 * Box-filters the Ls x Ls subpixels of this repetition's colour into x, then Welford's update
 *   delta = x - mean;  mean += delta / k;  M2 += delta * (x - mean)
 * (k = Params.y, 1-based; k == 1 initialises, so nothing has to be cleared between renders).
 * On the first repetition it also stores the unbiased variance of the Ls^2 subpixels (the
 * standard-error estimate when Lr = 1), and it keeps the nearest hit depth over the ensemble.
 * With FEATURES it also averages the first hits' albedo and normal (sub_albedo, sub_normal; 0
 * where nothing is hit) into img_albedo and img_normal, mean only: the denoiser's passes.
 */
void main()
{
  ivec2 p = ivec2(gl_GlobalInvocationID.xy);
  int ls = Params.x;
  int k = Params.y;
  if (p.x >= Params.z || p.y >= Params.w) {
    return;
  }
  vec4 s = vec4(0.0);
  vec4 s2 = vec4(0.0);
  float zmin = NO_HIT_DEPTH;
  for (int j = 0; j < ls; j++) {
    for (int i = 0; i < ls; i++) {
      ivec2 q = p * ls + ivec2(i, j);
      vec4 c = texelFetch(sub_color, q, 0);
      s += c;
      s2 += c * c;
      float z = texelFetch(sub_depth, q, 0).r; /* 0 = no hit (hits have depth > 0) */
      if (z > 0.0) {
        zmin = min(zmin, z);
      }
    }
  }
  float n = float(ls * ls);
  vec4 x = s / n;
  vec4 mean = vec4(0.0);
  vec4 m2 = vec4(0.0);
  vec4 aux = vec4(NO_HIT_DEPTH, 0.0, 0.0, 0.0);
  if (k > 1) {
    mean = imageLoad(img_mean, p);
    m2 = imageLoad(img_m2, p);
    aux = imageLoad(img_aux, p);
  }
  else if (ls > 1) {
    imageStore(img_subvar, p, max((s2 - s * s / n) / (n - 1.0), vec4(0.0)));
  }
  vec4 delta = x - mean;
  mean += delta / float(k);
  m2 += delta * (x - mean);
  aux.x = min(aux.x, zmin);
#ifdef FEATURES
  vec4 sa = vec4(0.0);
  vec4 sn = vec4(0.0);
  for (int j = 0; j < ls; j++) {
    for (int i = 0; i < ls; i++) {
      ivec2 q = p * ls + ivec2(i, j);
      sa += texelFetch(sub_albedo, q, 0);
      sn += texelFetch(sub_normal, q, 0);
    }
  }
  vec4 f_alb = k > 1 ? imageLoad(img_albedo, p) : vec4(0.0);
  vec4 f_nor = k > 1 ? imageLoad(img_normal, p) : vec4(0.0);
  imageStore(img_albedo, p, f_alb + (sa / n - f_alb) / float(k));
  imageStore(img_normal, p, f_nor + (sn / n - f_nor) / float(k));
#endif
  imageStore(img_mean, p, mean);
  imageStore(img_m2, p, m2);
  imageStore(img_aux, p, aux);
}
