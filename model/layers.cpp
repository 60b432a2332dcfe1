#include "model/layers.h"

#include <cmath>
#include <numbers>
#include <type_traits>

#include "core/error.h"
#include "core/parallel.h"
#include "model/gemm.h"
#include "model/vecmath.h"

namespace covar {
namespace {

// Row-parallel loops split rows into fixed chunks (a function of the row count only).
constexpr int64_t kRowChunk = 64;
template <class F>
void for_row_chunks(int64_t rows, F&& body) {
  parallel_for_chunks(rows, kRowChunk, body);
}

// Sums over rows (parameter gradients), deterministic and parallel: rows are cut into fixed
// chunks of kSumRows; body(r0, r1, part) adds its rows, in order, into its own zeroed partial of
// `width` values; the partials are then added up in chunk order. Returns the totals (width
// values, in memory of the caller's frame f). The order depends on the shape only.
constexpr int64_t kSumRows = 256;
template <class T, class F>
const T* chunked_row_sum(Workspace::Frame& f, int64_t rows, int64_t width, F&& body) {
  const int64_t chunks = std::max<int64_t>(1, (rows + kSumRows - 1) / kSumRows);
  T* const part = f.zeros<T>((chunks + 1) * width);  // (chunks + 1, width): partials, then the totals
  parallel_for_chunks(rows, kSumRows, [&](int64_t r0, int64_t r1) { body(r0, r1, part + r0 / kSumRows * width); });
  T* total = part + chunks * width;
  for (int64_t c = 0; c < chunks; ++c)
    for (int64_t i = 0; i < width; ++i) total[i] += part[c * width + i];
  return total;
}

// Rows of the modulation table a row-to-table map refers to: max + 1.
inline int64_t table_rows(const int32_t* mod_row, int64_t rows) {
  int32_t m = 0;
  for (int64_t r = 0; r < rows; ++r) m = std::max(m, mod_row[r]);
  return int64_t(m) + 1;
}

}  // namespace

// ---- activations ------------------------------------------------------------------------------
// Float runs the packet forms of model/vecmath.h over fixed chunks in parallel (elementwise, so
// the split cannot change a result); double keeps libm for the gradient checks.

namespace {
constexpr int64_t kElemChunk = 16384;
template <class F>
void for_elem_chunks(int64_t n, F&& body) {
  parallel_for_chunks(n, kElemChunk, body);
}
// y = f(x) (forward) or dx += g(x, dy) (backward), float through packets.
template <class F>
void vec_forward(const float* x, float* y, int64_t n, F&& f) {
  for_elem_chunks(n, [&](int64_t i0, int64_t i1) {
    vm::map3(i1 - i0, x + i0, nullptr, nullptr, y + i0, [&](vm::Pf a, vm::Pf, vm::Pf) { return f(a); });
  });
}
template <class F>
void vec_backward(const float* x, const float* dy, float* dx, int64_t n, F&& g) {
  for_elem_chunks(n, [&](int64_t i0, int64_t i1) {
    vm::map3(i1 - i0, x + i0, dy + i0, dx + i0, dx + i0,
             [&](vm::Pf a, vm::Pf d, vm::Pf acc) { return vm::add(acc, g(a, d)); });
  });
}
}  // namespace

template <class T>
void gelu_tanh_forward(const T* x, T* y, int64_t n) {
  if constexpr (std::is_same_v<T, float>) {
    vec_forward(x, y, n, [](vm::Pf v) { return vm::gelu(v); });
  } else {
    const T k = T(std::sqrt(2.0 / std::numbers::pi)), c = T(0.044715);
    for (int64_t i = 0; i < n; ++i) {
      const T v = x[i];
      y[i] = T(0.5) * v * (T(1) + std::tanh(k * (v + c * v * v * v)));
    }
  }
}

template <class T>
void gelu_tanh_backward(const T* x, const T* dy, T* dx, int64_t n) {
  if constexpr (std::is_same_v<T, float>) {
    vec_backward(x, dy, dx, n, [](vm::Pf v, vm::Pf d) { return vm::gelu_grad(v, d); });
  } else {
    const T k = T(std::sqrt(2.0 / std::numbers::pi)), c = T(0.044715);
    for (int64_t i = 0; i < n; ++i) {
      const T v = x[i];
      const T th = std::tanh(k * (v + c * v * v * v));
      const T sech2 = T(1) - th * th;
      dx[i] += dy[i] * (T(0.5) * (T(1) + th) + T(0.5) * v * sech2 * k * (T(1) + T(3) * c * v * v));
    }
  }
}

template <class T>
void silu_forward(const T* x, T* y, int64_t n) {
  if constexpr (std::is_same_v<T, float>) {
    vec_forward(x, y, n, [](vm::Pf v) { return vm::silu(v); });
  } else {
    for (int64_t i = 0; i < n; ++i) y[i] = x[i] / (T(1) + std::exp(-x[i]));
  }
}

template <class T>
void silu_backward(const T* x, const T* dy, T* dx, int64_t n) {
  if constexpr (std::is_same_v<T, float>) {
    vec_backward(x, dy, dx, n, [](vm::Pf v, vm::Pf d) { return vm::silu_grad(v, d); });
  } else {
    for (int64_t i = 0; i < n; ++i) {
      const T s = T(1) / (T(1) + std::exp(-x[i]));
      dx[i] += dy[i] * s * (T(1) + x[i] * (T(1) - s));
    }
  }
}

namespace {
template <class T>
T softplus(T v) {
  return v > T(20) ? v : std::log1p(std::exp(v));
}
}  // namespace

template <class T>
void mish_forward(const T* x, T* y, int64_t n) {
  if constexpr (std::is_same_v<T, float>) {
    vec_forward(x, y, n, [](vm::Pf v) { return vm::mish(v); });
  } else {
    for (int64_t i = 0; i < n; ++i) y[i] = x[i] * std::tanh(softplus(x[i]));
  }
}

template <class T>
void mish_backward(const T* x, const T* dy, T* dx, int64_t n) {
  if constexpr (std::is_same_v<T, float>) {
    vec_backward(x, dy, dx, n, [](vm::Pf v, vm::Pf d) { return vm::mish_grad(v, d); });
  } else {
    for (int64_t i = 0; i < n; ++i) {
      const T v = x[i];
      const T th = std::tanh(softplus(v));
      const T sig = T(1) / (T(1) + std::exp(-v));
      dx[i] += dy[i] * (th + v * (T(1) - th * th) * sig);
    }
  }
}

// ---- Linear -----------------------------------------------------------------------------------

template <class T>
void Linear<T>::init(ParamArena<T>& a, const std::string& name, int in_features, int out_features, bool with_bias) {
  arena = &a;
  in = in_features;
  out = out_features;
  weight = a.add(name + ".weight", {out, in});
  a.mark_transposed(weight);
  bias = with_bias ? a.add(name + ".bias", {out}) : -1;
}

template <class T>
void Linear<T>::forward(const T* x, T* y, int64_t rows, int64_t ldx, int64_t ldy) const {
  forward_slice(0, out, x, y, rows, ldx < 0 ? in : ldx, ldy < 0 ? out : ldy);
}

template <class T>
void Linear<T>::backward(const T* x, const T* dy, T* dx, int64_t rows, int64_t ldx, int64_t ldy, bool add_dx) const {
  backward_slice(0, out, x, dy, dx, rows, ldx < 0 ? in : ldx, ldy < 0 ? out : ldy, add_dx);
}

template <class T>
void Linear<T>::forward_slice(int o0, int n, const T* x, T* y, int64_t rows, int64_t ldx, int64_t ldy) const {
  // y (R, n) = x (R, in) · W[o0:o0+n]ᵀ
  if (const T* wt = arena->transposed(weight))  // Wᵀ (in × out), kept while sampling
    gemm<T>(false, false, rows, n, in, x, ldx, wt + o0, out, y, ldy, false, arena->workspace());
  else
    gemm<T>(false, true, rows, n, in, x, ldx, arena->param(weight) + int64_t(o0) * in, in, y, ldy, false,
            arena->workspace());
  if (bias >= 0) {
    const T* b = arena->param(bias) + o0;
    for_row_chunks(rows, [&](int64_t r0, int64_t r1) {
      for (int64_t r = r0; r < r1; ++r)
        for (int o = 0; o < n; ++o) y[r * ldy + o] += b[o];
    });
  }
}

template <class T>
void Linear<T>::backward_slice(int o0, int n, const T* x, const T* dy, T* dx, int64_t rows, int64_t ldx, int64_t ldy,
                               bool add_dx) const {
  // dW[o0:o0+n] (n, in) += dyᵀ (n, R) · x (R, in)
  Workspace& ws = arena->workspace();
  gemm<T>(true, false, n, in, rows, dy, ldy, x, ldx, arena->grad(weight) + int64_t(o0) * in, in, true, ws);
  if (bias >= 0) {
    T* db = arena->grad(bias) + o0;
    Workspace::Frame f(ws);
    const T* sum = chunked_row_sum<T>(f, rows, n, [&](int64_t r0, int64_t r1, T* __restrict part) {
      for (int64_t r = r0; r < r1; ++r) {
        const T* __restrict d = dy + r * ldy;
        for (int o = 0; o < n; ++o) part[o] += d[o];
      }
    });
    for (int o = 0; o < n; ++o) db[o] += sum[o];
  }
  // dx (R, in) += (or =) dy (R, n) · W[o0:o0+n] (n, in)
  if (dx) gemm<T>(false, false, rows, in, n, dy, ldy, arena->param(weight) + int64_t(o0) * in, in, dx, ldx, add_dx, ws);
}

// ---- LayerNorm --------------------------------------------------------------------------------

template <class T>
void LayerNorm<T>::init(ParamArena<T>& a, const std::string& name, int d, bool affine, double e) {
  arena = &a;
  dim = d;
  eps = T(e);
  if (affine) {
    weight = a.add(name + ".weight", {d});
    bias = a.add(name + ".bias", {d});
  }
}

template <class T>
void LayerNorm<T>::forward(const T* x, T* y, T* mean, T* rstd, int64_t rows) const {
  const T* w = weight >= 0 ? arena->param(weight) : nullptr;
  const T* b = bias >= 0 ? arena->param(bias) : nullptr;
  for_row_chunks(rows, [&](int64_t r0, int64_t r1) {
    if constexpr (std::is_same_v<T, float>) {  // packets, in the fixed order of vm::reducen
      // Statistics, square roots, then the rows scaled: passes as in RMSNorm::forward.
      using vm::Pf;
      for (int64_t r = r0; r < r1; ++r) {
        const float* xr = x + r * dim;
        const float m = vm::reducen<1>(dim, {xr}, [](const auto& v) { return v[0]; }) / float(dim);
        const Pf pm = vm::set1(m);
        mean[r] = m;
        rstd[r] = vm::reducen<1>(dim, {xr},
                                 [&](const auto& v) {
                                   const Pf d = vm::sub(v[0], pm);
                                   return vm::mul(d, d);
                                 }) /
                  float(dim);
      }
      const Pf peps = vm::set1(eps), one = vm::set1(1.f);
      vm::mapn<1>(
          r1 - r0, {rstd + r0}, rstd + r0, [&](const auto& v) { return vm::div(one, vm::sqrt(vm::add(v[0], peps))); },
          1.f);
      for (int64_t r = r0; r < r1; ++r) {
        const float* xr = x + r * dim;
        const Pf pm = vm::set1(mean[r]), ps = vm::set1(rstd[r]);
        if (w)
          vm::mapn<3>(dim, {xr, w, b}, y + r * dim,
                      [&](const auto& v) { return vm::madd(vm::mul(vm::sub(v[0], pm), ps), v[1], v[2]); });
        else
          vm::mapn<1>(dim, {xr}, y + r * dim, [&](const auto& v) { return vm::mul(vm::sub(v[0], pm), ps); });
      }
      return;
    }
    for (int64_t r = r0; r < r1; ++r) {
      const T* xr = x + r * dim;
      T* yr = y + r * dim;
      T m = 0;
      for (int c = 0; c < dim; ++c) m += xr[c];
      m /= T(dim);
      T v = 0;
      for (int c = 0; c < dim; ++c) v += (xr[c] - m) * (xr[c] - m);
      v /= T(dim);
      const T s = T(1) / std::sqrt(v + eps);
      mean[r] = m;
      rstd[r] = s;
      for (int c = 0; c < dim; ++c) {
        const T n = (xr[c] - m) * s;
        yr[c] = w ? n * w[c] + b[c] : n;
      }
    }
  });
}

template <class T>
void LayerNorm<T>::backward(const T* x, const T* mean, const T* rstd, const T* dy, T* dx, int64_t rows) const {
  const T* w = weight >= 0 ? arena->param(weight) : nullptr;
  if (w) {
    T* dw = arena->grad(weight);
    T* db = arena->grad(bias);
    Workspace::Frame f(arena->workspace());
    const T* sum = chunked_row_sum<T>(f, rows, 2 * dim, [&](int64_t r0, int64_t r1, T* __restrict part) {
      T* __restrict pb = part + dim;
      for (int64_t r = r0; r < r1; ++r) {
        const T* __restrict xr = x + r * dim;
        const T* __restrict d = dy + r * dim;
        const T mu = mean[r], rs = rstd[r];
        for (int c = 0; c < dim; ++c) {
          const T n = (xr[c] - mu) * rs;
          part[c] += d[c] * n;
          pb[c] += d[c];
        }
      }
    });
    for (int c = 0; c < dim; ++c) dw[c] += sum[c], db[c] += sum[dim + c];
  }
  if (!dx) return;
  for_row_chunks(rows, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const T* xr = x + r * dim;
      const T* dyr = dy + r * dim;
      // dn = dy·w; dx = rstd · (dn − mean(dn) − n·mean(dn·n))
      if constexpr (std::is_same_v<T, float>) {  // packets, in the fixed order of vm::reducen
        using vm::Pf;
        const Pf pm = vm::set1(mean[r]), ps = vm::set1(rstd[r]);
        const auto dn = [&](const auto& v) { return w ? vm::mul(v[1], v[2]) : v[1]; };  // v: x, dy, w[, dx]
        const auto nrm = [&](const auto& v) { return vm::mul(vm::sub(v[0], pm), ps); };
        const float sum_dn = vm::reducen<3>(dim, {xr, dyr, w}, dn) / float(dim);
        const float sum_dn_n =
            vm::reducen<3>(dim, {xr, dyr, w}, [&](const auto& v) { return vm::mul(dn(v), nrm(v)); }) / float(dim);
        const Pf a = vm::set1(sum_dn), c = vm::set1(sum_dn_n);
        float* dxr = dx + r * dim;
        vm::mapn<4>(dim, {xr, dyr, w, dxr}, dxr,
                    [&](const auto& v) { return vm::madd(ps, vm::sub(vm::sub(dn(v), a), vm::mul(nrm(v), c)), v[3]); });
        continue;
      }
      T sum_dn = 0, sum_dn_n = 0;
      for (int c = 0; c < dim; ++c) {
        const T dn = w ? dyr[c] * w[c] : dyr[c];
        const T n = (xr[c] - mean[r]) * rstd[r];
        sum_dn += dn;
        sum_dn_n += dn * n;
      }
      sum_dn /= T(dim);
      sum_dn_n /= T(dim);
      for (int c = 0; c < dim; ++c) {
        const T dn = w ? dyr[c] * w[c] : dyr[c];
        const T n = (xr[c] - mean[r]) * rstd[r];
        dx[r * dim + c] += rstd[r] * (dn - sum_dn - n * sum_dn_n);
      }
    }
  });
}

