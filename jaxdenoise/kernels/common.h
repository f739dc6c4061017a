// Definitions shared by the generic and the fused kernels of the weighted sum
// (weighted_sum.cc, fused.h): factor codes, the layout, one tap's span of a row, the gradient
// sinks and the vectorisable exp and log.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <utility>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace jaxdenoise {

// Factor codes, as jaxdenoise/kernels/__init__.py writes them into the layout.
enum Code : int32_t {
  kSpatial = 0,          // -c |o|^2
  kSqDist = 1,           // -c |f_p - f_q|^2          (colour, albedo, roughness)
  kColorVarUniform = 2,  // -max(0, |dI|^2/n - c0) c1 (Rousselle et al. 2012, uniform variance)
  kColorVar = 3,         // -max(0, |dI|^2/n - (v_p + min(v_p, v_q))) / (eps + c (v_p + v_q))
  kAbsDiff = 4,          // -c |l_p - l_q|            (SVGF luminance)
  kNormal = 5,           // c log(clip(n_p . n_q, tiny, 1))
  kDepthPlane = 6,       // -c (z_q - z_p - o . grad z_p)^2
  kDepthSvgf = 7,        // -|z_p - z_q| / (c |o . grad z_p| + eps)
  kObjectId = 8,         // 0 for the same id (two planes), weight 0 otherwise
  kTapLogit = 9,         // z_t(p) - z_centre(p), z the p-only plane of per-tap logits
};

constexpr int kHeader = 9;       // C, Cv, K, P, Q, H, W, number of factors, Ks
constexpr int kFactorWidth = 8;  // code, first coefficient, q0, nq, q1, p0, from_x, scalar
constexpr float kVarEps = 1e-10f;
constexpr float kSvgfZEps = 1e-6f;
constexpr float kDotTiny = 1.8e-35f;
// Weights below e^kExpMin are 0: glibc's and most vector exps go scalar or denormal below
// about -88, and the object-id test needs an exact 0.
constexpr float kExpMin = -87.0f;

// from_x: the factor's first q-feature is the image itself (the colour guide of the joint
// bilateral and of a-trous), read from x's planes (channels q0..) and its cotangent added to
// x's: no copy of the image among the features, and one cotangent stream instead of two.
// scalar: its coefficients are scalars (``coef`` indexes the Ks scalars, not the K planes),
// read from a row that holds the value and pulled back into a row summed at the end.
struct Factor {
  int code, coef, q0, nq, q1, p0, from_x, scalar;
  const float* feats(const float* x, const float* qf) const { return from_x ? x : qf; }
  // The band plane of the first q-feature's channel 0 (x's planes come first in the bands).
  int band0(int C, int Cv) const { return from_x ? q0 : C + Cv + q0; }
};

// The image's shape, and the geometry of the kernels' own copies of their planes: rows of
// ``pitch`` floats, planes ``plane()`` floats apart. XLA's planes are H W floats apart, a
// multiple of 4 KiB at 512x512: the twenty-odd rows one tap reads would then share one set
// of the 8-way L1 cache and evict each other (the fused loop ran 1.8x slower).
struct Dims {
  int C, Cv, K, P, Q, H, W, Ks;
  int pitch = 0;
  size_t pstride = 0;
  size_t plane() const { return pstride; }
  size_t hw() const { return size_t(H) * W; }
  // Row y of plane i of planes read only at p (coefficients, p-only features and their
  // cotangents): those stay in XLA's buffers, H W floats apart, since a tap reads few of them
  // at a time.
  template <class T>
  T* p_row(T* planes, int i, int y) const {
    return planes + size_t(i) * hw() + size_t(y) * W;
  }
  void set_geometry() {
    pitch = (W + 15) / 16 * 16 + 16;        // one cache line beyond 64-byte rows
    pstride = size_t(H) * pitch + 5 * 16;   // successive planes 5 cache lines apart in sets
  }
};

