// The factors of the fused rows (fused.h), one struct each: what it reads at p and at q, its
// log-weight and its reverse pass, as templates over one pixel (a float) or a block of pixels
// (a Vf). The formulas are those of add_logw / factor_bwd in weighted_sum.cc. A factor's
// Grads says whether its reverse pass writes its features' cotangents
// (``Layout::feat_grad``); ``Full`` is the struct with them, whose forward pass is the same.
#pragma once

#include "common.h"

namespace jaxdenoise {

// One factor's rows at one tap of one output row (p-side rows start at the row, q-side rows
// at the tap's offset), and for the reverse pass the rows its cotangents go to. The rows a
// tap reads itself come first: the blocked forward rows walk every tap's TapRows per block.
struct TapRow {
  const float *q[3], *zt;
  float oy, ox;
  const float *c, *p[3], *gy, *gx, *zc;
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

// What a factor's log-weight reads of one tap's rows (TapRow's first fields), compact: the
// blocked forward rows walk every tap's per block.
struct TapQ {
  const float *q[3], *zt;
  float oy, ox;
  explicit TapQ(const TapRow& t) : q{t.q[0], t.q[1], t.q[2]}, zt(t.zt), oy(t.oy), ox(t.ox) {}
};

// One struct per factor. P<T> holds what the factor reads at p (the same rows at every tap
// of an output row: ``at_p`` loads it once per pixel or block), State<T> what its log-weight
// computed and its reverse pass reuses (the reverse pass writes cotangents through pointers
// that could alias the features, so the compiler would otherwise reload them and recompute a
// log, for the normals). ``bwd`` pulls the log-weight's cotangent G back: into PG<T>, the
// cotangents at p (summed over the taps of a pixel or block, then added where they go by
// ``flush``), and straight into the rows at q. T is a float (one pixel) or a Vf (a block of
// kLanes pixels).
struct Spatial {
  static constexpr int code = kSpatial, nq = 0;
  static constexpr bool grads = true;
  using Full = Spatial;
  template <class T>
  struct P {
    T c;
  };
  template <class T>
  struct State {};
  template <class T>
  static P<T> at_p(const TapRow& t, int x) {
    return {load<T>(t.c, x)};
  }
  template <class T, class R>
  static T logw(const R& t, int, const P<T>& p, State<T>&) {
    return -p.c * (t.oy * t.oy + t.ox * t.ox);
  }
  template <class T>
  struct PG {
    T c;
  };
  template <class T>
  static void bwd(const TapRow& t, int, T G, const P<T>&, const State<T>&, PG<T>& g) {
    g.c -= G * (t.oy * t.oy + t.ox * t.ox);
  }
  template <class T>
  static void flush(const TapRow& t, int x, const PG<T>& g) {
    add(t.gc, x, g.c);
  }
};

template <int N, bool Grads = true>
struct SqDist {
  static constexpr int code = kSqDist, nq = N;
  static constexpr bool grads = Grads;
  using Full = SqDist<N>;
  template <class T>
  struct P {
    T f[N], c;
  };
  template <class T>
  struct State {
    T d[N], sq;
  };
  template <class T>
  static P<T> at_p(const TapRow& t, int x) {
    P<T> p;
    for (int ch = 0; ch < N; ++ch) p.f[ch] = load<T>(t.p[ch], x);
    p.c = load<T>(t.c, x);
    return p;
  }
  template <class T, class R>
  static T logw(const R& t, int x, const P<T>& p, State<T>& s) {
    s.sq = splat<T>(0.0f);
    for (int ch = 0; ch < N; ++ch) {
      s.d[ch] = p.f[ch] - load<T>(t.q[ch], x);
      s.sq += s.d[ch] * s.d[ch];
    }
    return -p.c * s.sq;
  }
  template <class T>
  struct PG {
    T c, f[N];
  };
  template <class T>
  static void bwd(const TapRow& t, int x, T G, const P<T>& p, const State<T>& s, PG<T>& g) {
    g.c -= G * s.sq;
    if constexpr (!grads) return;
    const T u = -2.0f * G * p.c;
    for (int ch = 0; ch < N; ++ch) {
      g.f[ch] += u * s.d[ch];
      add(t.gq[ch], x, -(u * s.d[ch]));
    }
  }
  template <class T>
  static void flush(const TapRow& t, int x, const PG<T>& g) {
    add(t.gc, x, g.c);
    if constexpr (grads)
      for (int ch = 0; ch < N; ++ch) add(t.gp[ch], x, g.f[ch]);
  }
};

template <int N, bool Grads = true>
struct Normal {
  static constexpr int code = kNormal, nq = N;
  static constexpr bool grads = Grads;
  using Full = Normal<N>;
  template <class T>
  struct P {
    T n[N], c;
  };
  template <class T>
  struct State {
    T q[N], v, cl, lg;
  };
  template <class T>
  static T clip(T v) {
    return min_of(max_of(v, splat<T>(kDotTiny)), splat<T>(1.0f));
  }
  template <class T>
  static P<T> at_p(const TapRow& t, int x) {
    P<T> p;
    for (int ch = 0; ch < N; ++ch) p.n[ch] = load<T>(t.p[ch], x);
    p.c = load<T>(t.c, x);
    return p;
  }
  template <class T, class R>
  static T logw(const R& t, int x, const P<T>& p, State<T>& s) {
    s.v = splat<T>(0.0f);
    for (int ch = 0; ch < N; ++ch) {
      s.q[ch] = load<T>(t.q[ch], x);
      s.v += p.n[ch] * s.q[ch];
    }
    s.cl = clip(s.v);
    s.lg = weight_log(s.cl);
    return p.c * s.lg;
  }
  template <class T>
  struct PG {
    T c, n[N];
  };
  template <class T>
  static void bwd(const TapRow& t, int x, T G, const P<T>& p, const State<T>& s, PG<T>& g) {
    g.c += G * s.lg;
    if constexpr (!grads) return;
    // slope / cl first: below the clip 0 / 1.8e-35 is 0, where G c / cl could overflow (a NaN)
    const T u = G * p.c * (clip_slope(s.v) / s.cl);
    for (int ch = 0; ch < N; ++ch) {
      g.n[ch] += u * s.q[ch];
      add(t.gq[ch], x, u * p.n[ch]);
    }
  }
  template <class T>
  static void flush(const TapRow& t, int x, const PG<T>& g) {
    add(t.gc, x, g.c);
    if constexpr (grads)
      for (int ch = 0; ch < N; ++ch) add(t.gp[ch], x, g.n[ch]);
  }
};

// The depth factors' p side: the depth, its screen-space gradient, the coefficient.
template <class T>
struct DepthP {
  T z, gy, gx, c;
};
template <class T>
inline DepthP<T> depth_at_p(const TapRow& t, int x) {
  return {load<T>(t.p[0], x), load<T>(t.gy, x), load<T>(t.gx, x), load<T>(t.c, x)};
}
// and their p-side cotangents
template <class T>
struct DepthPG {
  T c, z, gy, gx;
};
template <bool Grads, class T>
inline void depth_flush(const TapRow& t, int x, const DepthPG<T>& g) {
  add(t.gc, x, g.c);
  if constexpr (!Grads) return;
  add(t.gp[0], x, g.z);
  add(t.ggy, x, g.gy);
  add(t.ggx, x, g.gx);
}

template <bool Grads = true>
struct DepthPlane {
  static constexpr int code = kDepthPlane, nq = 1;
  static constexpr bool grads = Grads;
  using Full = DepthPlane<>;
  template <class T>
  using P = DepthP<T>;
  template <class T>
  struct State {
    T d;
  };
  template <class T>
  static P<T> at_p(const TapRow& t, int x) {
    return depth_at_p<T>(t, x);
  }
  template <class T, class R>
  static T logw(const R& t, int x, const P<T>& p, State<T>& s) {
    s.d = load<T>(t.q[0], x) - p.z - t.oy * p.gy - t.ox * p.gx;
    return -p.c * s.d * s.d;
  }
  template <class T>
  using PG = DepthPG<T>;
  template <class T>
  static void bwd(const TapRow& t, int x, T G, const P<T>& p, const State<T>& s, PG<T>& g) {
    g.c -= G * s.d * s.d;
    if constexpr (!grads) return;
    const T u = -2.0f * G * p.c * s.d;
    add(t.gq[0], x, u);
    g.z -= u;
    g.gy -= u * t.oy;
    g.gx -= u * t.ox;
  }
  template <class T>
  static void flush(const TapRow& t, int x, const PG<T>& g) {
    depth_flush<grads>(t, x, g);
  }
};

template <bool Grads = true>
struct DepthSvgf {
  static constexpr int code = kDepthSvgf, nq = 1;
  static constexpr bool grads = Grads;
  using Full = DepthSvgf<>;
  template <class T>
  using P = DepthP<T>;
  template <class T>
  struct State {
    T a, scale, e;
  };
  template <class T>
  static P<T> at_p(const TapRow& t, int x) {
    return depth_at_p<T>(t, x);
  }
  template <class T, class R>
  static T logw(const R& t, int x, const P<T>& p, State<T>& s) {
    s.a = t.oy * p.gy + t.ox * p.gx;
    s.scale = p.c * abs_of(s.a) + kSvgfZEps;
    s.e = p.z - load<T>(t.q[0], x);
    return -abs_of(s.e) / s.scale;
  }
  template <class T>
  using PG = DepthPG<T>;
  template <class T>
  static void bwd(const TapRow& t, int x, T G, const P<T>& p, const State<T>& s, PG<T>& g) {
    const T ge = -G / s.scale * sign(s.e);
    const T gs = G * abs_of(s.e) / (s.scale * s.scale);
    g.c += gs * abs_of(s.a);
    if constexpr (!grads) return;
    const T ga = gs * p.c * sign(s.a);
    g.gy += ga * t.oy;
    g.gx += ga * t.ox;
    g.z += ge;
    add(t.gq[0], x, -ge);
  }
  template <class T>
  static void flush(const TapRow& t, int x, const PG<T>& g) {
    depth_flush<grads>(t, x, g);
  }
};

struct AbsDiff {
  static constexpr int code = kAbsDiff, nq = 1;
  static constexpr bool grads = true;
  using Full = AbsDiff;
  template <class T>
  struct P {
    T l, c;
  };
  template <class T>
  struct State {
    T d;
  };
  template <class T>
  static P<T> at_p(const TapRow& t, int x) {
    return {load<T>(t.p[0], x), load<T>(t.c, x)};
  }
  template <class T, class R>
  static T logw(const R& t, int x, const P<T>& p, State<T>& s) {
    s.d = p.l - load<T>(t.q[0], x);
    return -abs_of(s.d) * p.c;
  }
  template <class T>
  struct PG {
    T c, l;
  };
  template <class T>
  static void bwd(const TapRow& t, int x, T G, const P<T>& p, const State<T>& s, PG<T>& g) {
    g.c -= G * abs_of(s.d);
    const T u = -G * p.c * sign(s.d);
    g.l += u;
    add(t.gq[0], x, -u);
  }
  template <class T>
  static void flush(const TapRow& t, int x, const PG<T>& g) {
    add(t.gc, x, g.c);
    add(t.gp[0], x, g.l);
  }
};

struct ObjectId {
  static constexpr int code = kObjectId, nq = 2;
  static constexpr bool grads = true;
  using Full = ObjectId;
  template <class T>
  struct P {
    T id[2];
  };
  template <class T>
  struct State {};
  template <class T>
  static P<T> at_p(const TapRow& t, int x) {
    return {{load<T>(t.p[0], x), load<T>(t.p[1], x)}};
  }
  template <class T, class R>
  static T logw(const R& t, int x, const P<T>& p, State<T>&) {
    const auto same = (p.id[0] == load<T>(t.q[0], x)) & (p.id[1] == load<T>(t.q[1], x));
    return same ? splat<T>(0.0f) : splat<T>(-INFINITY);
  }
  template <class T>
  struct PG {};
  template <class T>
  static void bwd(const TapRow&, int, T, const P<T>&, const State<T>&, PG<T>&) {}
  template <class T>
  static void flush(const TapRow&, int, const PG<T>&) {}
};

struct TapLogit {
  static constexpr int code = kTapLogit, nq = 0;
  static constexpr bool grads = true;
  using Full = TapLogit;
  template <class T>
  struct P {
    T zc;
  };
  template <class T>
  struct State {};
  template <class T>
  static P<T> at_p(const TapRow& t, int x) {
    return {load<T>(t.zc, x)};
  }
  template <class T, class R>
  static T logw(const R& t, int x, const P<T>& p, State<T>&) {
    return load<T>(t.zt, x) - p.zc;
  }
  template <class T>
  struct PG {
    T zc;
  };
  template <class T>
  static void bwd(const TapRow& t, int x, T G, const P<T>&, const State<T>&, PG<T>& g) {
    add(t.gzt, x, G);  // the tap's own plane at p: written per tap
    g.zc -= G;
  }
  template <class T>
  static void flush(const TapRow& t, int x, const PG<T>& g) {
    add(t.gzc, x, g.zc);
  }
};

}  // namespace jaxdenoise