// ---- RMSNorm ----------------------------------------------------------------------------------

template <class T>
void RMSNorm<T>::init(ParamArena<T>& a, const std::string& name, int d, double e) {
  arena = &a;
  dim = d;
  eps = T(e);
  weight = a.add(name + ".weight", {d});
}

template <class T>
void RMSNorm<T>::forward(const T* x, T* y, T* rrms, int64_t rows) const {
  const T* w = arena->param(weight);
  for_row_chunks(rows, [&](int64_t r0, int64_t r1) {
    if constexpr (std::is_same_v<T, float>) {  // packets, in the fixed order of vm::reducen
      // Three passes over the chunk's rows, so that each row's square root and division do not
      // hold up its own scaling (rows of a head are short: 32 values, two packets).
      for (int64_t r = r0; r < r1; ++r) {
        const float* xr = x + r * dim;
        rrms[r] = vm::reducen<1>(dim, {xr}, [](const auto& v) { return vm::mul(v[0], v[0]); });
      }
      const vm::Pf pdim = vm::set1(float(dim)), peps = vm::set1(eps), one = vm::set1(1.f);
      vm::mapn<1>(
          r1 - r0, {rrms + r0}, rrms + r0,
          [&](const auto& v) { return vm::div(one, vm::sqrt(vm::add(vm::div(v[0], pdim), peps))); }, 1.f);
      for (int64_t r = r0; r < r1; ++r) {
        const vm::Pf ps = vm::set1(rrms[r]);
        vm::mapn<2>(dim, {x + r * dim, w}, y + r * dim,
                    [&](const auto& v) { return vm::mul(vm::mul(v[0], ps), v[1]); });
      }
      return;
    }
    for (int64_t r = r0; r < r1; ++r) {
      const T* xr = x + r * dim;
      T ms = 0;
      for (int c = 0; c < dim; ++c) ms += xr[c] * xr[c];
      const T s = T(1) / std::sqrt(ms / T(dim) + eps);
      rrms[r] = s;
      for (int c = 0; c < dim; ++c) y[r * dim + c] = xr[c] * s * w[c];
    }
  });
}