// x, v and qf in the kernels' geometry; coef and pf in XLA's (``Dims::p_row``); srow: Ks rows
// of ``pitch`` floats, each filled with one scalar coefficient.
struct Frame {
  const float *x, *v, *coef, *pf, *qf, *srow;
  int step;
};

// The plan, and which cotangents the reverse pass computes: the image's, the variance's and,
// per factor, its features' (the coefficients' always).
struct Layout {
  Dims d;
  std::vector<Factor> factors;
  bool grad_x = true, grad_v = true;
  std::vector<char> feat_grad;  // one per factor
  std::vector<char> writes_q;   // per q-feature plane: whether the reverse rows write to it
};

inline Layout parse(ffi::Span<const int32_t> a) {
  Layout l;
  l.d = Dims{a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[8]};
  l.d.set_geometry();
  for (int i = 0; i < a[7]; ++i) {
    const int32_t* f = a.begin() + kHeader + kFactorWidth * i;
    l.factors.push_back(Factor{f[0], f[1], f[2], f[3], f[4], f[5], f[6], f[7]});
  }
  l.feat_grad.assign(l.factors.size(), 1);
  return l;
}

// The reverse kernel's ``grads`` attribute: [x, v, one flag per factor].
inline ffi::Error parse_grads(ffi::Span<const int32_t> g, Layout* l) {
  if (g.size() != 2 + l->factors.size())
    return ffi::Error::InvalidArgument("weighted_sum kernel: grads do not match the layout");
  l->grad_x = g[0] != 0;
  l->grad_v = g[1] != 0;
  for (size_t i = 0; i < l->factors.size(); ++i) {
    l->feat_grad[i] = g[2 + i] != 0;
    if (l->feat_grad[i] && l->factors[i].from_x) l->grad_x = true;
  }
  return ffi::Error::Success();
}

inline float bits_to_float(int32_t i) { return __builtin_bit_cast(float, i); }
inline int32_t float_to_bits(float f) { return __builtin_bit_cast(int32_t, f); }

// A block of kLanes pixels as one value (gcc's vector extension: one zmm register with
// AVX-512, two ymm with AVX2), so that the fused rows can keep a block's sums and its p-side
// features in registers over all the taps (fused.h). The weight formulas are templates over
// the value type T, a float or a block, through the few operations below.
constexpr int kLanes = 16;
using Vf = float __attribute__((vector_size(4 * kLanes)));
using Vi = int32_t __attribute__((vector_size(4 * kLanes)));

template <class T>
inline T splat(float f) {
  return T{} + f;
}
inline int32_t as_bits(float f) { return float_to_bits(f); }
inline Vi as_bits(Vf v) { return reinterpret_cast<Vi>(v); }
inline float from_bits(int32_t i) { return bits_to_float(i); }
inline Vf from_bits(Vi i) { return reinterpret_cast<Vf>(i); }
inline float to_float(int32_t i) { return float(i); }
inline Vf to_float(Vi i) { return __builtin_convertvector(i, Vf); }
inline int32_t to_int(float f) { return int32_t(f); }
inline Vi to_int(Vf f) { return __builtin_convertvector(f, Vi); }
// std::max and std::min, lane by lane
template <class T>
inline T max_of(T a, T b) {
  return a < b ? b : a;
}
template <class T>
inline T min_of(T a, T b) {
  return b < a ? b : a;
}
inline float abs_of(float a) { return std::fabs(a); }
inline Vf abs_of(Vf a) { return from_bits(as_bits(a) & 0x7fffffff); }
// the nearest integer (a float's halves rounded up, a block's to even: either keeps the
// exp's reduced argument within ln2 / 2)
inline float nearest(float y) { return std::floor(y + 0.5f); }
inline Vf nearest(Vf y) { return (y + 12582912.0f) - 12582912.0f; }  // 1.5 2^23, |y| < 2^22
template <class T>
inline T load(const float* p, int x) {
  if constexpr (sizeof(T) == sizeof(float)) {
    return p[x];
  } else {
    T v;
    __builtin_memcpy(&v, p + x, sizeof v);
    return v;
  }
}
inline void store(float* p, int x, Vf v) { __builtin_memcpy(p + x, &v, sizeof v); }

