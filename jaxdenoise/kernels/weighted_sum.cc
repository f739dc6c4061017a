// Fused CPU kernels of jaxdenoise.filters.core.weighted_sum, registered through the XLA FFI.
//
// For every pixel p and tap offset o (q = p + o, the offset dilated by the frame's step):
//
//   w(p, q) = exp(logw(o) + sum_f L_f(p, q)),   out(p) = sum_q w x_q / sum_q w,
//   vout(p) = sum_q w^2 v_q / (sum_q w)^2,
//
// the centre tap weighing exactly 1 and taps outside the image 0. The factors L_f are those of
// jaxdenoise/filters/factors.py (one code per formula; colour, albedo and roughness share the
// squared distance). Each output row is one pass over the taps: per tap the log-weights of the
// row's valid pixels are summed factor by factor into a row buffer (x innermost, every loop a
// vector loop over contiguous rows), exponentiated and accumulated; nothing per tap leaves the
// core's L1 cache. The reverse pass recomputes every weight (no per-tap residuals) and applies
//
//   d out / d x_q = w / W,            d out / d L = w (x_q - out) / W,
//   d vout / d v_q = w^2 / W^2,       d vout / d L = 2 (w^2 v_q / W^2 - vout w / W),
//
// then each factor's derivative; gradients at q go to a per-thread band buffer summed at the
// end, so threads never write the same memory. Rows are split over std::threads.
//
// Inputs are float32 planes: x (C, H, W), v (Cv, H, W), coef (K, H, W) (every coefficient as a
// plane), pf (P, H, W) p-only features, qf (Q, H, W) features read at p and q, step (int32),
// each with the same leading batch dimensions (vmap's broadcast_all).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <string>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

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
};

constexpr int kHeader = 8;       // C, Cv, K, P, Q, H, W, number of factors
constexpr int kFactorWidth = 6;  // code, first coefficient, q0, nq, q1, p0
constexpr float kVarEps = 1e-10f;
constexpr float kSvgfZEps = 1e-6f;
constexpr float kDotTiny = 1.8e-35f;
// Weights below e^kExpMin are 0: glibc's and most vector exps go scalar or denormal below
// about -88, and the object-id test needs an exact 0.
constexpr float kExpMin = -87.0f;

struct Factor {
  int code, coef, q0, nq, q1, p0;
};

struct Dims {
  int C, Cv, K, P, Q, H, W;
  size_t plane() const { return size_t(H) * W; }
};

struct Frame {
  const float *x, *v, *coef, *pf, *qf;
  int step;
};

struct Layout {
  Dims d;
  std::vector<Factor> factors;
};

Layout parse(ffi::Span<const int32_t> a) {
  Layout l;
  l.d = Dims{a[0], a[1], a[2], a[3], a[4], a[5], a[6]};
  for (int i = 0; i < a[7]; ++i) {
    const int32_t* f = a.begin() + kHeader + kFactorWidth * i;
    l.factors.push_back(Factor{f[0], f[1], f[2], f[3], f[4], f[5]});
  }
  return l;
}

inline float bits_to_float(int32_t i) { return __builtin_bit_cast(float, i); }
inline int32_t float_to_bits(float f) { return __builtin_bit_cast(int32_t, f); }

// exp(x) for x <= 0, 0 below kExpMin; Cody-Waite reduction and a degree-6 Taylor polynomial
// on |r| <= ln2/2 (relative error about 1.2e-7), branch-free so that loops vectorise.
inline float weight_exp(float x) {
  const float xc = std::max(x, kExpMin);
  const float n = std::floor(xc * 1.44269504088896341f + 0.5f);
  const float r = (xc - n * 0.693359375f) + n * 2.12194440e-4f;
  float p = 1.0f / 720.0f;
  p = p * r + 1.0f / 120.0f;
  p = p * r + 1.0f / 24.0f;
  p = p * r + 1.0f / 6.0f;
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  const float scale = bits_to_float((int32_t(n) + 127) << 23);
  return x > kExpMin ? p * scale : 0.0f;
}

