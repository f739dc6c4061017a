// Fused CPU kernels of jaxdenoise.filters.core.weighted_sum, registered through the XLA FFI.
//
// For every pixel p and tap offset o (q = p + o, the offset dilated by the frame's step):
//
//   w(p, q) = exp(logw(o) + sum_f L_f(p, q)),   out(p) = sum_q w x_q / sum_q w,
//   vout(p) = sum_q w^2 v_q / (sum_q w)^2,
//
// the centre tap weighing exactly 1 and taps outside the image 0. The factors L_f are those of
// jaxdenoise/filters/factors.py (one code per formula; colour, albedo and roughness share the
// squared distance; the tap logits read the tap's own channel of a p-only plane). Each output
// row is one pass over the taps: per tap the log-weights of the row's valid pixels are summed
// factor by factor into a row buffer (x innermost, every loop a
// vector loop over contiguous rows), exponentiated and accumulated; nothing per tap leaves the
// core's L1 cache. The reverse pass recomputes every weight (no per-tap residuals) and applies
//
//   d out / d x_q = w / W,            d out / d L = w (x_q - out) / W,
//   d vout / d v_q = w^2 / W^2,       d vout / d L = 2 (w^2 v_q / W^2 - vout w / W),
//
// then each factor's derivative; gradients at q go to a per-thread band buffer summed at the
// end, so threads never write the same memory. Rows are split over XLA's intra-op thread
// pool (``parallel_chunks``).
//
// Inputs are float32 planes: x (C, H, W), v (Cv, H, W), coef (K, H, W) (the coefficients given
// per pixel), scal (Ks,) (the scalar ones), pf (P, H, W) p-only features, qf (Q, H, W)
// features read at p and q, step (int32), each with the same leading batch dimensions (vmap's
// broadcast_all). The planes read at q are
// copied into padded rows (``Dims``); those read only at p, and their cotangents, are used in
// place.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include <xmmintrin.h>

#include "common.h"
#include "fused.h"