// exp(x) for x <= 0, 0 below kExpMin; Cody-Waite reduction and a degree-6 Taylor polynomial
// on |r| <= ln2/2 (relative error about 1.2e-7), branch-free so that loops vectorise.
template <class T>
inline T weight_exp(T x) {
  const T xc = max_of(x, splat<T>(kExpMin));
  const T n = nearest(xc * 1.44269504088896341f);
  const T r = (xc - n * 0.693359375f) + n * 2.12194440e-4f;
  T p = splat<T>(1.0f / 720.0f);
  p = p * r + 1.0f / 120.0f;
  p = p * r + 1.0f / 24.0f;
  p = p * r + 1.0f / 6.0f;
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  const T scale = from_bits((to_int(n) + 127) << 23);
  return x > splat<T>(kExpMin) ? p * scale : splat<T>(0.0f);
}

// log(x) for normal positive x, branch-free: x = m 2^e with m in [2/3, 4/3) (the exponent
// taken after subtracting 2/3's bits), log m = t - t^2/2 + t^3 P(t), t = m - 1, P of degree 6
// fitted by least squares on Chebyshev nodes of [-1/3, 1/3] (absolute error below 1e-8).
template <class T>
inline T weight_log(T x) {
  const auto b = as_bits(x);
  const auto e = (b - 0x3f2aaaab) >> 23;
  const T t = from_bits(b - e * (1 << 23)) - 1.0f;
  T p = splat<T>(1.422383421e-01f);
  p = p * t - 1.528810930e-01f;
  p = p * t + 1.395095832e-01f;
  p = p * t - 1.644335834e-01f;
  p = p * t + 2.001433316e-01f;
  p = p * t - 2.500544456e-01f;
  p = p * t + 3.333313096e-01f;
  return to_float(e) * 0.693147180559945f + (t - 0.5f * t * t + t * t * t * p);
}

inline void add(float* p, int x, float v) { p[x] += v; }
inline void add(float* p, int x, Vf v) { store(p, x, load<Vf>(p, x) + v); }

// JAX's derivatives of max and min at a tie give each side one half.
inline float step_gt(float a, float b) { return a > b ? 1.0f : (a == b ? 0.5f : 0.0f); }
// d clip(v, tiny, 1) / dv as JAX takes it: 1 inside, one half at either bound (identical unit
// normals give exactly 1), 0 outside.
template <class T>
inline T clip_slope(T v) {
  const T one = splat<T>(1.0f), tiny = splat<T>(kDotTiny);
  return ((v > tiny) & (v < one)) ? one
                                  : (((v == tiny) | (v == one)) ? splat<T>(0.5f) : splat<T>(0.0f));
}
template <class T>
inline T sign(T a) {
  const T zero = splat<T>(0.0f);
  return a > zero ? splat<T>(1.0f) : (a < zero ? splat<T>(-1.0f) : zero);
}

// One tap on one output row: p = (y, x), q = (y + dy, x + dx) for x in [xa, xb); ch and ch0
// the tap's and the centre's channels in per-tap planes (``Taps::channel``).
struct Span1 {
  int y, dy, dx, xa, xb, ch, ch0;
  size_t rp(const Dims& d) const { return size_t(y) * d.pitch; }
  size_t rq(const Dims& d) const { return size_t(y + dy) * d.pitch + dx; }
};