template <class T>
void RMSNorm<T>::backward(const T* x, const T* rrms, const T* dy, T* dx, int64_t rows) const {
  const T* w = arena->param(weight);
  T* dw = arena->grad(weight);
  Workspace::Frame f(arena->workspace());
  const T* sum = chunked_row_sum<T>(f, rows, dim, [&](int64_t r0, int64_t r1, T* __restrict part) {
    for (int64_t r = r0; r < r1; ++r) {
      const T* __restrict d = dy + r * dim;
      const T* __restrict xr = x + r * dim;
      const T s = rrms[r];
      for (int c = 0; c < dim; ++c) part[c] += d[c] * xr[c] * s;
    }
  });
  for (int c = 0; c < dim; ++c) dw[c] += sum[c];
  if (!dx) return;
  for_row_chunks(rows, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const T* xr = x + r * dim;
      const T* dyr = dy + r * dim;
      const T s = rrms[r];
      if constexpr (std::is_same_v<T, float>) {  // packets, in the fixed order of vm::reducen
        const float d =
            vm::reducen<3>(dim, {dyr, w, xr}, [](const auto& v) { return vm::mul(vm::mul(v[0], v[1]), v[2]); });
        const vm::Pf ps = vm::set1(s), pk = vm::set1(s * s * s * d / float(dim));
        float* dxr = dx + r * dim;
        vm::mapn<4>(dim, {dyr, w, xr, dxr}, dxr,
                    [&](const auto& v) { return vm::sub(vm::madd(vm::mul(v[0], v[1]), ps, v[3]), vm::mul(v[2], pk)); });
        continue;
      }
      T dot = 0;  // Σ dn·x with dn = dy·w
      for (int c = 0; c < dim; ++c) dot += dyr[c] * w[c] * xr[c];
      const T k = s * s * s * dot / T(dim);
      for (int c = 0; c < dim; ++c) dx[r * dim + c] += dyr[c] * w[c] * s - xr[c] * k;
    }
  });
}