// log(x) for normal positive x: x = m 2^e with m in [sqrt(1/2), sqrt(2)), log m = 2 atanh(s),
// s = (m - 1) / (m + 1), |s| <= 0.172, five terms (relative error below 1e-8).
inline float weight_log(float x) {
  const int32_t b = float_to_bits(x);
  int32_t e = ((b >> 23) & 0xff) - 127;
  float m = bits_to_float((b & 0x7fffff) | 0x3f800000);
  const bool big = m > 1.41421356f;
  m = big ? 0.5f * m : m;
  e = big ? e + 1 : e;
  const float s = (m - 1.0f) / (m + 1.0f);
  const float s2 = s * s;
  const float t = 1.0f + s2 * (1.0f / 3 + s2 * (1.0f / 5 + s2 * (1.0f / 7 + s2 * (1.0f / 9))));
  return float(e) * 0.693147180559945f + 2.0f * s * t;
}

// JAX's derivatives of max and min at a tie give each side one half.
inline float step_gt(float a, float b) { return a > b ? 1.0f : (a == b ? 0.5f : 0.0f); }
inline float sign(float a) { return a > 0.0f ? 1.0f : (a < 0.0f ? -1.0f : 0.0f); }

// One tap on one output row: p = (y, x), q = (y + dy, x + dx) for x in [xa, xb).
struct Span1 {
  int y, dy, dx, xa, xb;
  size_t rp(const Dims& d) const { return size_t(y) * d.W; }
  size_t rq(const Dims& d) const { return size_t(y + dy) * d.W + dx; }
};

// S[x] = sum over channels of (f_p - f_q)^2 (S indexed like the row: S[x] for x in [xa, xb)).
void sqdist(const Dims& d, const float* qf, int q0, int nq, const Span1& s, float* __restrict S) {
  const size_t pl = d.plane();
  for (int x = s.xa; x < s.xb; ++x) S[x] = 0.0f;
  for (int ch = 0; ch < nq; ++ch) {
    const float* __restrict fp = qf + (q0 + ch) * pl + s.rp(d);
    const float* __restrict fq = qf + (q0 + ch) * pl + s.rq(d);
    for (int x = s.xa; x < s.xb; ++x) {
      const float t = fp[x] - fq[x];
      S[x] += t * t;
    }
  }
}

void dot(const Dims& d, const float* qf, int q0, int nq, const Span1& s, float* __restrict S) {
  const size_t pl = d.plane();
  for (int x = s.xa; x < s.xb; ++x) S[x] = 0.0f;
  for (int ch = 0; ch < nq; ++ch) {
    const float* __restrict fp = qf + (q0 + ch) * pl + s.rp(d);
    const float* __restrict fq = qf + (q0 + ch) * pl + s.rq(d);
    for (int x = s.xa; x < s.xb; ++x) S[x] += fp[x] * fq[x];
  }
}

