// Fused rows for the most common factor lists: every factor's log-weight, the weight and its
// sums in one loop over x per tap (the generic rows of weighted_sum.cc take one loop per
// factor through a row buffer). One template per list, instantiated in ``fused_table``; the
// formulas are those of add_logw / factor_bwd, one struct per factor. A factor's Grads says
// whether its reverse pass writes its features' cotangents (``Layout::feat_grad``); ``Full``
// is the struct with them, whose forward pass is the same.
#pragma once

#include <utility>

#include "common.h"

namespace jaxdenoise {

// One factor's rows at one tap of one output row (p-side rows start at the row, q-side rows
// at the tap's offset), and for the reverse pass the rows its cotangents go to.
struct TapRow {
  const float *c, *p[3], *q[3], *gy, *gx, *zt, *zc;
  float oy, ox;
  float *gc, *gp[3], *gq[3], *ggy, *ggx, *gzt, *gzc;
};

inline TapRow tap_row(const Factor& f, const Dims& d, const Frame& fr, const Span1& s,
                      const Sinks* k, float* gfp) {
  const size_t pl = d.plane(), rp = s.rp(d), rq = s.rq(d);
  TapRow t{};
  t.c = coef_row(f, d, fr, s.y);
  const float* feats = f.feats(fr.x, fr.qf);
  for (int ch = 0; ch < std::min(f.nq, 3); ++ch) {
    t.p[ch] = feats + (f.q0 + ch) * pl + rp;
    t.q[ch] = feats + (f.q0 + ch) * pl + rq;
  }
  t.gy = d.p_row(fr.pf, f.p0, s.y);
  t.gx = d.p_row(fr.pf, f.p0 + 1, s.y);
  t.zt = d.p_row(fr.pf, f.p0 + s.ch, s.y);
  t.zc = d.p_row(fr.pf, f.p0 + s.ch0, s.y);
  t.oy = float(s.dy);
  t.ox = float(s.dx);
  if (k) {
    t.gc = gcoef_row(f, d, *k, s.y);
    // p side: the row's own buffer (Q feature planes, then x's)
    const int prow = f.from_x ? d.Q + f.q0 : f.q0;
    for (int ch = 0; ch < std::min(f.nq, 3); ++ch) {
      t.gp[ch] = gfp + size_t(prow + ch) * d.pitch;
      t.gq[ch] = k->at(d, f.band0(d.C, d.Cv) + ch, s.y + s.dy) + s.dx;
    }
    t.ggy = d.p_row(k->gpf, f.p0, s.y);
    t.ggx = d.p_row(k->gpf, f.p0 + 1, s.y);
    t.gzt = d.p_row(k->gpf, f.p0 + s.ch, s.y);
    t.gzc = d.p_row(k->gpf, f.p0 + s.ch0, s.y);
  }
  return t;
}

// Each factor's State holds what its log-weight computed and its reverse pass reuses: the
// reverse pass writes cotangents through pointers that could alias the features, so the
// compiler would otherwise reload them and recompute (a log, for the normals).
struct Spatial {
  static constexpr int code = kSpatial, nq = 0;
  static constexpr bool grads = true;
  using Full = Spatial;
  struct State {};
  static float logw(const TapRow& t, int x, State&) {
    return -t.c[x] * (t.oy * t.oy + t.ox * t.ox);
  }
  static void bwd(const TapRow& t, int x, float G, const State&) {
    t.gc[x] -= G * (t.oy * t.oy + t.ox * t.ox);
  }
};

template <int N, bool Grads = true>
struct SqDist {
  static constexpr int code = kSqDist, nq = N;
  static constexpr bool grads = Grads;
  using Full = SqDist<N>;
  struct State {
    float d[N], sq;
  };
  static float logw(const TapRow& t, int x, State& s) {
    s.sq = 0.0f;
    for (int ch = 0; ch < N; ++ch) {
      s.d[ch] = t.p[ch][x] - t.q[ch][x];
      s.sq += s.d[ch] * s.d[ch];
    }
    return -t.c[x] * s.sq;
  }
  static void bwd(const TapRow& t, int x, float G, const State& s) {
    t.gc[x] -= G * s.sq;
    if constexpr (!grads) return;
    const float u = -2.0f * G * t.c[x];
    for (int ch = 0; ch < N; ++ch) {
      t.gp[ch][x] += u * s.d[ch];
      t.gq[ch][x] -= u * s.d[ch];
    }
  }
};

template <int N, bool Grads = true>
struct Normal {
  static constexpr int code = kNormal, nq = N;
  static constexpr bool grads = Grads;
  using Full = Normal<N>;
  struct State {
    float p[N], q[N], v, cl, lg;
  };
  static float clip(float v) { return std::min(std::max(v, kDotTiny), 1.0f); }
  static float logw(const TapRow& t, int x, State& s) {
    s.v = 0.0f;
    for (int ch = 0; ch < N; ++ch) {
      s.p[ch] = t.p[ch][x];
      s.q[ch] = t.q[ch][x];
      s.v += s.p[ch] * s.q[ch];
    }
    s.cl = clip(s.v);
    s.lg = weight_log(s.cl);
    return t.c[x] * s.lg;
  }
  static void bwd(const TapRow& t, int x, float G, const State& s) {
    t.gc[x] += G * s.lg;
    if constexpr (!grads) return;
    // slope / cl first: below the clip 0 / 1.8e-35 is 0, where G c / cl could overflow (a NaN)
    const float u = G * t.c[x] * (clip_slope(s.v) / s.cl);
    for (int ch = 0; ch < N; ++ch) {
      t.gp[ch][x] += u * s.q[ch];
      t.gq[ch][x] += u * s.p[ch];
    }
  }
};

template <bool Grads = true>
struct DepthPlane {
  static constexpr int code = kDepthPlane, nq = 1;
  static constexpr bool grads = Grads;
  using Full = DepthPlane<>;
  struct State {
    float d;
  };
  static float logw(const TapRow& t, int x, State& s) {
    s.d = t.q[0][x] - t.p[0][x] - t.oy * t.gy[x] - t.ox * t.gx[x];
    return -t.c[x] * s.d * s.d;
  }
  static void bwd(const TapRow& t, int x, float G, const State& s) {
    t.gc[x] -= G * s.d * s.d;
    if constexpr (!grads) return;
    const float u = -2.0f * G * t.c[x] * s.d;
    t.gq[0][x] += u;
    t.gp[0][x] -= u;
    t.ggy[x] -= u * t.oy;
    t.ggx[x] -= u * t.ox;
  }
};

template <bool Grads = true>
struct DepthSvgf {
  static constexpr int code = kDepthSvgf, nq = 1;
  static constexpr bool grads = Grads;
  using Full = DepthSvgf<>;
  struct State {
    float a, scale, e;
  };
  static float logw(const TapRow& t, int x, State& s) {
    s.a = t.oy * t.gy[x] + t.ox * t.gx[x];
    s.scale = t.c[x] * std::fabs(s.a) + kSvgfZEps;
    s.e = t.p[0][x] - t.q[0][x];
    return -std::fabs(s.e) / s.scale;
  }
  static void bwd(const TapRow& t, int x, float G, const State& s) {
    const float ge = -G / s.scale * sign(s.e);
    const float gs = G * std::fabs(s.e) / (s.scale * s.scale);
    t.gc[x] += gs * std::fabs(s.a);
    if constexpr (!grads) return;
    const float ga = gs * t.c[x] * sign(s.a);
    t.ggy[x] += ga * t.oy;
    t.ggx[x] += ga * t.ox;
    t.gp[0][x] += ge;
    t.gq[0][x] -= ge;
  }
};

struct AbsDiff {
  static constexpr int code = kAbsDiff, nq = 1;
  static constexpr bool grads = true;
  using Full = AbsDiff;
  struct State {
    float d;
  };
  static float logw(const TapRow& t, int x, State& s) {
    s.d = t.p[0][x] - t.q[0][x];
    return -std::fabs(s.d) * t.c[x];
  }
  static void bwd(const TapRow& t, int x, float G, const State& s) {
    t.gc[x] -= G * std::fabs(s.d);
    const float u = -G * t.c[x] * sign(s.d);
    t.gp[0][x] += u;
    t.gq[0][x] -= u;
  }
};

struct ObjectId {
  static constexpr int code = kObjectId, nq = 2;
  static constexpr bool grads = true;
  using Full = ObjectId;
  struct State {};
  static float logw(const TapRow& t, int x, State&) {
    return (t.p[0][x] == t.q[0][x] && t.p[1][x] == t.q[1][x]) ? 0.0f : -INFINITY;
  }
  static void bwd(const TapRow&, int, float, const State&) {}
};

struct TapLogit {
  static constexpr int code = kTapLogit, nq = 0;
  static constexpr bool grads = true;
  using Full = TapLogit;
  struct State {};
  static float logw(const TapRow& t, int x, State&) { return t.zt[x] - t.zc[x]; }
  static void bwd(const TapRow& t, int x, float G, const State&) {
    t.gzt[x] += G;
    t.gzc[x] -= G;
  }
};

// The factors' log-weights summed in turn, each keeping its State; ``k(L)`` then gives the
// log-weight's cotangent G, and on the way back each factor's reverse pass (with ``Reverse``)
// pulls G back with its State. A recursion rather than a tuple of States: gcc 12 fails on a
// tuple inside a simd loop.
template <bool Reverse, class... Fs>
struct Chain;

template <bool Reverse>
struct Chain<Reverse> {
  template <class K>
  [[gnu::always_inline]] static float run(const TapRow*, int, float L, K& k) {
    return k(L);
  }
};

template <bool Reverse, class F, class... Rest>
struct Chain<Reverse, F, Rest...> {
  template <class K>
  [[gnu::always_inline]] static float run(const TapRow* rows, int x, float L, K& k) {
    typename F::State s;
    L += F::logw(rows[0], x, s);
    const float G = Chain<Reverse, Rest...>::run(rows + 1, x, L, k);
    if constexpr (Reverse) F::bwd(rows[0], x, G, s);
    return G;
  }
};

// Accumulators of one output row: (C + 1 + Cv) rows of sc.
template <int C, int CV>
struct RowAcc {
  float* a[C];
  float* v[CV > 0 ? CV : 1];
  float* w;
  RowAcc(Scratch& sc, int pitch) {
    for (int c = 0; c < C; ++c) a[c] = &sc.acc[size_t(c) * pitch];
    for (int c = 0; c < CV; ++c) v[c] = &sc.vacc[size_t(c) * pitch];
    w = sc.wacc.data();
  }
};

// Runs f(x, live) for x in [xa, xb) in blocks of kLanes pixels, each one vector iteration, and
// no scalar tail: the span's last kLanes pixels run as one more block whose lanes that an
// earlier block ran are dead (f gives them weight 0), so every read stays inside the span. A
// scalar tail runs the whole weight chain (a log and an exp) one pixel at a time: up to 15 of
// them per tap and row cost as much as a third of the vector work on 512-pixel rows. Spans
// shorter than a block run as one plain loop.
constexpr int kLanes = 16;

template <class F>
[[gnu::always_inline]] inline void for_lanes(int xa, int xb, F&& f) {
  if (xb - xa < kLanes) {
#pragma omp simd
    for (int x = xa; x < xb; ++x) f(x, true);
    return;
  }
  int x0 = xa;
  for (; x0 + kLanes <= xb; x0 += kLanes) {
#pragma omp simd
    for (int i = 0; i < kLanes; ++i) f(x0 + i, true);
  }
  if (x0 < xb) {
    const int first = xb - kLanes;
#pragma omp simd
    for (int i = 0; i < kLanes; ++i) f(first + i, first + i >= x0);
  }
}

template <int C, int CV, class... Fs>
inline void tap_forward(const TapRow* rows, float lw0, const float* const* xq,
                        const float* const* vq, const RowAcc<C, CV>& acc, int xa, int xb) {
  float* const* a = acc.a;
  float* const* va = acc.v;
  float* w_acc = acc.w;
  for_lanes(xa, xb, [&](int x, bool live) __attribute__((always_inline)) {
    auto accumulate = [&](float L) __attribute__((always_inline)) {
      const float w = weight_exp(live ? L : -INFINITY);
      w_acc[x] += w;
      for (int c = 0; c < C; ++c) a[c][x] += w * xq[c][x];
      for (int c = 0; c < CV; ++c) va[c][x] += w * w * vq[c][x];
      return 0.0f;
    };
    Chain<false, Fs...>::run(rows, x, lw0, accumulate);
  });
}

template <int C, int CV, class... Fs>
void fused_forward_row(const Layout& l, const Frame& fr, const Taps& taps, int y, float* out,
                       float* vout, float* wsum, Scratch& sc) {
  constexpr int NF = sizeof...(Fs);
  const Dims& d = l.d;
  const size_t pl = d.plane(), rp = size_t(y) * d.pitch;
  const RowAcc<C, CV> acc(sc, d.pitch);
  for (int x = 0; x < d.W; ++x) acc.w[x] = 1.0f;
  for (int c = 0; c < C; ++c) std::copy_n(fr.x + c * pl + rp, d.W, acc.a[c]);
  for (int c = 0; c < CV; ++c) std::copy_n(fr.v + c * pl + rp, d.W, acc.v[c]);
  Span1 s;
  TapRow rows[NF];
  const float* xq[C];
  const float* vq[CV > 0 ? CV : 1];
  for (size_t t = 0; t < taps.size(); ++t) {
    if (!taps.span(d, t, y, &s)) continue;
    for (int i = 0; i < NF; ++i) rows[i] = tap_row(l.factors[i], d, fr, s, nullptr, nullptr);
    for (int c = 0; c < C; ++c) xq[c] = fr.x + c * pl + s.rq(d);
    for (int c = 0; c < CV; ++c) vq[c] = fr.v + c * pl + s.rq(d);
    tap_forward<C, CV, Fs...>(rows, taps.logw[t], xq, vq, acc, s.xa, s.xb);
  }
  finish_row<C, CV>(d, size_t(y) * d.W, sc, out, vout, wsum);
}

template <int C, int CV, bool GX, class... Fs>
inline void tap_backward(const TapRow* rows, float lw0, const float* const* xq,
                         const float* const* vq, float* const* gxq, float* const* gvq,
                         const float* const* gp, const float* const* gvp, const float* inv_w,
                         const float* g_out, const float* gv_vout, int xa, int xb) {
#pragma omp simd
  for (int x = xa; x < xb; ++x) {
    auto cotangent = [&](float L) {
      const float a = weight_exp(L) * inv_w[x];
      float G = -g_out[x];
      for (int c = 0; c < C; ++c) {
        G += gp[c][x] * xq[c][x];
        if constexpr (GX) gxq[c][x] += gp[c][x] * a;
      }
      G *= a;
      if (CV > 0) {
        float sv = 0.0f;
        for (int c = 0; c < CV; ++c) {
          sv += gvp[c][x] * vq[c][x];
          if constexpr (GX) gvq[c][x] += gvp[c][x] * a * a;
        }
        G += 2.0f * (a * a * sv - gv_vout[x] * a);
      }
      return G;
    };
    Chain<true, Fs...>::run(rows, x, lw0, cotangent);
  }
}

template <int C, int CV, bool GX, class... Fs>
void fused_backward_row(const Layout& l, const Frame& fr, const Taps& taps,
                        const Cotangents& ct, int y, Scratch& sc, std::vector<float>& buf,
                        const Sinks& k) {
  constexpr int NF = sizeof...(Fs);
  const Dims& d = l.d;
  const int W = d.W;
  const size_t pl = d.plane();
  const BwdRowBuffers rb = backward_row_start<C, CV>(d, ct, y, buf, k);
  float* gfp = sc.gfp.data();  // p-side cotangents of this row: features, then x, (Q + C, W)
  // the rows written here (and added to the bands below): the features some factor writes, x
  auto written = [&](int q) { return q >= d.Q || l.writes_q[q]; };
  for (int q = 0; q < d.Q + C; ++q)
    if (written(q)) std::fill_n(gfp + size_t(q) * d.pitch, W, 0.0f);
  const float* gp[C];
  const float* gvp[CV > 0 ? CV : 1];
  for (int c = 0; c < C; ++c) gp[c] = rb.gp + size_t(c) * d.pitch;
  for (int c = 0; c < CV; ++c) gvp[c] = rb.gvp + size_t(c) * d.pitch;
  Span1 s;
  TapRow rows[NF];
  const float* xq[C];
  const float* vq[CV > 0 ? CV : 1];
  float* gxq[C];
  float* gvq[CV > 0 ? CV : 1];
  for (size_t t = 0; t < taps.size(); ++t) {
    if (!taps.span(d, t, y, &s)) continue;
    for (int i = 0; i < NF; ++i) rows[i] = tap_row(l.factors[i], d, fr, s, &k, gfp);
    for (int c = 0; c < C; ++c) {
      xq[c] = fr.x + c * pl + s.rq(d);
      gxq[c] = k.at(d, c, y + s.dy) + s.dx;
    }
    for (int c = 0; c < CV; ++c) {
      vq[c] = fr.v + c * pl + s.rq(d);
      gvq[c] = k.at(d, C + c, y + s.dy) + s.dx;
    }
    tap_backward<C, CV, GX, Fs...>(rows, taps.logw[t], xq, vq, gxq, gvq, gp, gvp, rb.inv_w,
                                   rb.g_out, rb.gv_vout, s.xa, s.xb);
  }
  for (int q = 0; q < d.Q + C; ++q) {
    if (!written(q)) continue;
    float* dst = k.at(d, q < d.Q ? C + CV + q : q - d.Q, y);
    const float* src = gfp + size_t(q) * d.pitch;
    for (int x = 0; x < W; ++x) dst[x] += src[x];
  }
}

using ForwardRow = void (*)(const Layout&, const Frame&, const Taps&, int, float*, float*,
                            float*, Scratch&);
using BackwardRow = void (*)(const Layout&, const Frame&, const Taps&, const Cotangents&, int,
                             Scratch&, std::vector<float>&, const Sinks&);

// One entry of the table: the factors (code, q channels, whether the reverse pass writes their
// features' cotangents) in the rows' order, and whether it writes the image's and variance's.
struct FusedRows {
  struct Entry {
    int code, nq;
    bool grads;
  };
  std::vector<Entry> factors;
  int C, Cv;
  bool gx;
  ForwardRow fwd;
  BackwardRow bwd;
};

template <int C, int CV, bool GX, class... Fs>
FusedRows fused() {
  return FusedRows{{{Fs::code, Fs::nq, Fs::grads}...}, C, CV, GX,
                   &fused_forward_row<C, CV, typename Fs::Full...>,
                   &fused_backward_row<C, CV, GX, Fs...>};
}

// The instantiated lists: joint bilateral (spatial, colour, normal, depth), bilateral, the
// Gaussian's passes, a-trous (colour, normal, depth) and SVGF's spatial filter (luminance,
// normal, SVGF depth), the last two with and without the object-id test, and KPCN's
// predicted kernels (tap logits, with and without the squared distances of normal, depth and
// log luminance; the guided kernels on 3 channels, and on 6 where KPCN filters the light
// demodulated and as rendered together). The reverse passes that skip cotangents come first
// (``find_fused`` takes the first entry that writes all a call needs): guides left
// undifferentiated (normal and depth) and, for the joint bilateral and KPCN, the image too
// (fitting and training differentiate the parameters and network outputs alone).
inline const std::vector<FusedRows>& fused_table() {
  using N3 = Normal<3, false>;
  using Zp = DepthPlane<false>;
  using Zs = DepthSvgf<false>;
  using F3 = SqDist<3, false>;
  using F1 = SqDist<1, false>;
  static const std::vector<FusedRows> table = {
      fused<3, 0, false, Spatial, F3, N3, Zp>(),
      fused<3, 0, true, Spatial, SqDist<3>, N3, Zp>(),
      fused<3, 0, true, Spatial, SqDist<3>, Normal<3>, DepthPlane<>>(),
      fused<3, 0, true, Spatial, SqDist<3>>(),
      fused<3, 0, true, Spatial>(),
      fused<3, 0, true, SqDist<3>, N3, Zp>(),
      fused<3, 0, true, SqDist<3>, Normal<3>, DepthPlane<>>(),
      fused<3, 0, true, SqDist<3>, N3, Zp, ObjectId>(),
      fused<3, 0, true, SqDist<3>, Normal<3>, DepthPlane<>, ObjectId>(),
      fused<3, 1, true, AbsDiff, N3, Zs>(),
      fused<3, 1, true, AbsDiff, Normal<3>, DepthSvgf<>>(),
      fused<3, 1, true, AbsDiff, N3, Zs, ObjectId>(),
      fused<3, 1, true, AbsDiff, Normal<3>, DepthSvgf<>, ObjectId>(),
      fused<3, 0, false, TapLogit>(),
      fused<3, 0, true, TapLogit>(),
      fused<3, 0, false, TapLogit, F3, F1, F1>(),
      fused<3, 0, true, TapLogit, SqDist<3>, SqDist<1>, SqDist<1>>(),
      fused<6, 0, false, TapLogit, F3, F1, F1>(),
      fused<6, 0, true, TapLogit, SqDist<3>, SqDist<1>, SqDist<1>>(),
  };
  return table;
}

// The first entry of the table whose factor list is the plan's in some order (the log-weights
// are summed, so order does not matter; callers that pass parameters as a dict through jit get
// them sorted by name) and, for the reverse pass, that writes every cotangent the plan asks
// for; ``*ordered`` is set to the plan's layout with its factors in the entry's order. nullptr
// when no entry fits.
inline const FusedRows* find_fused(const Layout& l, bool reverse, Layout* ordered) {
  const size_t n = l.factors.size();
  for (const FusedRows& f : fused_table()) {
    if (f.C != l.d.C || f.Cv != l.d.Cv || f.factors.size() != n) continue;
    if (reverse && !f.gx && (l.grad_x || l.grad_v)) continue;
    std::vector<bool> used(n, false);
    Layout o = l;
    o.factors.clear();
    o.feat_grad.clear();
    for (const FusedRows::Entry& e : f.factors) {
      for (size_t j = 0; j < n; ++j) {
        const Factor& g = l.factors[j];
        const bool fits = g.code == e.code && (g.nq == e.nq || e.code == kSpatial) &&
                          (!reverse || e.grads || !l.feat_grad[j]);
        if (!used[j] && fits) {
          used[j] = true;
          o.factors.push_back(g);
          o.feat_grad.push_back(l.feat_grad[j]);
          break;
        }
      }
    }
    if (o.factors.size() == n) {
      *ordered = std::move(o);
      return &f;
    }
  }
  return nullptr;
}

}  // namespace jaxdenoise