// ---- Embedding --------------------------------------------------------------------------------

template <class T>
void Embedding<T>::init(ParamArena<T>& a, const std::string& name, int v, int d) {
  arena = &a;
  vocab = v;
  dim = d;
  weight = a.add(name + ".weight", {v, d});
}

template <class T>
void Embedding<T>::forward(const int32_t* ids, T* y, int64_t n) const {
  const T* w = arena->param(weight);
  for (int64_t i = 0; i < n; ++i) {
    COVAR_ASSERT(ids[i] >= 0 && ids[i] < vocab, "token id {} outside vocabulary {}", ids[i], vocab);
    std::copy(w + int64_t(ids[i]) * dim, w + int64_t(ids[i] + 1) * dim, y + i * dim);
  }
}

template <class T>
void Embedding<T>::backward(const int32_t* ids, const T* dy, int64_t n) const {
  T* dw = arena->grad(weight);
  for (int64_t i = 0; i < n; ++i)
    for (int c = 0; c < dim; ++c) dw[int64_t(ids[i]) * dim + c] += dy[i * dim + c];
}

// ---- modulation -------------------------------------------------------------------------------

template <class T>
void modulate_forward(const T* x, const T* shift, const T* scale, int64_t ld, const int32_t* mod_row, T* y,
                      int64_t rows, int64_t C) {
  for_row_chunks(rows, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t m = mod_row[r];
      const T* __restrict sh = shift + m * ld;
      const T* __restrict sc = scale + m * ld;
      const T* __restrict xr = x + r * C;
      T* __restrict yr = y + r * C;
      for (int64_t c = 0; c < C; ++c) yr[c] = xr[c] * (T(1) + sc[c]) + sh[c];
    }
  });
}

