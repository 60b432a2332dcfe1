// Building blocks shared by the video DiT, the action branch, the text encoder and the
// refinement model: MLP, timestep embedder, the adaLN pre-norm input, and the modulation table.
#pragma once

#include <string>

#include "model/layers.h"

namespace covar {

// fc1 (C → hidden) → GELU(tanh) → fc2 (hidden → C). x (R, C) -> y (R, C_out).
template <class T>
struct Mlp {
  Linear<T> fc1, fc2;
  Buf<T> pre, act;  // (R, hidden)

  void init(ParamArena<T>& a, const std::string& name, int in, int hidden, int out);
  void forward(const T* x, T* y, int64_t rows);
  void backward(const T* x, const T* dy, T* dx, int64_t rows);
};

// t (n) -> sinusoidal(freq_dim) -> Linear(freq_dim, C) -> SiLU -> Linear(C, C) (Open-Sora's
// TimestepEmbedder; names t_embedder.mlp.0 / mlp.2). t is fed as t·1000 like Open-Sora.
template <class T>
struct TimestepEmbedder {
  Linear<T> fc1, fc2;
  int freq_dim = 256;
  Buf<T> freq, pre, act;

  void init(ParamArena<T>& a, const std::string& name, int dim, int freq_dim);
  void forward(const T* t, T* y, int64_t n);
  void backward(const T* dy, int64_t n);  // no gradient flows to t
};

// The input src[0, n) of a forward whose backward reads it again after the caller has changed it:
// copied into `kept`, whose data is returned; in a forward-only pass (ParamArena::forward_only)
// src itself, with `kept` emptied so that a backward would stop.
template <class T>
const T* keep_for_backward(const ParamArena<T>& a, const T* src, int64_t n, Buf<T>& kept) {
  if (a.forward_only()) {
    kept.clear();
    return src;
  }
  kept.assign(src, src + n);
  return kept.data();
}

// adaLN input: h = LayerNorm(x) (no affine) · (1 + scale) + shift, modulation row per token.
// Keeps what backward needs: the input, its statistics, and h.
template <class T>
struct ModulatedNorm {
  LayerNorm<T> norm;
  Buf<T> x, mean, rstd, n, h;  // x, n, h (R, C); mean, rstd (R)
  int dim = 0;

  void init(ParamArena<T>& a, int dim);
  // Keeps x_in for the backward pass (keep_for_backward: the caller's stream changes next).
  void forward(const T* x_in, int64_t rows, const T* shift, const T* scale, int64_t ld, const int32_t* mod_row);
  // dx += ∂/∂x; dshift, dscale accumulate into the modulation gradient table (same ld).
  void backward(const T* dh, T* dx, const T* scale, T* dshift, T* dscale, int64_t ld, const int32_t* mod_row,
                int64_t rows, Workspace& ws);
};

// The per-block adaLN-single table: mod (2B, K·C) = table (K, C) + tmod (2B, K·C), rows 0..B-1
// for the sample's timestep, B..2B-1 for timestep 0 (condition tokens).
template <class T>
struct ModTable {
  ParamArena<T>* arena = nullptr;
  int table = -1;
  int parts = 6, dim = 0;
  Buf<T> mod, dmod;

  void init(ParamArena<T>& a, const std::string& name, int parts, int dim);
  void forward(const T* tmod, int64_t rows2);  // fills mod; zeroes dmod
  void backward(T* dtmod, int64_t rows2);      // table grad += Σ dmod; dtmod += dmod
  const T* part(int k) const { return mod.data() + int64_t(k) * dim; }
  T* dpart(int k) { return dmod.data() + int64_t(k) * dim; }
  int64_t ld() const { return int64_t(parts) * dim; }
};

}  // namespace covar
