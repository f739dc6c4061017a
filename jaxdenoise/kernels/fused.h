// Fused rows for the most common factor lists: every factor's log-weight, the weight and its
// sums in one pass over the taps per block of pixels (the generic rows of weighted_sum.cc
// take one loop per factor through a row buffer). One template per list of factors
// (factors.h), instantiated in ``fused_table``.
#pragma once

#include <utility>

#include "factors.h"

namespace jaxdenoise {

// Every factor's P at one pixel or block, read from one tap's rows (any tap's: the p side is
// the row's). A recursion rather than a tuple: gcc 12 fails on a tuple inside a simd loop.
template <class T, class... Fs>
struct PSide;

template <class T>
struct PSide<T> {
  PSide(const TapRow*, int) {}
};

template <class T, class F, class... Rest>
struct PSide<T, F, Rest...> {
  typename F::template P<T> head;
  PSide<T, Rest...> tail;
  [[gnu::always_inline]] PSide(const TapRow* rows, int x)
      : head(F::template at_p<T>(rows[0], x)), tail(rows + 1, x) {}
};

// The factors' log-weights summed in turn; ``k(L)`` then takes the weight. R: TapRow, or TapQ
// where only the log-weights are read.
template <class... Fs>
struct Chain;

template <>
struct Chain<> {
  template <class R, class T, class K>
  [[gnu::always_inline]] static void run(const R*, int, const PSide<T>&, T L, K& k) {
    k(L);
  }
};

template <class F, class... Rest>
struct Chain<F, Rest...> {
  template <class R, class T, class K>
  [[gnu::always_inline]] static void run(const R* rows, int x, const PSide<T, F, Rest...>& p,
                                         T L, K& k) {
    typename F::template State<T> s;
    Chain<Rest...>::run(rows + 1, x, p.tail, L + F::logw(rows[0], x, p.head, s), k);
  }
};

// Every factor's PG (zero to start), and their ``flush``.
template <class T, class... Fs>
struct PGrads;

template <class T>
struct PGrads<T> {
  void flush(const TapRow*, int) const {}
};

template <class T, class F, class... Rest>
struct PGrads<T, F, Rest...> {
  typename F::template PG<T> head{};
  PGrads<T, Rest...> tail;
  [[gnu::always_inline]] void flush(const TapRow* rows, int x) const {
    F::flush(rows[0], x, head);
    tail.flush(rows + 1, x);
  }
};

// The reverse chain: the log-weights summed in turn, each factor keeping its State; ``k(L)``
// then gives the log-weight's cotangent G, and on the way back each factor's ``bwd`` pulls G
// back with its State. A recursion rather than a tuple of States: gcc 12 fails on a tuple
// inside a simd loop.
template <class... Fs>
struct RChain;

template <>
struct RChain<> {
  template <class T, class K>
  [[gnu::always_inline]] static T run(const TapRow*, int, const PSide<T>&, PGrads<T>&, T L,
                                      K& k) {
    return k(L);
  }
};

template <class F, class... Rest>
struct RChain<F, Rest...> {
  template <class T, class K>
  [[gnu::always_inline]] static T run(const TapRow* rows, int x, const PSide<T, F, Rest...>& p,
                                      PGrads<T, F, Rest...>& g, T L, K& k) {
    typename F::template State<T> s;
    L += F::logw(rows[0], x, p.head, s);
    const T G = RChain<Rest...>::run(rows + 1, x, p.tail, g.tail, L, k);
    F::bwd(rows[0], x, G, p.head, s, g.head);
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

// Runs f(x0, x, live) for the blocks of kLanes pixels that cover [lo, hi) (at least kLanes
// pixels), x the block's pixels and live its lanes that no earlier block ran: the last block
// ends at hi and overlaps the one before it, so that no pixel runs one at a time (a scalar
// tail runs the whole weight chain, a log and an exp, per pixel).
template <class F>
[[gnu::always_inline]] inline void for_blocks(int lo, int hi, F&& f) {
  Vi lane;
  for (int i = 0; i < kLanes; ++i) lane[i] = i;
  for (int done = lo; done < hi;) {
    const int x0 = std::min(done, hi - kLanes);
    const Vi x = lane + x0;
    f(x0, x, x >= done);
    done = x0 + kLanes;
  }
}

// The pixels [lo, hi) of a row that every one of the ``n`` taps' spans reaches.
inline std::pair<int, int> reached_by_all(const Span1* spans, int n, int W) {
  int lo = 0, hi = W;
  for (int t = 0; t < n; ++t) {
    lo = std::max(lo, spans[t].xa);
    hi = std::min(hi, spans[t].xb);
  }
  return {lo, hi};
}

// One tap's share of the pixels [xa, xb) of a row, pixel by pixel (rows narrower than a
// block).
template <int C, int CV, class... Fs>
inline void tap_forward(const TapRow* rows, float lw0, const float* const* xq,
                        const float* const* vq, const RowAcc<C, CV>& acc, int xa, int xb) {
  float* const* a = acc.a;
  float* const* va = acc.v;
  float* w_acc = acc.w;
#pragma omp simd
  for (int x = xa; x < xb; ++x) {
    auto accumulate = [&](float L) __attribute__((always_inline)) {
      const float w = weight_exp(L);
      w_acc[x] += w;
      for (int c = 0; c < C; ++c) a[c][x] += w * xq[c][x];
      for (int c = 0; c < CV; ++c) va[c][x] += w * w * vq[c][x];
    };
    const PSide<float, Fs...> p(rows, x);
    Chain<Fs...>::run(rows, x, p, lw0, accumulate);
  }
}

// What one tap of a row reads besides its factors' rows: the image and variance at q and the
// tap's spatial log-weight.
template <int C, int CV>
struct TapImage {
  const float* xq[C];
  const float* vq[CV > 0 ? CV : 1];
  float lw;
};

// Every tap's share of the block of kLanes pixels x from x0 on, the taps innermost: the
// block's sums and its p-side features stay in registers over the taps, where a pass per tap
// loads and stores the sums and reloads the features once per tap. Lanes not ``live`` are
// dead (weight 0: an earlier block ran them). With ``Edge`` a tap's lanes outside its span are
// dead too, their loads at q inside the packed planes' zero margins (``pack_frame``); without
// it every tap spans the block.
template <bool Edge, int C, int CV, class... Fs>
[[gnu::always_inline]] inline void block_forward(const TapRow* prow, const TapQ* rows,
                                                 const TapImage<C, CV>* img, const Span1* spans,
                                                 int taps, const RowAcc<C, CV>& acc, int x0,
                                                 Vi x, Vi live) {
  constexpr int NF = sizeof...(Fs);
  const PSide<Vf, Fs...> p(prow, x0);
  Vf w = load<Vf>(acc.w, x0), a[C], v[CV > 0 ? CV : 1];
  for (int c = 0; c < C; ++c) a[c] = load<Vf>(acc.a[c], x0);
  for (int c = 0; c < CV; ++c) v[c] = load<Vf>(acc.v[c], x0);
  for (int t = 0; t < taps; ++t) {
    Vi m = live;
    if constexpr (Edge) {
      const Span1& s = spans[t];
      if (x0 >= s.xb || x0 + kLanes <= s.xa) continue;
      m &= (x >= s.xa) & (x < s.xb);
    }
    const TapImage<C, CV>& q = img[t];
    auto accumulate = [&](Vf L) __attribute__((always_inline)) {
      const Vf wt = m ? weight_exp(L) : splat<Vf>(0.0f);
      w += wt;
      for (int c = 0; c < C; ++c) a[c] += wt * load<Vf>(q.xq[c], x0);
      for (int c = 0; c < CV; ++c) v[c] += wt * wt * load<Vf>(q.vq[c], x0);
    };
    Chain<Fs...>::run(rows + size_t(t) * NF, x0, p, splat<Vf>(q.lw), accumulate);
  }
  store(acc.w, x0, w);
  for (int c = 0; c < C; ++c) store(acc.a[c], x0, a[c]);
  for (int c = 0; c < CV; ++c) store(acc.v[c], x0, v[c]);
}

// A row of at least kLanes pixels in blocks (``for_blocks``); the blocks that every tap spans
// without the span tests.
template <int C, int CV, class... Fs>
inline void blocks_forward(const TapRow* prow, const TapQ* rows, const TapImage<C, CV>* img,
                           const Span1* spans, int taps, const RowAcc<C, CV>& acc, int W) {
  const std::pair<int, int> all = reached_by_all(spans, taps, W);
  for_blocks(0, W, [&](int x0, Vi x, Vi live) __attribute__((always_inline)) {
    if (x0 >= all.first && x0 + kLanes <= all.second)
      block_forward<false, C, CV, Fs...>(prow, rows, img, spans, taps, acc, x0, x, live);
    else
      block_forward<true, C, CV, Fs...>(prow, rows, img, spans, taps, acc, x0, x, live);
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
  // the taps that reach row y: their rows, image rows and spans (kept per thread: allocated
  // once, not per row)
  static thread_local std::vector<TapRow> rows;
  static thread_local std::vector<TapQ> qrows;
  static thread_local std::vector<TapImage<C, CV>> img;
  static thread_local std::vector<Span1> spans;
  rows.clear();
  qrows.clear();
  img.clear();
  spans.clear();
  Span1 s;
  for (size_t t = 0; t < taps.size(); ++t) {
    if (!taps.span(d, t, y, &s)) continue;
    for (int i = 0; i < NF; ++i) {
      rows.push_back(tap_row(l.factors[i], d, fr, s, nullptr, nullptr));
      qrows.emplace_back(rows.back());
    }
    TapImage<C, CV> q;
    for (int c = 0; c < C; ++c) q.xq[c] = fr.x + c * pl + s.rq(d);
    for (int c = 0; c < CV; ++c) q.vq[c] = fr.v + c * pl + s.rq(d);
    q.lw = taps.logw[t];
    img.push_back(q);
    spans.push_back(s);
  }
  const int n = img.size();
  if (d.W >= kLanes && n > 0) {
    blocks_forward<C, CV, Fs...>(rows.data(), qrows.data(), img.data(), spans.data(), n, acc,
                                 d.W);
  } else {  // rows narrower than a block: tap by tap
    for (int t = 0; t < n; ++t)
      tap_forward<C, CV, Fs...>(rows.data() + size_t(t) * NF, img[t].lw, img[t].xq, img[t].vq,
                                acc, spans[t].xa, spans[t].xb);
  }
  finish_row<C, CV>(d, size_t(y) * d.W, sc, out, vout, wsum);
}

// What one tap of a row reads and writes in the reverse pass besides its factors' rows.
template <int C, int CV>
struct TapCotangents {
  const float* xq[C];
  const float* vq[CV > 0 ? CV : 1];
  float* gxq[C];
  float* gvq[CV > 0 ? CV : 1];
  float lw;
};

// The row's buffers of the reverse pass (``backward_row_start``), per channel.
template <int C, int CV>
struct RowCotangents {
  const float* gp[C];
  const float* gvp[CV > 0 ? CV : 1];
  const float *inv_w, *g_out, *gv_vout;
};

// One tap's reverse pass at a pixel or block: G of the log-weight from the output's cotangent
// and the image's cotangent at q (``GX``), then the factors' (``RChain``). ``live``: where the
// weight counts (all lanes of a pixel).
template <int C, int CV, bool GX, class T, class M, class... Fs>
[[gnu::always_inline]] inline void tap_reverse(const TapRow* rows, const TapCotangents<C, CV>& q,
                                               const RowCotangents<C, CV>& r, int x, M live,
                                               const PSide<T, Fs...>& p, PGrads<T, Fs...>& g) {
  auto cotangent = [&](T L) __attribute__((always_inline)) {
    const T a = (live ? weight_exp(L) : splat<T>(0.0f)) * load<T>(r.inv_w, x);
    T G = -load<T>(r.g_out, x);
    for (int c = 0; c < C; ++c) {
      const T gc = load<T>(r.gp[c], x);
      G += gc * load<T>(q.xq[c], x);
      if constexpr (GX) add(q.gxq[c], x, gc * a);
    }
    G *= a;
    if constexpr (CV > 0) {
      T sv = splat<T>(0.0f);
      for (int c = 0; c < CV; ++c) {
        const T gvc = load<T>(r.gvp[c], x);
        sv += gvc * load<T>(q.vq[c], x);
        if constexpr (GX) add(q.gvq[c], x, gvc * a * a);
      }
      G += 2.0f * (a * a * sv - load<T>(r.gv_vout, x) * a);
    }
    return G;
  };
  RChain<Fs...>::run(rows, x, p, g, splat<T>(q.lw), cotangent);
}

// One tap's reverse pass over the pixels [xa, xb) of a row, pixel by pixel.
template <int C, int CV, bool GX, class... Fs>
inline void tap_backward(const TapRow* rows, const TapCotangents<C, CV>& q,
                         const RowCotangents<C, CV>& r, int xa, int xb) {
#pragma omp simd
  for (int x = xa; x < xb; ++x) {
    const PSide<float, Fs...> p(rows, x);
    PGrads<float, Fs...> g;
    tap_reverse<C, CV, GX>(rows, q, r, x, true, p, g);
    g.flush(rows, x);
  }
}

// Every tap's reverse pass over the pixels [lo, hi) (at least kLanes of them, each reached by
// every tap) in blocks (``for_blocks``), the taps innermost: the block's p-side features and
// cotangents stay in registers over the taps (``block_forward``).
template <int C, int CV, bool GX, class... Fs>
inline void blocks_backward(const TapRow* rows, const TapCotangents<C, CV>* q, int taps,
                            const RowCotangents<C, CV>& r, int lo, int hi) {
  constexpr int NF = sizeof...(Fs);
  for_blocks(lo, hi, [&](int x0, Vi, Vi live) __attribute__((always_inline)) {
    const PSide<Vf, Fs...> p(rows, x0);
    PGrads<Vf, Fs...> g;
    for (int t = 0; t < taps; ++t)
      tap_reverse<C, CV, GX>(rows + size_t(t) * NF, q[t], r, x0, live, p, g);
    g.flush(rows, x0);
  });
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
  RowCotangents<C, CV> r;
  for (int c = 0; c < C; ++c) r.gp[c] = rb.gp + size_t(c) * d.pitch;
  for (int c = 0; c < CV; ++c) r.gvp[c] = rb.gvp + size_t(c) * d.pitch;
  r.inv_w = rb.inv_w;
  r.g_out = rb.g_out;
  r.gv_vout = rb.gv_vout;
  // the taps that reach row y (kept per thread, as in ``fused_forward_row``)
  static thread_local std::vector<TapRow> rows;
  static thread_local std::vector<TapCotangents<C, CV>> taps_q;
  static thread_local std::vector<Span1> spans;
  rows.clear();
  taps_q.clear();
  spans.clear();
  Span1 s;
  for (size_t t = 0; t < taps.size(); ++t) {
    if (!taps.span(d, t, y, &s)) continue;
    for (int i = 0; i < NF; ++i) rows.push_back(tap_row(l.factors[i], d, fr, s, &k, gfp));
    TapCotangents<C, CV> q;
    for (int c = 0; c < C; ++c) {
      q.xq[c] = fr.x + c * pl + s.rq(d);
      q.gxq[c] = k.at(d, c, y + s.dy) + s.dx;
    }
    for (int c = 0; c < CV; ++c) {
      q.vq[c] = fr.v + c * pl + s.rq(d);
      q.gvq[c] = k.at(d, C + c, y + s.dy) + s.dx;
    }
    q.lw = taps.logw[t];
    taps_q.push_back(q);
    spans.push_back(s);
  }
  const int n = taps_q.size();
  auto [lo, hi] = reached_by_all(spans.data(), n, W);
  if (hi - lo < kLanes) lo = hi = W;  // no blocks: every pixel tap by tap
  for (int t = 0; t < n; ++t) {        // the pixels outside [lo, hi), tap by tap
    const Span1& st = spans[t];
    const TapRow* tr = rows.data() + size_t(t) * NF;
    const int left = std::min(lo, st.xb), right = std::max(hi, st.xa);
    if (st.xa < left) tap_backward<C, CV, GX, Fs...>(tr, taps_q[t], r, st.xa, left);
    if (right < st.xb) tap_backward<C, CV, GX, Fs...>(tr, taps_q[t], r, right, st.xb);
  }
  if (hi > lo && n > 0) blocks_backward<C, CV, GX, Fs...>(rows.data(), taps_q.data(), n, r, lo, hi);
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