template <class T>
void modulate_backward(const T* x, const T* scale, int64_t ld, const int32_t* mod_row, const T* dy, T* dx, T* dshift,
                       T* dscale, int64_t rows, int64_t C, Workspace& ws) {
  // partial (table row m, [dshift | dscale]) per chunk; dx is elementwise.
  const int64_t M = table_rows(mod_row, rows);
  Workspace::Frame f(ws);
  // Each row's loops through restrict pointers, so that they vectorise (the same operations per
  // element, so the same bits).
  const T* sum = chunked_row_sum<T>(f, rows, M * 2 * C, [&](int64_t r0, int64_t r1, T* part) {
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t m = mod_row[r];
      const T* __restrict sc = scale + m * ld;
      const T* __restrict g = dy + r * C;
      const T* __restrict xr = x + r * C;
      T* __restrict ps = part + m * 2 * C;
      T* __restrict pc = ps + C;
      if (dx) {
        T* __restrict d = dx + r * C;
        for (int64_t c = 0; c < C; ++c) d[c] += g[c] * (T(1) + sc[c]);
      }
      for (int64_t c = 0; c < C; ++c) {
        ps[c] += g[c];
        pc[c] += g[c] * xr[c];
      }
    }
  });
  for (int64_t m = 0; m < M; ++m)
    for (int64_t c = 0; c < C; ++c) {
      if (dshift) dshift[m * ld + c] += sum[m * 2 * C + c];
      if (dscale) dscale[m * ld + c] += sum[m * 2 * C + C + c];
    }
}

