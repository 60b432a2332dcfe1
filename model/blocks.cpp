#include "model/blocks.h"

#include <algorithm>

#include "core/error.h"

namespace covar {

template <class T>
void Mlp<T>::init(ParamArena<T>& a, const std::string& name, int in, int hidden, int out) {
  fc1.init(a, name + ".fc1", in, hidden);
  fc2.init(a, name + ".fc2", hidden, out);
}

template <class T>
void Mlp<T>::forward(const T* x, T* y, int64_t rows) {
  pre.resize(rows * fc1.out);
  act.resize(rows * fc1.out);
  fc1.forward(x, pre.data(), rows);
  gelu_tanh_forward(pre.data(), act.data(), rows * fc1.out);
  fc2.forward(act.data(), y, rows);
}

template <class T>
void Mlp<T>::backward(const T* x, const T* dy, T* dx, int64_t rows) {
  Workspace::Frame f(fc1.arena->workspace());
  T* dact = f.take<T>(rows * fc1.out);
  fc2.backward(act.data(), dy, dact, rows, -1, -1, /*add_dx=*/false);
  T* dpre = f.zeros<T>(rows * fc1.out);
  gelu_tanh_backward(pre.data(), dact, dpre, rows * fc1.out);
  fc1.backward(x, dpre, dx, rows);
}

template <class T>
void TimestepEmbedder<T>::init(ParamArena<T>& a, const std::string& name, int dim, int fd) {
  freq_dim = fd;
  fc1.init(a, name + ".mlp.0", fd, dim);
  fc2.init(a, name + ".mlp.2", dim, dim);
}

template <class T>
void TimestepEmbedder<T>::forward(const T* t, T* y, int64_t n) {
  freq.resize(n * freq_dim);
  Workspace::Frame f(fc1.arena->workspace());
  T* scaled = f.take<T>(n);
  for (int64_t i = 0; i < n; ++i) scaled[i] = t[i] * T(1000);
  timestep_embedding_forward(scaled, freq.data(), n, freq_dim);
  pre.resize(n * fc1.out);
  act.resize(n * fc1.out);
  fc1.forward(freq.data(), pre.data(), n);
  silu_forward(pre.data(), act.data(), n * fc1.out);
  fc2.forward(act.data(), y, n);
}

template <class T>
void TimestepEmbedder<T>::backward(const T* dy, int64_t n) {
  Workspace::Frame f(fc1.arena->workspace());
  T* dact = f.zeros<T>(n * fc1.out);
  T* dpre = f.zeros<T>(n * fc1.out);
  fc2.backward(act.data(), dy, dact, n);
  silu_backward(pre.data(), dact, dpre, n * fc1.out);
  fc1.backward(freq.data(), dpre, nullptr, n);
}

template <class T>
void ModulatedNorm<T>::init(ParamArena<T>& a, int d) {
  dim = d;
  norm.arena = &a;
  norm.dim = d;
}

template <class T>
void ModulatedNorm<T>::forward(const T* x_in, int64_t rows, const T* shift, const T* scale, int64_t ld,
                               const int32_t* mod_row) {
  const T* src = keep_for_backward(*norm.arena, x_in, rows * dim, x);
  mean.resize(rows);
  rstd.resize(rows);
  n.resize(rows * dim);
  h.resize(rows * dim);
  norm.forward(src, n.data(), mean.data(), rstd.data(), rows);
  modulate_forward(n.data(), shift, scale, ld, mod_row, h.data(), rows, dim);
}

template <class T>
void ModulatedNorm<T>::backward(const T* dh, T* dx, const T* scale, T* dshift, T* dscale, int64_t ld,
                                const int32_t* mod_row, int64_t rows, Workspace& ws) {
  COVAR_ASSERT(x.size() == size_t(rows * dim), "modulated norm backward without its forward's input");
  Workspace::Frame f(ws);
  T* dn = f.zeros<T>(rows * dim);
  modulate_backward(n.data(), scale, ld, mod_row, dh, dn, dshift, dscale, rows, dim, ws);
  norm.backward(x.data(), mean.data(), rstd.data(), dn, dx, rows);
}

template <class T>
void ModTable<T>::init(ParamArena<T>& a, const std::string& name, int k, int d) {
  arena = &a;
  parts = k;
  dim = d;
  table = a.add(name, {k, d});
}

template <class T>
void ModTable<T>::forward(const T* tmod, int64_t rows2) {
  const int64_t w = ld();
  mod.resize(rows2 * w);
  dmod.assign(rows2 * w, T(0));
  const T* tab = arena->param(table);
  for (int64_t r = 0; r < rows2; ++r)
    for (int64_t c = 0; c < w; ++c) mod[r * w + c] = tab[c] + tmod[r * w + c];
}

template <class T>
void ModTable<T>::backward(T* dtmod, int64_t rows2) {
  const int64_t w = ld();
  T* dtab = arena->grad(table);
  for (int64_t r = 0; r < rows2; ++r)
    for (int64_t c = 0; c < w; ++c) {
      dtab[c] += dmod[r * w + c];
      if (dtmod) dtmod[r * w + c] += dmod[r * w + c];
    }
}

template struct Mlp<float>;
template struct Mlp<double>;
template struct TimestepEmbedder<float>;
template struct TimestepEmbedder<double>;
template struct ModulatedNorm<float>;
template struct ModulatedNorm<double>;
template struct ModTable<float>;
template struct ModTable<double>;

}  // namespace covar