namespace jaxdenoise {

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
  const float* __restrict c = coef_row(f, d, fr, s.y);
  const float* feats = f.feats(fr.x, fr.qf);
  const float* __restrict qp = feats + f.q0 * pl + rp;
  const float* __restrict qq = feats + f.q0 * pl + rq;
  const float oy = float(s.dy), ox = float(s.dx);
  switch (f.code) {
    case kSpatial: {
      const float r2 = oy * oy + ox * ox;
      for (int x = s.xa; x < s.xb; ++x) L[x] -= c[x] * r2;
      break;
    }
    case kSqDist:
      sqdist(d, feats, f.q0, f.nq, s, S);
      for (int x = s.xa; x < s.xb; ++x) L[x] -= c[x] * S[x];
      break;
    case kColorVarUniform: {
      const float* __restrict c1 = c + coef_stride(f, d);
      const float inv_n = 1.0f / f.nq;
      sqdist(d, feats, f.q0, f.nq, s, S);
      for (int x = s.xa; x < s.xb; ++x) L[x] -= std::max(0.0f, S[x] * inv_n - c[x]) * c1[x];
      break;
    }
    case kColorVar: {
      const float* __restrict vp = fr.qf + f.q1 * pl + rp;
      const float* __restrict vq = fr.qf + f.q1 * pl + rq;
      const float inv_n = 1.0f / f.nq;
      sqdist(d, feats, f.q0, f.nq, s, S);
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
      dot(d, feats, f.q0, f.nq, s, S);
      for (int x = s.xa; x < s.xb; ++x)
        L[x] += c[x] * weight_log(std::min(std::max(S[x], kDotTiny), 1.0f));
      break;
    case kDepthPlane: {
      const float* __restrict gy = d.p_row(fr.pf, f.p0, s.y);
      const float* __restrict gx = d.p_row(fr.pf, f.p0 + 1, s.y);
      for (int x = s.xa; x < s.xb; ++x) {
        const float t = qq[x] - qp[x] - oy * gy[x] - ox * gx[x];
        L[x] -= c[x] * t * t;
      }
      break;
    }
    case kDepthSvgf: {
      const float* __restrict gy = d.p_row(fr.pf, f.p0, s.y);
      const float* __restrict gx = d.p_row(fr.pf, f.p0 + 1, s.y);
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
    case kTapLogit: {
      const float* __restrict zt = d.p_row(fr.pf, f.p0 + s.ch, s.y);
      const float* __restrict zc = d.p_row(fr.pf, f.p0 + s.ch0, s.y);
      for (int x = s.xa; x < s.xb; ++x) L[x] += zt[x] - zc[x];
      break;
    }
  }
}

// Pull the log-weight cotangent G of one factor back to its coefficients and, with ``feat``,
// its features.
void factor_bwd(const Factor& f, bool feat, const Dims& d, const Frame& fr, const Span1& s,
                const float* __restrict G, float* __restrict S, const Sinks& k) {
  const size_t pl = d.plane(), rp = s.rp(d), rq = s.rq(d);
  const float* __restrict c = coef_row(f, d, fr, s.y);
  float* __restrict gc = gcoef_row(f, d, k, s.y);
  const float oy = float(s.dy), ox = float(s.dx);
  const int qbase = d.C + d.Cv;  // band planes of the q features
  const float* feats = f.feats(fr.x, fr.qf);
  // band rows at p (offset 0) and q (offset dx) of the first q-feature's channel ch
  auto gqp = [&](int ch) { return k.at(d, f.band0(d.C, d.Cv) + ch, s.y); };
  auto gqq = [&](int ch) { return k.at(d, f.band0(d.C, d.Cv) + ch, s.y + s.dy) + s.dx; };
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
      sqdist(d, feats, f.q0, f.nq, s, S);
      if (f.code == kSqDist) {
        for (int x = s.xa; x < s.xb; ++x) {
          gc[x] -= G[x] * S[x];
          S[x] = -G[x] * c[x];
        }
      } else if (f.code == kColorVarUniform) {
        const float* __restrict c1 = c + coef_stride(f, d);
        float* __restrict gc1 = gc + coef_stride(f, d);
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
          if (feat) {
            gvp[x] += gden * c[x] - gm * (1.0f + p_lo);
            gvq[x] += gden * c[x] - gm * (1.0f - p_lo);
          }
          S[x] = gm * inv_n;
        }
      }
      for (int ch = 0; ch < (feat ? f.nq : 0); ++ch) {
        const float* __restrict fp = feats + (f.q0 + ch) * pl + rp;
        const float* __restrict fq = feats + (f.q0 + ch) * pl + rq;
        float* __restrict gp = gqp(ch);
        float* __restrict gq = gqq(ch);
        for (int x = s.xa; x < s.xb; ++x) {
          const float t = 2.0f * S[x] * (fp[x] - fq[x]);
          gp[x] += t;
          gq[x] -= t;
        }
      }
      break;
    }
    case kAbsDiff: {
      const float* __restrict qp = feats + f.q0 * pl + rp;
      const float* __restrict qq = feats + f.q0 * pl + rq;
      float* __restrict gp = gqp(0);
      float* __restrict gq = gqq(0);
      for (int x = s.xa; x < s.xb; ++x) {
        const float t = qp[x] - qq[x];
        gc[x] -= G[x] * std::fabs(t);
        if (!feat) continue;
        const float u = -G[x] * c[x] * sign(t);
        gp[x] += u;
        gq[x] -= u;
      }
      break;
    }
    case kNormal: {
      dot(d, feats, f.q0, f.nq, s, S);
      for (int x = s.xa; x < s.xb; ++x) {
        const float cl = std::min(std::max(S[x], kDotTiny), 1.0f);
        gc[x] += G[x] * weight_log(cl);
        S[x] = G[x] * c[x] * (clip_slope(S[x]) / cl);  // slope / cl first: no inf * 0
      }
      for (int ch = 0; ch < (feat ? f.nq : 0); ++ch) {
        const float* __restrict fp = feats + (f.q0 + ch) * pl + rp;
        const float* __restrict fq = feats + (f.q0 + ch) * pl + rq;
        float* __restrict gp = gqp(ch);
        float* __restrict gq = gqq(ch);
        for (int x = s.xa; x < s.xb; ++x) {
          gp[x] += S[x] * fq[x];
          gq[x] += S[x] * fp[x];
        }
      }
      break;
    }
    case kDepthPlane:
    case kDepthSvgf: {
      const float* __restrict zp = feats + f.q0 * pl + rp;
      const float* __restrict zq = feats + f.q0 * pl + rq;
      const float* __restrict gy = d.p_row(fr.pf, f.p0, s.y);
      const float* __restrict gx = d.p_row(fr.pf, f.p0 + 1, s.y);
      float* __restrict ggy = d.p_row(k.gpf, f.p0, s.y);
      float* __restrict ggx = d.p_row(k.gpf, f.p0 + 1, s.y);
      float* __restrict gzp = gqp(0);
      float* __restrict gzq = gqq(0);
      if (f.code == kDepthPlane) {
        for (int x = s.xa; x < s.xb; ++x) {
          const float t = zq[x] - zp[x] - oy * gy[x] - ox * gx[x];
          gc[x] -= G[x] * t * t;
          if (!feat) continue;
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
          if (!feat) continue;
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
    case kTapLogit: {
      float* __restrict gzt = d.p_row(k.gpf, f.p0 + s.ch, s.y);
      float* __restrict gzc = d.p_row(k.gpf, f.p0 + s.ch0, s.y);
      for (int x = s.xa; x < (feat ? s.xb : s.xa); ++x) {
        gzt[x] += G[x];
        gzc[x] -= G[x];
      }
      break;
    }
  }
}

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
  const size_t pl = d.plane(), rp = size_t(y) * d.pitch;
  const int W = d.W, P = d.pitch;
  float* __restrict wacc = sc.wacc.data();
  for (int x = 0; x < W; ++x) wacc[x] = 1.0f;
  for (int c = 0; c < d.C; ++c) std::memcpy(&sc.acc[c * P], fr.x + c * pl + rp, W * 4);
  for (int c = 0; c < d.Cv; ++c) std::memcpy(&sc.vacc[c * P], fr.v + c * pl + rp, W * 4);
  Span1 s;
  for (size_t t = 0; t < taps.size(); ++t) {
    if (!taps.span(d, t, y, &s)) continue;
    row_weights(l, fr, taps, t, s, sc);
    const float* __restrict w = sc.L.data();
    const size_t rq = s.rq(d);
    for (int x = s.xa; x < s.xb; ++x) wacc[x] += w[x];
    for (int c = 0; c < d.C; ++c) {
      float* __restrict a = &sc.acc[c * P];
      const float* __restrict xq = fr.x + c * pl + rq;
      for (int x = s.xa; x < s.xb; ++x) a[x] += w[x] * xq[x];
    }
    for (int c = 0; c < d.Cv; ++c) {
      float* __restrict a = &sc.vacc[c * P];
      const float* __restrict vq = fr.v + c * pl + rq;
      for (int x = s.xa; x < s.xb; ++x) a[x] += w[x] * w[x] * vq[x];
    }
  }
  finish_row(d, size_t(y) * W, sc, out, vout, wsum);
}

// JAXDENOISE_KERNEL_FUSED=0 runs the generic rows for every plan (to test them).
bool use_fused() {
  const char* env = std::getenv("JAXDENOISE_KERNEL_FUSED");
  return !(env && env[0] == '0');
}

int thread_count(int rows) {
  static const int configured = [] {
    const char* env = std::getenv("JAXDENOISE_KERNEL_THREADS");
    int n = env ? std::atoi(env) : int(std::thread::hardware_concurrency());
    return std::max(1, n);
  }();
  return std::max(1, std::min(configured, rows / 4));
}

// Denormals flushed to zero while it lives (as XLA's own threads run): products of weights
// near e^kExpMin are denormal, and denormal arithmetic is two orders of magnitude slower. New
// threads start without it.
struct FlushDenormals {
  unsigned saved = _mm_getcsr();
  FlushDenormals() { _mm_setcsr(saved | 0x8040); }  // FTZ | DAZ
  ~FlushDenormals() { _mm_setcsr(saved); }
};

// f(first, last, chunk) over [0, n) in ``threads`` contiguous chunks, run by the workers of
// XLA's intra-op thread pool: the threads that own the cores while the call runs (an idle one
// spins waiting for work, so a thread of our own would compete with it for a core). Every
// runner, the caller first, claims chunks until none is left, so the call finishes even when
// no worker is free (or the pool runs a task at once in the caller, as it does where it has
// no threads); a worker that starts late claims nothing and touches only the shared
// counters, which it keeps alive.
template <class F>
void parallel_chunks(int n, int threads, F&& f, ffi::ThreadPool& pool) {
  const int chunk = (n + threads - 1) / threads;
  const int chunks = (n + chunk - 1) / chunk;
  auto run = [&f, n, chunk](int c) {
    FlushDenormals ftz;
    f(c * chunk, std::min(n, (c + 1) * chunk), c);
  };
  struct Counters {
    std::atomic<int> next{0}, done{0};
  };
  auto shared = std::make_shared<Counters>();
  auto drain = [chunks](Counters& k, const decltype(run)* r) {
    for (int c; (c = k.next.fetch_add(1)) < chunks;) {
      (*r)(c);
      k.done.fetch_add(1, std::memory_order_release);
    }
  };
  for (int c = 1; c < chunks; ++c)
    pool.Schedule([shared, drain, r = &run] { drain(*shared, r); });
  drain(*shared, &run);
  while (shared->done.load(std::memory_order_acquire) < chunks) std::this_thread::yield();
}

// The inputs: every buffer carries the same batch dimensions in front.
struct Inputs {
  const float *x, *v, *coef, *scal, *pf, *qf;
  const int32_t* step;
  size_t nx, nv, nc, ns, np, nq, batch;
};

ffi::Error check(const Layout& l, size_t x_count, size_t step_count, Inputs* in) {
  const Dims& d = l.d;
  const size_t frame = size_t(d.C) * d.hw();
  if (d.C <= 0 || d.H <= 0 || d.W <= 0 || x_count % frame != 0)
    return ffi::Error::InvalidArgument("weighted_sum kernel: image shape does not match layout");
  in->batch = x_count / frame;
  if (step_count != in->batch)
    return ffi::Error::InvalidArgument("weighted_sum kernel: one step per frame expected");
  in->nx = frame;
  in->nv = size_t(d.Cv) * d.hw();
  in->nc = size_t(d.K) * d.hw();
  in->ns = size_t(d.Ks);
  in->np = size_t(d.P) * d.hw();
  in->nq = size_t(d.Q) * d.hw();
  return ffi::Error::Success();
}

// The packed planes of a call, left uninitialised (every row the kernels read is copied in;
// the pitch's padding is never read). Each calling thread keeps its buffer for the next call
// up to kKeepPacked floats: fresh memory costs a page fault and a cleared page per 4 KiB,
// which cost as much as the copy, or as the fused rows of KPCN's kernels.
constexpr size_t kKeepPacked = size_t(64) << 20;  // 256 MiB
struct Packed {
  std::unique_ptr<float[]> data;
  size_t size = 0;
  float* reserve(size_t n) {
    if (n > size) {
      data.reset(new float[n]);
      size = n;
    }
    return data.get();
  }
  void release_if_large() {
    if (size > kKeepPacked) {
      data.reset();
      size = 0;
    }
  }
};

Packed& thread_packed() {
  thread_local Packed packed;
  return packed;
}

// The reverse pass's band buffers, one per worker, kept by the calling thread for its next
// call like its packed planes.
struct BackwardSinks {
  std::vector<Packed> bands;
  void release_if_large() {
    for (Packed& p : bands) p.release_if_large();
  }
};

BackwardSinks& thread_sinks() {
  thread_local BackwardSinks sinks;
  return sinks;
}

// Frame b: the planes read at q (x, v, qf) copied into the kernels' geometry (``Dims``), the
// p-only ones (coef, pf) read where they are. ``margin`` zero floats lie before the first
// plane and after the scalar rows, and the rows' padding and the gaps between planes are
// zero too: the fused rows' blocks at a row's ends load whole blocks at q (the lanes outside
// a tap's span dead), which reach up to the taps' horizontal reach past the row, and those
// loads stay inside the buffer and read finite values.
Frame pack_frame(const Dims& d, const Inputs& in, size_t b, int margin, Packed& packed,
                 ffi::ThreadPool& thread_pool) {
  const int counts[3] = {d.C, d.Cv, d.Q};
  const float* src[3] = {in.x + b * in.nx, in.v + b * in.nv, in.qf + b * in.nq};
  const int planes = d.C + d.Cv + d.Q;
  const size_t m = size_t(margin), body = planes * d.plane() + size_t(d.Ks) * d.pitch;
  float* const buf = packed.reserve(body + 2 * m) + m;
  std::fill_n(buf - m, m, 0.0f);
  std::fill_n(buf + body, m, 0.0f);
  float* srow = buf + planes * d.plane();
  for (int j = 0; j < d.Ks; ++j) {
    std::fill_n(srow + size_t(j) * d.pitch, d.W, in.scal[b * in.ns + j]);
    std::fill_n(srow + size_t(j) * d.pitch + d.W, d.pitch - d.W, 0.0f);
  }
  const float* first[3];
  size_t k = 0;
  for (int g = 0; g < 3; ++g) {
    first[g] = buf + k * d.plane();
    k += counts[g];
  }
  const size_t rows_end = size_t(d.H) * d.pitch;
  for (int p = 0; p < planes; ++p)
    std::fill_n(buf + p * d.plane() + rows_end, d.plane() - rows_end, 0.0f);
  parallel_chunks(d.H, thread_count(d.H), [&](int y0, int y1, int) {
    size_t k = 0;
    for (int g = 0; g < 3; ++g)
      for (int c = 0; c < counts[g]; ++c, ++k)
        for (int y = y0; y < y1; ++y) {
          float* row = &buf[k * d.plane() + size_t(y) * d.pitch];
          std::memcpy(row, src[g] + c * d.hw() + y * d.W, d.W * sizeof(float));
          std::fill_n(row + d.W, d.pitch - d.W, 0.0f);
        }
  }, thread_pool);
  return Frame{first[0], first[1], in.coef + b * in.nc, in.pf + b * in.np, first[2], srow,
               in.step[b]};
}

// Add planes of the kernels' geometry (``stride`` apart, rows [y0, y0 + rows)) into XLA planes
// (H W apart), skipping rows outside the image.
void unpack_add(const Dims& d, const float* src, size_t stride, int y0, int rows, int planes,
                float* dst) {
  for (int p = 0; p < planes; ++p)
    for (int r = 0; r < rows; ++r) {
      const int y = y0 + r;
      if (y < 0 || y >= d.H) continue;
      const float* __restrict a = src + p * stride + size_t(r) * d.pitch;
      float* __restrict o = dst + p * d.hw() + size_t(y) * d.W;
      for (int x = 0; x < d.W; ++x) o[x] += a[x];
    }
}

using F32 = ffi::Buffer<ffi::F32>;
using R32 = ffi::ResultBuffer<ffi::F32>;

ffi::Error Forward(ffi::ThreadPool thread_pool, F32 x, F32 v, F32 coef, F32 scal, F32 pf,
                   F32 qf, ffi::Buffer<ffi::S32> step, ffi::Span<const int32_t> layout,
                   ffi::Span<const int32_t> taps, ffi::Span<const float> tap_logw, R32 out,
                   R32 vout, R32 wsum) {
  const Layout l = parse(layout);
  Inputs in{x.typed_data(), v.typed_data(), coef.typed_data(), scal.typed_data(),
            pf.typed_data(), qf.typed_data(), step.typed_data()};
  if (ffi::Error e = check(l, x.element_count(), step.element_count(), &in); e.failure())
    return e;
  const Dims& d = l.d;
  Layout ordered;
  const FusedRows* fz = use_fused() ? find_fused(l, false, &ordered) : nullptr;
  const ForwardRow row = fz ? fz->fwd : &forward_row;
  const Layout& lr = fz ? ordered : l;
  Packed& packed = thread_packed();
  for (size_t b = 0; b < in.batch; ++b) {
    const Taps tp(taps, tap_logw, in.step[b]);
    const Frame fr = pack_frame(d, in, b, tp.reach_x() + kLanes, packed, thread_pool);
    parallel_chunks(d.H, thread_count(d.H), [&](int first, int last, int) {
      Scratch sc(d);
      for (int y = first; y < last; ++y)
        row(lr, fr, tp, y, out->typed_data() + b * in.nx, vout->typed_data() + b * in.nv,
            wsum->typed_data() + b * d.hw(), sc);
    }, thread_pool);
  }
  packed.release_if_large();
  return ffi::Error::Success();
}
void backward_row(const Layout& l, const Frame& fr, const Taps& taps, const Cotangents& ct,
                  int y, Scratch& sc, std::vector<float>& rows, const Sinks& k) {
  const Dims& d = l.d;
  const int C = d.C, Cv = d.Cv;
  const size_t pl = d.plane();
  const BwdRowBuffers rb = backward_row_start(d, ct, y, rows, k);
  const float* __restrict gp = rb.gp;
  const float* __restrict gvp = rb.gvp;
  const float* __restrict inv_w = rb.inv_w;
  const float* __restrict g_out = rb.g_out;
  const float* __restrict gv_vout = rb.gv_vout;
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
      const float* __restrict gc = gp + c * d.pitch;
      float* __restrict gx = k.at(d, c, y + s.dy) + s.dx;
      for (int x = s.xa; x < s.xb; ++x) G[x] += gc[x] * xq[x];
      if (l.grad_x)
        for (int x = s.xa; x < s.xb; ++x) gx[x] += gc[x] * a[x];
    }
    for (int x = s.xa; x < s.xb; ++x) G[x] *= a[x];
    if (Cv > 0) {
      float* __restrict S = sc.S.data();
      for (int x = s.xa; x < s.xb; ++x) S[x] = 0.0f;
      for (int c = 0; c < Cv; ++c) {
        const float* __restrict vq = fr.v + c * pl + rq;
        const float* __restrict gc = gvp + c * d.pitch;
        float* __restrict gv = k.at(d, C + c, y + s.dy) + s.dx;
        for (int x = s.xa; x < s.xb; ++x) S[x] += gc[x] * vq[x];
        if (l.grad_v)
          for (int x = s.xa; x < s.xb; ++x) gv[x] += gc[x] * a[x] * a[x];
      }
      for (int x = s.xa; x < s.xb; ++x)
        G[x] += 2.0f * (a[x] * a[x] * S[x] - gv_vout[x] * a[x]);
    }
    for (size_t i = 0; i < l.factors.size(); ++i)
      factor_bwd(l.factors[i], l.feat_grad[i], d, fr, s, G, sc.S.data(), k);
  }
}