// L[x] += the factor's log-weight.
void add_logw(const Factor& f, const Dims& d, const Frame& fr, const Span1& s,
              float* __restrict L, float* __restrict S) {
  const size_t pl = d.plane(), rp = s.rp(d), rq = s.rq(d);
  const float* __restrict c = fr.coef + f.coef * pl + rp;
  const float* __restrict qp = fr.qf + f.q0 * pl + rp;
  const float* __restrict qq = fr.qf + f.q0 * pl + rq;
  const float oy = float(s.dy), ox = float(s.dx);
  switch (f.code) {
    case kSpatial: {
      const float r2 = oy * oy + ox * ox;
      for (int x = s.xa; x < s.xb; ++x) L[x] -= c[x] * r2;
      break;
    }
    case kSqDist:
      sqdist(d, fr.qf, f.q0, f.nq, s, S);
      for (int x = s.xa; x < s.xb; ++x) L[x] -= c[x] * S[x];
      break;
    case kColorVarUniform: {
      const float* __restrict c1 = c + pl;
      const float inv_n = 1.0f / f.nq;
      sqdist(d, fr.qf, f.q0, f.nq, s, S);
      for (int x = s.xa; x < s.xb; ++x) L[x] -= std::max(0.0f, S[x] * inv_n - c[x]) * c1[x];
      break;
    }
    case kColorVar: {
      const float* __restrict vp = fr.qf + f.q1 * pl + rp;
      const float* __restrict vq = fr.qf + f.q1 * pl + rq;
      const float inv_n = 1.0f / f.nq;
      sqdist(d, fr.qf, f.q0, f.nq, s, S);
      for (int x = s.xa; x < s.xb; ++x) {
        const float num = std::max(0.0f, S[x] * inv_n - (vp[x] + std::min(vp[x], vq[x])));
        L[x] -= num / (kVarEps + c[x] * (vp[x] + vq[x]));
      }
      break;
    }
    case kAbsDiff:
      for (int x = s.xa; x < s.xb; ++x) L[x] -= std::fabs(qp[x] - qq[x]) * c[x];
      break;
    case kNormal:
      dot(d, fr.qf, f.q0, f.nq, s, S);
      for (int x = s.xa; x < s.xb; ++x)
        L[x] += c[x] * weight_log(std::min(std::max(S[x], kDotTiny), 1.0f));
      break;
    case kDepthPlane: {
      const float* __restrict gy = fr.pf + f.p0 * pl + rp;
      const float* __restrict gx = gy + pl;
      for (int x = s.xa; x < s.xb; ++x) {
        const float t = qq[x] - qp[x] - oy * gy[x] - ox * gx[x];
        L[x] -= c[x] * t * t;
      }
      break;
    }
    case kDepthSvgf: {
      const float* __restrict gy = fr.pf + f.p0 * pl + rp;
      const float* __restrict gx = gy + pl;
      for (int x = s.xa; x < s.xb; ++x) {
        const float scale = c[x] * std::fabs(oy * gy[x] + ox * gx[x]) + kSvgfZEps;
        L[x] -= std::fabs(qp[x] - qq[x]) / scale;
      }
      break;
    }
    case kObjectId: {
      const float* __restrict lp = qp + pl;
      const float* __restrict lq = qq + pl;
      for (int x = s.xa; x < s.xb; ++x)
        L[x] = (qp[x] == qq[x] && lp[x] == lq[x]) ? L[x] : -INFINITY;
      break;
    }
  }
}

// Gradient sinks of one thread: coefficient and p-feature rows of the current output row
// (owned), and a band buffer of rows [band0, band0 + rows) for everything read at q.
struct Sinks {
  float* gcoef;  // (K, H, W) of the frame
  float* gpf;    // (P, H, W) of the frame
  float* band;   // (C + Cv + Q, rows, W): gx, gv, gqf
  int band0, rows;
  float* at(const Dims& d, int plane_index, int y) const {
    return band + (size_t(plane_index) * rows + (y - band0)) * d.W;
  }
};