// Gradient sinks of one thread: coefficient and p-feature planes (K and P planes of XLA's
// geometry, the outputs themselves; a thread writes only its own rows), and a band buffer of
// rows [band0, band0 + rows) for everything read at q: C + Cv + Q planes of ``band_plane()``.
struct Sinks {
  float* gcoef;
  float* gpf;
  float* band;
  int band0, rows;
  float* gsrow;  // Ks rows of ``pitch`` floats: the scalar coefficients' cotangents, per x
  static size_t band_plane(const Dims& d, int rows) { return size_t(rows) * d.pitch + 5 * 16; }
  float* at(const Dims& d, int plane_index, int y) const {
    return band + plane_index * band_plane(d, rows) + size_t(y - band0) * d.pitch;
  }
};

// A factor's first coefficient on row y (the next one ``coef_stride`` floats on), and where its
// cotangent goes: a plane's row, or the scalar's row.
inline const float* coef_row(const Factor& f, const Dims& d, const Frame& fr, int y) {
  return f.scalar ? fr.srow + size_t(f.coef) * d.pitch : d.p_row(fr.coef, f.coef, y);
}
inline float* gcoef_row(const Factor& f, const Dims& d, const Sinks& k, int y) {
  return f.scalar ? k.gsrow + size_t(f.coef) * d.pitch : d.p_row(k.gcoef, f.coef, y);
}
inline size_t coef_stride(const Factor& f, const Dims& d) {
  return f.scalar ? size_t(d.pitch) : d.hw();
}

// Row scratch of one thread.
struct Scratch {
  std::vector<float> L, S, G, acc, vacc, wacc, gfp;  // gfp: Q feature planes, then C of x
  explicit Scratch(const Dims& d)
      : L(d.W), S(d.W), G(d.W), acc(size_t(d.C) * d.pitch), vacc(size_t(d.Cv) * d.pitch),
        wacc(d.W), gfp(size_t(d.Q + d.C) * d.pitch) {}
};

// The taps dilated by the frame's step, and whether tap t reaches row y. A tap's channel in
// per-tap planes is the rank of its offset among the offsets of the taps and the centre in
// (dy, dx) order (jaxdenoise.filters.factors.tap_channels).
struct Taps {
  std::vector<int> dy, dx, channel;
  std::vector<float> logw;
  int centre = 0;
  Taps(ffi::Span<const int32_t> t, ffi::Span<const float> lw, int step) {
    std::vector<std::pair<int, int>> offsets = {{0, 0}};
    for (size_t i = 0; i < lw.size(); ++i) {
      dy.push_back(t[2 * i] * step);
      dx.push_back(t[2 * i + 1] * step);
      logw.push_back(lw[i]);
      offsets.emplace_back(t[2 * i], t[2 * i + 1]);
    }
    std::sort(offsets.begin(), offsets.end());
    offsets.erase(std::unique(offsets.begin(), offsets.end()), offsets.end());
    auto rank = [&](int a, int b) {
      return int(std::lower_bound(offsets.begin(), offsets.end(), std::make_pair(a, b)) -
                 offsets.begin());
    };
    for (size_t i = 0; i < lw.size(); ++i) channel.push_back(rank(t[2 * i], t[2 * i + 1]));
    centre = rank(0, 0);
  }
  size_t size() const { return logw.size(); }
  int reach_y() const { return reach(dy); }
  int reach_x() const { return reach(dx); }
  static int reach(const std::vector<int>& o) {
    int r = 0;
    for (int v : o) r = std::max(r, std::abs(v));
    return r;
  }
  // The tap's pixels on row y, or false when none is inside the image.
  bool span(const Dims& d, size_t t, int y, Span1* s) const {
    const int yq = y + dy[t];
    if (yq < 0 || yq >= d.H) return false;
    *s = Span1{y, dy[t], dx[t], std::max(0, -dx[t]), std::min(d.W, d.W - dx[t]), channel[t],
               centre};
    return s->xa < s->xb;
  }
};

// The reverse pass of one output row y of a frame.
struct Cotangents {
  const float *out, *vout, *wsum, *g, *gv;  // (H, W, C), (H, W, Cv), (H, W), like the outputs
};