template <class T>
void gated_residual_forward(const T* y, const T* gate, int64_t ld, const int32_t* mod_row, T* out, int64_t rows,
                            int64_t C) {
  for_row_chunks(rows, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const T* __restrict g = gate + int64_t(mod_row[r]) * ld;
      const T* __restrict yr = y + r * C;
      T* __restrict o = out + r * C;
      for (int64_t c = 0; c < C; ++c) o[c] += g[c] * yr[c];
    }
  });
}

template <class T>
void gated_residual_backward(const T* y, const T* gate, int64_t ld, const int32_t* mod_row, const T* dout, T* dy,
                             T* dgate, int64_t rows, int64_t C, Workspace& ws) {
  const int64_t M = table_rows(mod_row, rows);
  Workspace::Frame f(ws);
  const T* sum = chunked_row_sum<T>(f, rows, M * C, [&](int64_t r0, int64_t r1, T* part) {
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t m = mod_row[r];
      const T* __restrict g = gate + m * ld;
      const T* __restrict d = dout + r * C;
      const T* __restrict yr = y + r * C;
      T* __restrict pg = part + m * C;
      if (dy) {
        T* __restrict dyr = dy + r * C;
        for (int64_t c = 0; c < C; ++c) dyr[c] += g[c] * d[c];
      }
      for (int64_t c = 0; c < C; ++c) pg[c] += d[c] * yr[c];
    }
  });
  if (dgate)
    for (int64_t m = 0; m < M; ++m)
      for (int64_t c = 0; c < C; ++c) dgate[m * ld + c] += sum[m * C + c];
}