// Pull the log-weight cotangent G of one factor back to its inputs.
void factor_bwd(const Factor& f, const Dims& d, const Frame& fr, const Span1& s,
                const float* __restrict G, float* __restrict S, const Sinks& k) {
  const size_t pl = d.plane(), rp = s.rp(d), rq = s.rq(d);
  const float* __restrict c = fr.coef + f.coef * pl + rp;
  float* __restrict gc = k.gcoef + f.coef * pl + rp;
  const float oy = float(s.dy), ox = float(s.dx);
  const int qbase = d.C + d.Cv;  // band planes of the q features
  // band rows at p (offset 0) and q (offset dx), per q-feature channel
  auto gqp = [&](int ch) { return k.at(d, qbase + ch, s.y); };
  auto gqq = [&](int ch) { return k.at(d, qbase + ch, s.y + s.dy) + s.dx; };
  switch (f.code) {
    case kSpatial: {
      const float r2 = oy * oy + ox * ox;
      for (int x = s.xa; x < s.xb; ++x) gc[x] -= G[x] * r2;
      break;
    }
    case kSqDist:
    case kColorVarUniform:
    case kColorVar: {
      // dL/dS (in S) and the coefficients' cotangents, then dS to the features.
      const float inv_n = 1.0f / f.nq;
      sqdist(d, fr.qf, f.q0, f.nq, s, S);
      if (f.code == kSqDist) {
        for (int x = s.xa; x < s.xb; ++x) {
          gc[x] -= G[x] * S[x];
          S[x] = -G[x] * c[x];
        }
      } else if (f.code == kColorVarUniform) {
        const float* __restrict c1 = c + pl;
        float* __restrict gc1 = gc + pl;
        for (int x = s.xa; x < s.xb; ++x) {
          const float m = S[x] * inv_n - c[x];
          const float h = step_gt(m, 0.0f);  // d max(0, m) / dm
          gc[x] += G[x] * c1[x] * h;
          gc1[x] -= G[x] * std::max(0.0f, m);
          S[x] = -G[x] * c1[x] * h * inv_n;
        }
      } else {
        const float* __restrict vp = fr.qf + f.q1 * pl + rp;
        const float* __restrict vq = fr.qf + f.q1 * pl + rq;
        float* __restrict gvp = k.at(d, qbase + f.q1, s.y);
        float* __restrict gvq = k.at(d, qbase + f.q1, s.y + s.dy) + s.dx;
        for (int x = s.xa; x < s.xb; ++x) {
          const float lo = std::min(vp[x], vq[x]);
          const float m = S[x] * inv_n - (vp[x] + lo);
          const float h = step_gt(m, 0.0f);
          const float num = std::max(0.0f, m);
          const float den = kVarEps + c[x] * (vp[x] + vq[x]);
          const float gnum = -G[x] / den;
          const float gden = G[x] * num / (den * den);
          const float gm = gnum * h;
          const float p_lo = step_gt(vq[x], vp[x]);  // d min(vp, vq) / d vp
          gc[x] += gden * (vp[x] + vq[x]);
          gvp[x] += gden * c[x] - gm * (1.0f + p_lo);
          gvq[x] += gden * c[x] - gm * (1.0f - p_lo);
          S[x] = gm * inv_n;
        }
      }
      for (int ch = 0; ch < f.nq; ++ch) {
        const float* __restrict fp = fr.qf + (f.q0 + ch) * pl + rp;
        const float* __restrict fq = fr.qf + (f.q0 + ch) * pl + rq;
        float* __restrict gp = gqp(f.q0 + ch);
        float* __restrict gq = gqq(f.q0 + ch);
        for (int x = s.xa; x < s.xb; ++x) {
          const float t = 2.0f * S[x] * (fp[x] - fq[x]);
          gp[x] += t;
          gq[x] -= t;
        }
      }
      break;
    }
    case kAbsDiff: {
      const float* __restrict qp = fr.qf + f.q0 * pl + rp;
      const float* __restrict qq = fr.qf + f.q0 * pl + rq;
      float* __restrict gp = gqp(f.q0);
      float* __restrict gq = gqq(f.q0);
      for (int x = s.xa; x < s.xb; ++x) {
        const float t = qp[x] - qq[x];
        gc[x] -= G[x] * std::fabs(t);
        const float u = -G[x] * c[x] * sign(t);
        gp[x] += u;
        gq[x] -= u;
      }
      break;
    }
    case kNormal: {
      dot(d, fr.qf, f.q0, f.nq, s, S);
      for (int x = s.xa; x < s.xb; ++x) {
        const float cl = std::min(std::max(S[x], kDotTiny), 1.0f);
        gc[x] += G[x] * weight_log(cl);
        // jnp.clip's derivative: 1 inside [tiny, 1], at either bound too.
        const float inside = (S[x] >= kDotTiny && S[x] <= 1.0f) ? 1.0f : 0.0f;
        S[x] = G[x] * c[x] / cl * inside;
      }
      for (int ch = 0; ch < f.nq; ++ch) {
        const float* __restrict fp = fr.qf + (f.q0 + ch) * pl + rp;
        const float* __restrict fq = fr.qf + (f.q0 + ch) * pl + rq;
        float* __restrict gp = gqp(f.q0 + ch);
        float* __restrict gq = gqq(f.q0 + ch);
        for (int x = s.xa; x < s.xb; ++x) {
          gp[x] += S[x] * fq[x];
          gq[x] += S[x] * fp[x];
        }
      }
      break;
    }
    case kDepthPlane:
    case kDepthSvgf: {
      const float* __restrict zp = fr.qf + f.q0 * pl + rp;
      const float* __restrict zq = fr.qf + f.q0 * pl + rq;
      const float* __restrict gy = fr.pf + f.p0 * pl + rp;
      const float* __restrict gx = gy + pl;
      float* __restrict ggy = k.gpf + f.p0 * pl + rp;
      float* __restrict ggx = ggy + pl;
      float* __restrict gzp = gqp(f.q0);
      float* __restrict gzq = gqq(f.q0);
      if (f.code == kDepthPlane) {
        for (int x = s.xa; x < s.xb; ++x) {
          const float t = zq[x] - zp[x] - oy * gy[x] - ox * gx[x];
          gc[x] -= G[x] * t * t;
          const float u = -2.0f * G[x] * c[x] * t;  // dL/dt
          gzq[x] += u;
          gzp[x] -= u;
          ggy[x] -= u * oy;
          ggx[x] -= u * ox;
        }
      } else {
        for (int x = s.xa; x < s.xb; ++x) {
          const float a = oy * gy[x] + ox * gx[x];
          const float scale = c[x] * std::fabs(a) + kSvgfZEps;
          const float e = zp[x] - zq[x];
          const float ge = -G[x] / scale * sign(e);
          const float gs = G[x] * std::fabs(e) / (scale * scale);
          gc[x] += gs * std::fabs(a);
          const float ga = gs * c[x] * sign(a);
          ggy[x] += ga * oy;
          ggx[x] += ga * ox;
          gzp[x] += ge;
          gzq[x] -= ge;
        }
      }
      break;
    }
    case kObjectId:
      break;  // a hard test: no gradient
  }
}