// The row's normalised sums, channels last like the XLA path's (H, W, C) outputs (r0: the
// row's first pixel in those). CT, CVT as for ``backward_row_start``.
template <int CT = 0, int CVT = -1>
inline void finish_row(const Dims& d, size_t r0, const Scratch& sc, float* __restrict out,
                       float* __restrict vout, float* __restrict wsum) {
  const int W = d.W, P = d.pitch;
  const int C = CT > 0 ? CT : d.C, Cv = CVT >= 0 ? CVT : d.Cv;
  const float* __restrict wacc = sc.wacc.data();
  const float* __restrict acc = sc.acc.data();
  const float* __restrict vacc = sc.vacc.data();
#pragma omp simd
  for (int x = 0; x < W; ++x) {
    const float inv = 1.0f / wacc[x];
    wsum[r0 + x] = wacc[x];
    for (int c = 0; c < C; ++c) out[(r0 + x) * C + c] = acc[c * P + x] * inv;
    for (int c = 0; c < Cv; ++c) vout[(r0 + x) * Cv + c] = vacc[c * P + x] * inv * inv;
  }
}

// Row buffers of the reverse pass (planes of the row): g, gv, 1/W, g . out, gv . vout.
struct BwdRowBuffers {
  float *gp, *gvp, *inv_w, *g_out, *gv_vout;
};

// The row's buffers, and the centre tap's share (weight 1, no log-weight): only the image and
// variance cotangents. ``buf`` holds (C + Cv + 3) pitch floats. CT, CVT: the channel counts
// when known at compile time (the fused rows'), so that the loop over x vectorises; 0 and -1:
// read from ``d``.
template <int CT = 0, int CVT = -1>
inline BwdRowBuffers backward_row_start(const Dims& d, const Cotangents& ct, int y,
                                        std::vector<float>& buf, const Sinks& k) {
  const int W = d.W, P = d.pitch;
  const int C = CT > 0 ? CT : d.C, Cv = CVT >= 0 ? CVT : d.Cv;
  const size_t r0 = size_t(y) * W;
  float* __restrict gp = buf.data();
  float* __restrict gvp = gp + size_t(C) * P;
  float* __restrict inv_w = gvp + size_t(Cv) * P;
  float* __restrict g_out = inv_w + P;
  float* __restrict gv_vout = g_out + P;
  const float* __restrict wsum = ct.wsum;
  const float* __restrict g = ct.g;
  const float* __restrict out = ct.out;
  const float* __restrict gv = ct.gv;
  const float* __restrict vout = ct.vout;
#pragma omp simd
  for (int x = 0; x < W; ++x) {
    inv_w[x] = 1.0f / wsum[r0 + x];
    float go = 0.0f, gvo = 0.0f;
    for (int c = 0; c < C; ++c) {
      const float gc = g[(r0 + x) * C + c];
      gp[c * P + x] = gc;
      go += gc * out[(r0 + x) * C + c];
    }
    for (int c = 0; c < Cv; ++c) {
      const float gc = gv[(r0 + x) * Cv + c];
      gvp[c * P + x] = gc;
      gvo += gc * vout[(r0 + x) * Cv + c];
    }
    g_out[x] = go;
    gv_vout[x] = gvo;
  }
  for (int c = 0; c < C; ++c) {
    float* __restrict gx = k.at(d, c, y);
    for (int x = 0; x < W; ++x) gx[x] += gp[c * P + x] * inv_w[x];
  }
  for (int c = 0; c < Cv; ++c) {
    float* __restrict gvb = k.at(d, C + c, y);
    for (int x = 0; x < W; ++x) gvb[x] += gvp[c * P + x] * inv_w[x] * inv_w[x];
  }
  return BwdRowBuffers{gp, gvp, inv_w, g_out, gv_vout};
}

}  // namespace jaxdenoise
