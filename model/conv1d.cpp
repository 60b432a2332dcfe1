#include "model/conv1d.h"

#include <cmath>
#include <utility>
#include <vector>

#include "core/error.h"
#include "model/gemm.h"

namespace covar {

namespace {
// y (C, T) += bias (C), each channel's value along its row.
template <class T>
void add_channel_bias(T* y, const T* bias, int channels, int len) {
  for (int o = 0; o < channels; ++o)
    for (int t = 0; t < len; ++t) y[int64_t(o) * len + t] += bias[o];
}

// The fields both convolutions share, and their parameters: the weight of weight_shape (PyTorch's
// layout of each), a bias (co) when asked.
template <class Conv, class T>
void init_conv(Conv& c, ParamArena<T>& a, const std::string& name, int ci, int co, int k, int s, int p, bool with_bias,
               std::vector<int64_t> weight_shape) {
  c.arena = &a;
  c.cin = ci;
  c.cout = co;
  c.kernel = k;
  c.stride = s;
  c.pad = p;
  c.weight = a.add(name + ".weight", std::move(weight_shape));
  c.bias = with_bias ? a.add(name + ".bias", {co}) : -1;
}
}  // namespace

// ---- Conv1d -----------------------------------------------------------------------------------

template <class T>
void Conv1d<T>::init(ParamArena<T>& a, const std::string& name, int ci, int co, int k, int s, int p, bool with_bias) {
  init_conv(*this, a, name, ci, co, k, s, p, with_bias, {co, ci, k});
}

namespace {
// cols (Cin·K, Tout)[ci·K + k, t] = x[ci, t·stride − pad + k] (0 outside).
template <class T>
void im2col(const T* x, T* cols, int cin, int tin, int kernel, int stride, int pad, int tout) {
  for (int ci = 0; ci < cin; ++ci)
    for (int k = 0; k < kernel; ++k) {
      T* row = cols + (int64_t(ci) * kernel + k) * tout;
      for (int t = 0; t < tout; ++t) {
        const int s = t * stride - pad + k;
        row[t] = (s >= 0 && s < tin) ? x[int64_t(ci) * tin + s] : T(0);
      }
    }
}
template <class T>
void col2im_add(const T* cols, T* x, int cin, int tin, int kernel, int stride, int pad, int tout) {
  for (int ci = 0; ci < cin; ++ci)
    for (int k = 0; k < kernel; ++k) {
      const T* row = cols + (int64_t(ci) * kernel + k) * tout;
      for (int t = 0; t < tout; ++t) {
        const int s = t * stride - pad + k;
        if (s >= 0 && s < tin) x[int64_t(ci) * tin + s] += row[t];
      }
    }
}
}  // namespace

template <class T>
void Conv1d<T>::forward(const T* x, T* y, int B, int tin, Buf<T>& cols) const {
  const int tout = out_len(tin);
  const int64_t ck = int64_t(cin) * kernel;
  cols.resize(ck * tout);
  const T* w = arena->param(weight);
  for (int b = 0; b < B; ++b) {
    im2col(x + int64_t(b) * cin * tin, cols.data(), cin, tin, kernel, stride, pad, tout);
    T* yb = y + int64_t(b) * cout * tout;
    gemm<T>(false, false, cout, tout, ck, w, cols.data(), yb, false, arena->workspace());  // (Cout, Tout)
    if (bias >= 0) add_channel_bias(yb, arena->param(bias), cout, tout);
  }
}

template <class T>
void Conv1d<T>::backward(const T* x, const T* dy, T* dx, int B, int tin, Buf<T>& cols) const {
  const int tout = out_len(tin);
  const int64_t ck = int64_t(cin) * kernel;
  Workspace& ws = arena->workspace();
  Workspace::Frame f(ws);
  T* const dcols = dx ? f.take<T>(ck * tout) : nullptr;
  cols.resize(ck * tout);
  const T* w = arena->param(weight);
  T* dw = arena->grad(weight);
  for (int b = 0; b < B; ++b) {
    const T* dyb = dy + int64_t(b) * cout * tout;
    im2col(x + int64_t(b) * cin * tin, cols.data(), cin, tin, kernel, stride, pad, tout);
    gemm<T>(false, true, cout, ck, tout, dyb, cols.data(), dw, true, ws);  // dW += dy · colsᵀ
    if (bias >= 0) {
      T* db = arena->grad(bias);
      for (int o = 0; o < cout; ++o)
        for (int t = 0; t < tout; ++t) db[o] += dyb[int64_t(o) * tout + t];
    }
    if (dx) {
      gemm<T>(true, false, ck, tout, cout, w, dyb, dcols, false, ws);  // dcols = Wᵀ · dy
      col2im_add(dcols, dx + int64_t(b) * cin * tin, cin, tin, kernel, stride, pad, tout);
    }
  }
}

// ---- ConvTranspose1d --------------------------------------------------------------------------

template <class T>
void ConvTranspose1d<T>::init(ParamArena<T>& a, const std::string& name, int ci, int co, int k, int s, int p,
                              bool with_bias) {
  init_conv(*this, a, name, ci, co, k, s, p, with_bias, {ci, co, k});
}

// y[co, t·stride − pad + k] += Σ_ci x[ci, t] · w[ci, co, k]: the adjoint of Conv1d's im2col with
// (Tin ↔ Tout) exchanged. cols (Cout·K, Tin) = Wᵀ (Cout·K, Cin) · x (Cin, Tin), scattered.
template <class T>
void ConvTranspose1d<T>::forward(const T* x, T* y, int B, int tin, Buf<T>& cols) const {
  const int tout = out_len(tin);
  const int64_t ck = int64_t(cout) * kernel;
  cols.resize(ck * tin);
  const T* w = arena->param(weight);  // (Cin, Cout·K)
  for (int b = 0; b < B; ++b) {
    T* yb = y + int64_t(b) * cout * tout;
    gemm<T>(true, false, ck, tin, cin, w, x + int64_t(b) * cin * tin, cols.data(), false, arena->workspace());
    std::fill(yb, yb + int64_t(cout) * tout, T(0));
    col2im_add(cols.data(), yb, cout, tout, kernel, stride, pad, tin);
    if (bias >= 0) add_channel_bias(yb, arena->param(bias), cout, tout);
  }
}

template <class T>
void ConvTranspose1d<T>::backward(const T* x, const T* dy, T* dx, int B, int tin, Buf<T>& cols) const {
  const int tout = out_len(tin);
  const int64_t ck = int64_t(cout) * kernel;
  cols.resize(ck * tin);
  const T* w = arena->param(weight);
  T* dw = arena->grad(weight);
  for (int b = 0; b < B; ++b) {
    const T* dyb = dy + int64_t(b) * cout * tout;
    im2col(dyb, cols.data(), cout, tout, kernel, stride, pad, tin);  // dcols (Cout·K, Tin)
    const T* xb = x + int64_t(b) * cin * tin;
    gemm<T>(false, true, cin, ck, tin, xb, cols.data(), dw, true, arena->workspace());  // dW += x · dcolsᵀ
    if (dx) gemm<T>(false, false, cin, tin, ck, w, cols.data(), dx + int64_t(b) * cin * tin, true, arena->workspace());
    if (bias >= 0) {
      T* db = arena->grad(bias);
      for (int o = 0; o < cout; ++o)
        for (int t = 0; t < tout; ++t) db[o] += dyb[int64_t(o) * tout + t];
    }
  }
}

// ---- GroupNorm --------------------------------------------------------------------------------

template <class T>
void GroupNorm<T>::init(ParamArena<T>& a, const std::string& name, int g, int c, double e) {
  COVAR_ASSERT(c % g == 0, "GroupNorm '{}': {} channels do not split into {} groups", name, c, g);
  arena = &a;
  groups = g;
  channels = c;
  eps = T(e);
  weight = a.add(name + ".weight", {c});
  bias = a.add(name + ".bias", {c});
}

template <class T>
void GroupNorm<T>::forward(const T* x, T* y, T* mean, T* rstd, int B, int len) const {
  const int cg = channels / groups;
  const int64_t n = int64_t(cg) * len;
  const T* w = arena->param(weight);
  const T* bb = arena->param(bias);
  for (int b = 0; b < B; ++b)
    for (int g = 0; g < groups; ++g) {
      const int64_t off = (int64_t(b) * channels + int64_t(g) * cg) * len;
      T m = 0;
      for (int64_t i = 0; i < n; ++i) m += x[off + i];
      m /= T(n);
      T v = 0;
      for (int64_t i = 0; i < n; ++i) v += (x[off + i] - m) * (x[off + i] - m);
      v /= T(n);
      const T s = T(1) / std::sqrt(v + eps);
      mean[b * groups + g] = m;
      rstd[b * groups + g] = s;
      for (int c = 0; c < cg; ++c) {
        const int ch = g * cg + c;
        for (int t = 0; t < len; ++t) {
          const int64_t i = off + int64_t(c) * len + t;
          y[i] = (x[i] - m) * s * w[ch] + bb[ch];
        }
      }
    }
}

template <class T>
void GroupNorm<T>::backward(const T* x, const T* mean, const T* rstd, const T* dy, T* dx, int B, int len) const {
  const int cg = channels / groups;
  const int64_t n = int64_t(cg) * len;
  const T* w = arena->param(weight);
  T* dw = arena->grad(weight);
  T* db = arena->grad(bias);
  for (int b = 0; b < B; ++b)
    for (int g = 0; g < groups; ++g) {
      const int64_t off = (int64_t(b) * channels + int64_t(g) * cg) * len;
      const T m = mean[b * groups + g], s = rstd[b * groups + g];
      T sum_dn = 0, sum_dn_n = 0;
      for (int c = 0; c < cg; ++c) {
        const int ch = g * cg + c;
        for (int t = 0; t < len; ++t) {
          const int64_t i = off + int64_t(c) * len + t;
          const T nrm = (x[i] - m) * s;
          dw[ch] += dy[i] * nrm;
          db[ch] += dy[i];
          const T dn = dy[i] * w[ch];
          sum_dn += dn;
          sum_dn_n += dn * nrm;
        }
      }
      if (!dx) continue;
      sum_dn /= T(n);
      sum_dn_n /= T(n);
      for (int c = 0; c < cg; ++c) {
        const int ch = g * cg + c;
        for (int t = 0; t < len; ++t) {
          const int64_t i = off + int64_t(c) * len + t;
          const T nrm = (x[i] - m) * s;
          dx[i] += s * (dy[i] * w[ch] - sum_dn - nrm * sum_dn_n);
        }
      }
    }
}

template struct Conv1d<float>;
template struct Conv1d<double>;
template struct ConvTranspose1d<float>;
template struct ConvTranspose1d<double>;
template struct GroupNorm<float>;
template struct GroupNorm<double>;

}  // namespace covar