// Row scratch of one thread.
struct Scratch {
  std::vector<float> L, S, G, acc, vacc, wacc;
  explicit Scratch(const Dims& d)
      : L(d.W), S(d.W), G(d.W), acc(size_t(d.C) * d.W), vacc(size_t(d.Cv) * d.W), wacc(d.W) {}
};

// The taps dilated by the frame's step, and whether tap t reaches row y.
struct Taps {
  std::vector<int> dy, dx;
  std::vector<float> logw;
  Taps(ffi::Span<const int32_t> t, ffi::Span<const float> lw, int step) {
    for (size_t i = 0; i < lw.size(); ++i) {
      dy.push_back(t[2 * i] * step);
      dx.push_back(t[2 * i + 1] * step);
      logw.push_back(lw[i]);
    }
  }
  size_t size() const { return logw.size(); }
  int reach_y() const {
    int r = 0;
    for (int v : dy) r = std::max(r, std::abs(v));
    return r;
  }
  // The tap's pixels on row y, or false when none is inside the image.
  bool span(const Dims& d, size_t t, int y, Span1* s) const {
    const int yq = y + dy[t];
    if (yq < 0 || yq >= d.H) return false;
    *s = Span1{y, dy[t], dx[t], std::max(0, -dx[t]), std::min(d.W, d.W - dx[t])};
    return s->xa < s->xb;
  }
};

// Per tap: the row's log-weights, then the weights themselves (in L).
void row_weights(const Layout& l, const Frame& fr, const Taps& taps, size_t t, const Span1& s,
                 Scratch& sc) {
  float* __restrict L = sc.L.data();
  for (int x = s.xa; x < s.xb; ++x) L[x] = taps.logw[t];
  for (const Factor& f : l.factors) add_logw(f, l.d, fr, s, L, sc.S.data());
  for (int x = s.xa; x < s.xb; ++x) L[x] = weight_exp(L[x]);
}

void forward_row(const Layout& l, const Frame& fr, const Taps& taps, int y, float* out,
                 float* vout, float* wsum, Scratch& sc) {
  const Dims& d = l.d;
  const size_t pl = d.plane(), r0 = size_t(y) * d.W;
  const int W = d.W;
  float* __restrict wacc = sc.wacc.data();
  for (int x = 0; x < W; ++x) wacc[x] = 1.0f;
  for (int c = 0; c < d.C; ++c) std::memcpy(&sc.acc[c * W], fr.x + c * pl + r0, W * 4);
  for (int c = 0; c < d.Cv; ++c) std::memcpy(&sc.vacc[c * W], fr.v + c * pl + r0, W * 4);
  Span1 s;
  for (size_t t = 0; t < taps.size(); ++t) {
    if (!taps.span(d, t, y, &s)) continue;
    row_weights(l, fr, taps, t, s, sc);
    const float* __restrict w = sc.L.data();
    const size_t rq = s.rq(d);
    for (int x = s.xa; x < s.xb; ++x) wacc[x] += w[x];
    for (int c = 0; c < d.C; ++c) {
      float* __restrict a = &sc.acc[c * W];
      const float* __restrict xq = fr.x + c * pl + rq;
      for (int x = s.xa; x < s.xb; ++x) a[x] += w[x] * xq[x];
    }
    for (int c = 0; c < d.Cv; ++c) {
      float* __restrict a = &sc.vacc[c * W];
      const float* __restrict vq = fr.v + c * pl + rq;
      for (int x = s.xa; x < s.xb; ++x) a[x] += w[x] * w[x] * vq[x];
    }
  }
  // channels last, like the XLA path's (H, W, C) outputs
  for (int x = 0; x < W; ++x) {
    const float inv = 1.0f / wacc[x];
    wsum[r0 + x] = wacc[x];
    for (int c = 0; c < d.C; ++c) out[(r0 + x) * d.C + c] = sc.acc[c * W + x] * inv;
    for (int c = 0; c < d.Cv; ++c) vout[(r0 + x) * d.Cv + c] = sc.vacc[c * W + x] * inv * inv;
  }
}