// ---- timestep embedding -----------------------------------------------------------------------

template <class T>
void timestep_embedding_forward(const T* t, T* y, int64_t n, int dim, double max_period) {
  const int half = dim / 2;
  for (int64_t i = 0; i < n; ++i) {
    for (int k = 0; k < half; ++k) {
      const double f = std::exp(-std::log(max_period) * k / half);
      const double a = double(t[i]) * f;
      y[i * dim + k] = T(std::cos(a));
      y[i * dim + half + k] = T(std::sin(a));
    }
    if (dim % 2) y[i * dim + dim - 1] = T(0);
  }
}

template <class T>
void timestep_embedding_backward(const T* t, const T* dy, T* dt, int64_t n, int dim, double max_period) {
  const int half = dim / 2;
  for (int64_t i = 0; i < n; ++i) {
    double g = 0;
    for (int k = 0; k < half; ++k) {
      const double f = std::exp(-std::log(max_period) * k / half);
      const double a = double(t[i]) * f;
      g += -std::sin(a) * f * double(dy[i * dim + k]) + std::cos(a) * f * double(dy[i * dim + half + k]);
    }
    dt[i] += T(g);
  }
}

// ---- patchify ---------------------------------------------------------------------------------

namespace {
// Calls fn(video_index, token_index) for every element, in token order.
template <class F>
void for_each_patch_element(const PatchGrid& g, F&& fn) {
  const int p = g.patch, gh = g.gh(), gw = g.gw(), S = g.tokens_per_frame(), P = g.patch_dim();
  for (int64_t bf = 0; bf < int64_t(g.batch) * g.frames; ++bf)
    for (int ty = 0; ty < gh; ++ty)
      for (int tx = 0; tx < gw; ++tx) {
        const int64_t tok = (bf * S + ty * gw + tx) * P;
        for (int c = 0; c < g.channels; ++c)
          for (int py = 0; py < p; ++py)
            for (int px = 0; px < p; ++px) {
              const int64_t v = ((bf * g.channels + c) * g.height + ty * p + py) * g.width + tx * p + px;
              fn(v, tok + (c * p + py) * p + px);
            }
      }
}
}  // namespace

template <class T>
void patchify(const PatchGrid& g, const T* video, T* tokens) {
  for_each_patch_element(g, [&](int64_t v, int64_t t) { tokens[t] = video[v]; });
}
template <class T>
void unpatchify(const PatchGrid& g, const T* tokens, T* video) {
  for_each_patch_element(g, [&](int64_t v, int64_t t) { video[v] = tokens[t]; });
}
template <class T>
void patchify_backward(const PatchGrid& g, const T* dtokens, T* dvideo) {
  for_each_patch_element(g, [&](int64_t v, int64_t t) { dvideo[v] += dtokens[t]; });
}
template <class T>
void unpatchify_backward(const PatchGrid& g, const T* dvideo, T* dtokens) {
  for_each_patch_element(g, [&](int64_t v, int64_t t) { dtokens[t] += dvideo[v]; });
}