// Per q-feature plane, whether a factor that reads it writes its cotangent: with
// ``writes``[i] (one per factor) for whether factor i does.
std::vector<char> qplanes_written(const Layout& l, const std::vector<char>& writes) {
  std::vector<char> want(l.d.Q, 0);
  for (size_t i = 0; i < l.factors.size(); ++i) {
    const Factor& f = l.factors[i];
    if (!writes[i]) continue;
    for (int c = 0; c < (f.from_x ? 0 : f.nq); ++c) want[f.q0 + c] = 1;
    if (f.code == kColorVar) want[f.q1] = 1;
  }
  return want;
}

ffi::Error Backward(ffi::ThreadPool thread_pool, F32 x, F32 v, F32 coef, F32 scal, F32 pf,
                    F32 qf, ffi::Buffer<ffi::S32> step, F32 out, F32 vout, F32 wsum, F32 g,
                    F32 gv, ffi::Span<const int32_t> layout, ffi::Span<const int32_t> taps,
                    ffi::Span<const float> tap_logw, ffi::Span<const int32_t> grads, R32 gx,
                    R32 gvar, R32 gcoef, R32 gscal, R32 gpf, R32 gqf) {
  Layout l = parse(layout);
  Inputs in{x.typed_data(), v.typed_data(), coef.typed_data(), scal.typed_data(),
            pf.typed_data(), qf.typed_data(), step.typed_data()};
  if (ffi::Error e = check(l, x.element_count(), step.element_count(), &in); e.failure())
    return e;
  if (ffi::Error e = parse_grads(grads, &l); e.failure()) return e;
  const std::vector<char> want_q = qplanes_written(l, l.feat_grad);
  const Dims& d = l.d;
  const int band_planes = d.C + d.Cv + d.Q;
  Layout ordered;
  const FusedRows* fz = use_fused() ? find_fused(l, true, &ordered) : nullptr;
  const BackwardRow row = fz ? fz->bwd : &backward_row;
  Layout& lr = fz ? ordered : l;
  // the fused rows write the features of every factor whose entry has cotangents
  std::vector<char> writes = lr.feat_grad;
  for (size_t i = 0; fz && i < writes.size(); ++i) writes[i] = fz->factors[i].grads;
  lr.writes_q = qplanes_written(lr, writes);
  // Outputs the caller did not ask for are left unwritten (it drops them); the others are
  // sums over the threads' overlapping bands.
  if (l.grad_x) std::fill_n(gx->typed_data(), gx->element_count(), 0.0f);
  if (l.grad_v) std::fill_n(gvar->typed_data(), gvar->element_count(), 0.0f);
  for (size_t b = 0; b < in.batch; ++b)
    for (int q = 0; q < d.Q; ++q)
      if (want_q[q]) std::fill_n(gqf->typed_data() + b * in.nq + q * d.hw(), d.hw(), 0.0f);
  Packed& packed = thread_packed();
  BackwardSinks& sinks = thread_sinks();
  for (size_t b = 0; b < in.batch; ++b) {
    const Taps tp(taps, tap_logw, in.step[b]);
    const Frame fr = pack_frame(d, in, b, tp.reach_x() + kLanes, packed, thread_pool);
    const int reach = tp.reach_y();
    const Cotangents ct{out.typed_data() + b * in.nx, vout.typed_data() + b * in.nv,
                        wsum.typed_data() + b * d.hw(), g.typed_data() + b * in.nx,
                        gv.typed_data() + b * in.nv};
    const int threads = thread_count(d.H);
    if (sinks.bands.size() < size_t(threads)) sinks.bands.resize(threads);
    std::vector<float*> bands(threads, nullptr);
    std::vector<int> band0(threads, 0), band_rows(threads, 0);
    // The p-side cotangents go straight to the outputs: each row is written by one thread.
    float* gp_coef = gcoef->typed_data() + b * in.nc;
    float* gp_pf = gpf->typed_data() + b * in.np;
    std::fill_n(gp_coef, in.nc, 0.0f);
    std::fill_n(gp_pf, in.np, 0.0f);
    // per thread, the scalars' cotangents summed over its rows
    std::vector<std::vector<double>> scalar_sums(threads, std::vector<double>(d.Ks, 0.0));
    parallel_chunks(d.H, threads, [&](int first, int last, int t) {
      band0[t] = first - reach;
      band_rows[t] = last - first + 2 * reach;
      // the feature planes no row writes are neither cleared nor read back
      const size_t bp = Sinks::band_plane(d, band_rows[t]);
      bands[t] = sinks.bands[t].reserve(band_planes * bp);
      for (int q = 0; q < band_planes; ++q)
        if (q < d.C + d.Cv || lr.writes_q[q - d.C - d.Cv])
          std::fill_n(bands[t] + q * bp, bp, 0.0f);
      std::vector<float> gsrow(size_t(d.Ks) * d.pitch, 0.0f);
      const Sinks k{gp_coef, gp_pf, bands[t], band0[t], band_rows[t], gsrow.data()};
      Scratch sc(d);
      std::vector<float> rows(size_t(d.C + d.Cv + 3) * d.pitch);
      for (int y = first; y < last; ++y) {
        row(lr, fr, tp, ct, y, sc, rows, k);
        // folded into doubles row by row, so that a float sums one row's taps only
        for (int j = 0; j < d.Ks; ++j) {
          float* r = gsrow.data() + size_t(j) * d.pitch;
          double sum = 0.0;
          for (int x = 0; x < d.W; ++x) sum += r[x];
          scalar_sums[t][j] += sum;
          std::fill_n(r, d.W, 0.0f);
        }
      }
    }, thread_pool);
    for (int j = 0; j < d.Ks; ++j) {
      double total = 0.0;
      for (int t = 0; t < threads; ++t) total += scalar_sums[t][j];
      gscal->typed_data()[b * in.ns + j] = float(total);
    }
    // Sum the bands into the planes (rows outside the image got no contribution), the output
    // rows split over the threads as the rows were.
    parallel_chunks(d.H, threads, [&](int y0, int y1, int) {
      for (int t = 0; t < threads; ++t) {
        const int lo = std::max(y0, band0[t]), hi = std::min(y1, band0[t] + band_rows[t]);
        if (!bands[t] || lo >= hi) continue;
        const size_t bp = Sinks::band_plane(d, band_rows[t]);
        const float* src = bands[t] + size_t(lo - band0[t]) * d.pitch;
        if (l.grad_x) unpack_add(d, src, bp, lo, hi - lo, d.C, gx->typed_data() + b * in.nx);
        if (l.grad_v)
          unpack_add(d, src + d.C * bp, bp, lo, hi - lo, d.Cv, gvar->typed_data() + b * in.nv);
        for (int q = 0; q < d.Q; ++q)
          if (want_q[q])
            unpack_add(d, src + (d.C + d.Cv + q) * bp, bp, lo, hi - lo, 1,
                       gqf->typed_data() + b * in.nq + q * d.hw());
      }
    }, thread_pool);
  }
  packed.release_if_large();
  sinks.release_if_large();
  return ffi::Error::Success();
}

}  // namespace jaxdenoise

using jaxdenoise::Backward;
using jaxdenoise::F32;
using jaxdenoise::Forward;

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxdenoiseWeightedSumFwd, Forward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<F32>()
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
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<F32>()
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
                                  .Attr<ffi::Span<const int32_t>>("grads")
                                  .Ret<F32>()
                                  .Ret<F32>()
                                  .Ret<F32>()
                                  .Ret<F32>()
                                  .Ret<F32>()
                                  .Ret<F32>());