int thread_count(int rows) {
  static const int configured = [] {
    const char* env = std::getenv("JAXDENOISE_KERNEL_THREADS");
    int n = env ? std::atoi(env) : int(std::thread::hardware_concurrency());
    return std::max(1, n);
  }();
  return std::max(1, std::min(configured, rows / 4));
}

// f(first, last, thread) over [0, n) in contiguous chunks, the calling thread taking the first.
template <class F>
void parallel_chunks(int n, int threads, F&& f) {
  const int chunk = (n + threads - 1) / threads;
  std::vector<std::thread> pool;
  for (int t = 1; t < threads && t * chunk < n; ++t)
    pool.emplace_back(f, t * chunk, std::min(n, (t + 1) * chunk), t);
  f(0, std::min(n, chunk), 0);
  for (auto& th : pool) th.join();
}

// Frame b's inputs: every buffer carries the same batch dimensions in front.
struct Inputs {
  const float *x, *v, *coef, *pf, *qf;
  const int32_t* step;
  size_t nx, nv, nc, np, nq, batch;
  Frame frame(size_t b) const {
    return Frame{x + b * nx, v + b * nv, coef + b * nc, pf + b * np, qf + b * nq, step[b]};
  }
};

ffi::Error check(const Layout& l, size_t x_count, size_t step_count, Inputs* in) {
  const Dims& d = l.d;
  const size_t frame = size_t(d.C) * d.plane();
  if (d.C <= 0 || d.H <= 0 || d.W <= 0 || x_count % frame != 0)
    return ffi::Error::InvalidArgument("weighted_sum kernel: image shape does not match layout");
  in->batch = x_count / frame;
  if (step_count != in->batch)
    return ffi::Error::InvalidArgument("weighted_sum kernel: one step per frame expected");
  in->nx = frame;
  in->nv = size_t(d.Cv) * d.plane();
  in->nc = size_t(d.K) * d.plane();
  in->np = size_t(d.P) * d.plane();
  in->nq = size_t(d.Q) * d.plane();
  return ffi::Error::Success();
}

using F32 = ffi::Buffer<ffi::F32>;
using R32 = ffi::ResultBuffer<ffi::F32>;

ffi::Error Forward(F32 x, F32 v, F32 coef, F32 pf, F32 qf, ffi::Buffer<ffi::S32> step,
                   ffi::Span<const int32_t> layout, ffi::Span<const int32_t> taps,
                   ffi::Span<const float> tap_logw, R32 out, R32 vout, R32 wsum) {
  const Layout l = parse(layout);
  Inputs in{x.typed_data(), v.typed_data(), coef.typed_data(), pf.typed_data(),
            qf.typed_data(), step.typed_data()};
  if (ffi::Error e = check(l, x.element_count(), step.element_count(), &in); e.failure())
    return e;
  const Dims& d = l.d;
  const int rows = int(in.batch) * d.H;
  parallel_chunks(rows, thread_count(rows), [&](int first, int last, int) {
    Scratch sc(d);
    for (int r = first; r < last; ++r) {
      const size_t b = r / d.H;
      const Frame fr = in.frame(b);
      const Taps tp(taps, tap_logw, fr.step);
      forward_row(l, fr, tp, r % d.H, out->typed_data() + b * in.nx,
                  vout->typed_data() + b * in.nv, wsum->typed_data() + b * d.plane(), sc);
    }
  });
  return ffi::Error::Success();
}