// ---- masked MSE -------------------------------------------------------------------------------

template <class T>
double masked_mse_forward(const T* pred, const T* target, const T* mask, int64_t rows, int64_t D) {
  double sum = 0, count = 0;
  for (int64_t r = 0; r < rows; ++r) {
    const double m = mask ? double(mask[r]) : 1.0;
    if (m == 0) continue;
    double s = 0;
    for (int64_t d = 0; d < D; ++d) {
      const double e = double(pred[r * D + d]) - double(target[r * D + d]);
      s += e * e;
    }
    sum += m * s;
    count += m;
  }
  return count > 0 ? sum / (count * double(D)) : 0.0;
}

template <class T>
void masked_mse_backward(const T* pred, const T* target, const T* mask, int64_t rows, int64_t D, double dloss,
                         T* dpred) {
  double count = 0;
  for (int64_t r = 0; r < rows; ++r) count += mask ? double(mask[r]) : 1.0;
  if (count <= 0) return;
  const double k = 2.0 * dloss / (count * double(D));
  for (int64_t r = 0; r < rows; ++r) {
    const double m = mask ? double(mask[r]) : 1.0;
    if (m == 0) continue;
    for (int64_t d = 0; d < D; ++d)
      dpred[r * D + d] += T(k * m * (double(pred[r * D + d]) - double(target[r * D + d])));
  }
}

// ---- instantiations ---------------------------------------------------------------------------

#define COVAR_INSTANTIATE(T)                                                                                       \
  template void gelu_tanh_forward<T>(const T*, T*, int64_t);                                                       \
  template void gelu_tanh_backward<T>(const T*, const T*, T*, int64_t);                                            \
  template void silu_forward<T>(const T*, T*, int64_t);                                                            \
  template void silu_backward<T>(const T*, const T*, T*, int64_t);                                                 \
  template void mish_forward<T>(const T*, T*, int64_t);                                                            \
  template void mish_backward<T>(const T*, const T*, T*, int64_t);                                                 \
  template struct Linear<T>;                                                                                       \
  template struct LayerNorm<T>;                                                                                    \
  template struct RMSNorm<T>;                                                                                      \
  template struct Embedding<T>;                                                                                    \
  template void modulate_forward<T>(const T*, const T*, const T*, int64_t, const int32_t*, T*, int64_t, int64_t);  \
  template void modulate_backward<T>(const T*, const T*, int64_t, const int32_t*, const T*, T*, T*, T*, int64_t,   \
                                     int64_t, Workspace&);                                                         \
  template void gated_residual_forward<T>(const T*, const T*, int64_t, const int32_t*, T*, int64_t, int64_t);      \
  template void gated_residual_backward<T>(const T*, const T*, int64_t, const int32_t*, const T*, T*, T*, int64_t, \
                                           int64_t, Workspace&);                                                   \
  template void timestep_embedding_forward<T>(const T*, T*, int64_t, int, double);                                 \
  template void timestep_embedding_backward<T>(const T*, const T*, T*, int64_t, int, double);                      \
  template void patchify<T>(const PatchGrid&, const T*, T*);                                                       \
  template void unpatchify<T>(const PatchGrid&, const T*, T*);                                                     \
  template void patchify_backward<T>(const PatchGrid&, const T*, T*);                                              \
  template void unpatchify_backward<T>(const PatchGrid&, const T*, T*);                                            \
  template double masked_mse_forward<T>(const T*, const T*, const T*, int64_t, int64_t);                           \
  template void masked_mse_backward<T>(const T*, const T*, const T*, int64_t, int64_t, double, T*);

COVAR_INSTANTIATE(float)
COVAR_INSTANTIATE(double)
#undef COVAR_INSTANTIATE

}  // namespace covar