// The reverse pass of one output row y of a frame.
struct Cotangents {
  const float *out, *vout, *wsum, *g, *gv;  // (H, W, C), (H, W, Cv), (H, W), like the outputs
};

void backward_row(const Layout& l, const Frame& fr, const Taps& taps, const Cotangents& ct,
                  int y, Scratch& sc, std::vector<float>& rows, const Sinks& k) {
  const Dims& d = l.d;
  const int W = d.W, C = d.C, Cv = d.Cv;
  const size_t pl = d.plane(), r0 = size_t(y) * W;
  // Row buffers (planes): g, gv, 1/W, g . out, gv . vout.
  float* __restrict gp = rows.data();
  float* __restrict gvp = gp + size_t(C) * W;
  float* __restrict inv_w = gvp + size_t(Cv) * W;
  float* __restrict g_out = inv_w + W;
  float* __restrict gv_vout = g_out + W;
  for (int x = 0; x < W; ++x) {
    inv_w[x] = 1.0f / ct.wsum[r0 + x];
    float go = 0.0f, gvo = 0.0f;
    for (int c = 0; c < C; ++c) {
      const float gc = ct.g[(r0 + x) * C + c];
      gp[c * W + x] = gc;
      go += gc * ct.out[(r0 + x) * C + c];
    }
    for (int c = 0; c < Cv; ++c) {
      const float gc = ct.gv[(r0 + x) * Cv + c];
      gvp[c * W + x] = gc;
      gvo += gc * ct.vout[(r0 + x) * Cv + c];
    }
    g_out[x] = go;
    gv_vout[x] = gvo;
  }
  // The centre tap (weight 1, no log-weight): only the image and variance gradients.
  for (int c = 0; c < C; ++c) {
    float* __restrict gx = k.at(d, c, y);
    for (int x = 0; x < W; ++x) gx[x] += gp[c * W + x] * inv_w[x];
  }
  for (int c = 0; c < Cv; ++c) {
    float* __restrict gv = k.at(d, C + c, y);
    for (int x = 0; x < W; ++x) gv[x] += gvp[c * W + x] * inv_w[x] * inv_w[x];
  }
  Span1 s;
  float* __restrict G = sc.G.data();
  float* __restrict a = sc.L.data();
  for (size_t t = 0; t < taps.size(); ++t) {
    if (!taps.span(d, t, y, &s)) continue;
    row_weights(l, fr, taps, t, s, sc);  // a = w, then w / W
    const size_t rq = s.rq(d);
    for (int x = s.xa; x < s.xb; ++x) {
      a[x] *= inv_w[x];
      G[x] = -g_out[x];
    }
    for (int c = 0; c < C; ++c) {
      const float* __restrict xq = fr.x + c * pl + rq;
      const float* __restrict gc = gp + c * W;
      float* __restrict gx = k.at(d, c, y + s.dy) + s.dx;
      for (int x = s.xa; x < s.xb; ++x) {
        G[x] += gc[x] * xq[x];
        gx[x] += gc[x] * a[x];
      }
    }
    for (int x = s.xa; x < s.xb; ++x) G[x] *= a[x];
    if (Cv > 0) {
      float* __restrict S = sc.S.data();
      for (int x = s.xa; x < s.xb; ++x) S[x] = 0.0f;
      for (int c = 0; c < Cv; ++c) {
        const float* __restrict vq = fr.v + c * pl + rq;
        const float* __restrict gc = gvp + c * W;
        float* __restrict gv = k.at(d, C + c, y + s.dy) + s.dx;
        for (int x = s.xa; x < s.xb; ++x) {
          S[x] += gc[x] * vq[x];
          gv[x] += gc[x] * a[x] * a[x];
        }
      }
      for (int x = s.xa; x < s.xb; ++x)
        G[x] += 2.0f * (a[x] * a[x] * S[x] - gv_vout[x] * a[x]);
    }
    for (const Factor& f : l.factors) factor_bwd(f, d, fr, s, G, sc.S.data(), k);
  }
}

ffi::Error Backward(F32 x, F32 v, F32 coef, F32 pf, F32 qf, ffi::Buffer<ffi::S32> step,
                    F32 out, F32 vout, F32 wsum, F32 g, F32 gv,
                    ffi::Span<const int32_t> layout, ffi::Span<const int32_t> taps,
                    ffi::Span<const float> tap_logw, R32 gx, R32 gvar, R32 gcoef, R32 gpf,
                    R32 gqf) {
  const Layout l = parse(layout);
  Inputs in{x.typed_data(), v.typed_data(), coef.typed_data(), pf.typed_data(),
            qf.typed_data(), step.typed_data()};
  if (ffi::Error e = check(l, x.element_count(), step.element_count(), &in); e.failure())
    return e;
  const Dims& d = l.d;
  const size_t pl = d.plane();
  const int band_planes = d.C + d.Cv + d.Q;
  std::fill_n(gx->typed_data(), gx->element_count(), 0.0f);
  std::fill_n(gvar->typed_data(), gvar->element_count(), 0.0f);
  std::fill_n(gcoef->typed_data(), gcoef->element_count(), 0.0f);
  std::fill_n(gpf->typed_data(), gpf->element_count(), 0.0f);
  std::fill_n(gqf->typed_data(), gqf->element_count(), 0.0f);
  for (size_t b = 0; b < in.batch; ++b) {
    const Frame fr = in.frame(b);
    const Taps tp(taps, tap_logw, fr.step);
    const int reach = tp.reach_y();
    const Cotangents ct{out.typed_data() + b * in.nx, vout.typed_data() + b * in.nv,
                        wsum.typed_data() + b * pl, g.typed_data() + b * in.nx,
                        gv.typed_data() + b * in.nv};
    const int threads = thread_count(d.H);
    std::vector<std::vector<float>> bands(threads);
    std::vector<int> band0(threads), band_rows(threads);
    float* gcoef_b = gcoef->typed_data() + b * in.nc;
    float* gpf_b = gpf->typed_data() + b * in.np;
    parallel_chunks(d.H, threads, [&](int first, int last, int t) {
      band0[t] = first - reach;
      band_rows[t] = last - first + 2 * reach;
      bands[t].assign(size_t(band_planes) * band_rows[t] * d.W, 0.0f);
      const Sinks k{gcoef_b, gpf_b, bands[t].data(), band0[t], band_rows[t]};
      Scratch sc(d);
      std::vector<float> rows(size_t(d.C + d.Cv + 3) * d.W);
      for (int y = first; y < last; ++y) backward_row(l, fr, tp, ct, y, sc, rows, k);
    });
    // Sum the bands into the planes (rows outside the image got no contribution).
    float* dst[3] = {gx->typed_data() + b * in.nx, gvar->typed_data() + b * in.nv,
                     gqf->typed_data() + b * in.nq};
    for (int t = 0; t < threads; ++t) {
      if (bands[t].empty()) continue;
      for (int p = 0; p < band_planes; ++p) {
        float* plane = p < d.C ? dst[0] + p * pl
                     : p < d.C + d.Cv ? dst[1] + (p - d.C) * pl
                     : dst[2] + (p - d.C - d.Cv) * pl;
        for (int r = 0; r < band_rows[t]; ++r) {
          const int y = band0[t] + r;
          if (y < 0 || y >= d.H) continue;
          const float* __restrict src = &bands[t][(size_t(p) * band_rows[t] + r) * d.W];
          float* __restrict row = plane + size_t(y) * d.W;
          for (int xx = 0; xx < d.W; ++xx) row[xx] += src[xx];
        }
      }
    }
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxdenoiseWeightedSumFwd, Forward,
                              ffi::Ffi::Bind()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Attr<ffi::Span<const int32_t>>("layout")
                                  .Attr<ffi::Span<const int32_t>>("taps")
                                  .Attr<ffi::Span<const float>>("tap_logw")
                                  .Ret<F32>()
                                  .Ret<F32>()
                                  .Ret<F32>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxdenoiseWeightedSumBwd, Backward,
                              ffi::Ffi::Bind()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Attr<ffi::Span<const int32_t>>("layout")
                                  .Attr<ffi::Span<const int32_t>>("taps")
                                  .Attr<ffi::Span<const float>>("tap_logw")
                                  .Ret<F32>()
                                  .Ret<F32>()
                                  .Ret<F32>()
                                  .Ret<F32>()
                                  .Ret<F32>());
