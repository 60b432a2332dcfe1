// The numerical core's layers. Each has forward and backward side by side; backward reads what
// forward cached (or the inputs the caller keeps) and ACCUMULATES into parameter gradients and
// into the input gradient `dx` (callers zero what they need zeroed). Sizes are explicit
// arguments; buffers are row-major with their shapes in comments.
#pragma once

#include <cstdint>
#include <string>

#include "model/arena.h"
#include "model/tensor.h"

namespace covar {

// ---- elementwise activations: y = f(x), n elements; dx += f'(x) · dy -------------------------
template <class T>
void gelu_tanh_forward(const T* x, T* y, int64_t n);
template <class T>
void gelu_tanh_backward(const T* x, const T* dy, T* dx, int64_t n);
template <class T>
void silu_forward(const T* x, T* y, int64_t n);
template <class T>
void silu_backward(const T* x, const T* dy, T* dx, int64_t n);
template <class T>
void mish_forward(const T* x, T* y, int64_t n);
template <class T>
void mish_backward(const T* x, const T* dy, T* dx, int64_t n);

// ---- Linear: y (R, out) = x (R, in) · Wᵀ + b; weight (out, in) as in PyTorch ------------------
template <class T>
struct Linear {
  ParamArena<T>* arena = nullptr;
  int weight = -1, bias = -1;  // bias -1 when built without one
  int in = 0, out = 0;

  void init(ParamArena<T>& a, const std::string& name, int in_features, int out_features, bool with_bias = true);
  // y has row stride ldy (>= out); x row stride ldx (>= in).
  void forward(const T* x, T* y, int64_t rows, int64_t ldx = -1, int64_t ldy = -1) const;
  // dx may be null (input needs no gradient). The input gradient is added into dx, or written
  // over it when add_dx is false (a buffer that holds nothing else yet: no zeroing, no read).
  void backward(const T* x, const T* dy, T* dx, int64_t rows, int64_t ldx = -1, int64_t ldy = -1,
                bool add_dx = true) const;
  // The same for output features [o0, o0 + n) only (e.g. the q, k or v part of a fused qkv):
  // y (R, n) holds just those features.
  void forward_slice(int o0, int n, const T* x, T* y, int64_t rows, int64_t ldx, int64_t ldy) const;
  void backward_slice(int o0, int n, const T* x, const T* dy, T* dx, int64_t rows, int64_t ldx, int64_t ldy,
                      bool add_dx = true) const;
};

// ---- LayerNorm over the last dim C (optionally affine); caches mean and 1/std per row --------
template <class T>
struct LayerNorm {
  ParamArena<T>* arena = nullptr;
  int weight = -1, bias = -1;  // -1 when not affine
  int dim = 0;
  T eps = T(1e-6);

  void init(ParamArena<T>& a, const std::string& name, int dim, bool affine, double eps = 1e-6);
  void forward(const T* x, T* y, T* mean, T* rstd, int64_t rows) const;  // mean, rstd: (R)
  void backward(const T* x, const T* mean, const T* rstd, const T* dy, T* dx, int64_t rows) const;
};

// ---- RMSNorm over the last dim with a learnable weight; caches 1/rms per row -----------------
template <class T>
struct RMSNorm {
  ParamArena<T>* arena = nullptr;
  int weight = -1;
  int dim = 0;
  T eps = T(1e-6);

  void init(ParamArena<T>& a, const std::string& name, int dim, double eps = 1e-6);
  void forward(const T* x, T* y, T* rrms, int64_t rows) const;  // rrms: (R)
  void backward(const T* x, const T* rrms, const T* dy, T* dx, int64_t rows) const;
};

// ---- Embedding lookup: y (n, C) = table[ids]; backward scatters into the table's gradient ----
template <class T>
struct Embedding {
  ParamArena<T>* arena = nullptr;
  int weight = -1;
  int vocab = 0, dim = 0;

  void init(ParamArena<T>& a, const std::string& name, int vocab, int dim);
  void forward(const int32_t* ids, T* y, int64_t n) const;
  void backward(const int32_t* ids, const T* dy, int64_t n) const;
};

// ---- adaLN modulation and gated residuals -----------------------------------------------------
// Row r of x (R, C) uses modulation row mod_row[r] of the tables shift/scale (M, C; row stride
// ld). y = x·(1 + scale) + shift; y overlaps none of the inputs.
template <class T>
void modulate_forward(const T* x, const T* shift, const T* scale, int64_t ld, const int32_t* mod_row, T* y,
                      int64_t rows, int64_t C);
// dx += dy·(1+scale); dshift[m] += Σ_r dy; dscale[m] += Σ_r dy·x (tables with the same ld). dx
// overlaps none of the inputs.
template <class T>
void modulate_backward(const T* x, const T* scale, int64_t ld, const int32_t* mod_row, const T* dy, T* dx, T* dshift,
                       T* dscale, int64_t rows, int64_t C, Workspace& ws);
// out += gate[mod_row[r]] · y (in place on the residual stream; out overlaps neither input).
template <class T>
void gated_residual_forward(const T* y, const T* gate, int64_t ld, const int32_t* mod_row, T* out, int64_t rows,
                            int64_t C);
// dy += gate·dout; dgate[m] += Σ_r dout·y. (The residual's own dx += dout is the caller's.) dy
// overlaps none of the inputs.
template <class T>
void gated_residual_backward(const T* y, const T* gate, int64_t ld, const int32_t* mod_row, const T* dout, T* dy,
                             T* dgate, int64_t rows, int64_t C, Workspace& ws);

// ---- sinusoidal timestep embedding (DiT / Open-Sora): y (n, dim) = [cos(t·f), sin(t·f)] ------
template <class T>
void timestep_embedding_forward(const T* t, T* y, int64_t n, int dim, double max_period = 10000.0);
template <class T>
void timestep_embedding_backward(const T* t, const T* dy, T* dt, int64_t n, int dim, double max_period = 10000.0);

// ---- video patchify: (B, F, 3, H, W) -> (B, F, (H/p)(W/p), 3·p·p), patch vector (c, py, px) --
struct PatchGrid {
  int batch, frames, channels, height, width, patch;
  int gh() const { return height / patch; }
  int gw() const { return width / patch; }
  int tokens_per_frame() const { return gh() * gw(); }
  int patch_dim() const { return channels * patch * patch; }
};
template <class T>
void patchify(const PatchGrid& g, const T* video, T* tokens);
template <class T>
void unpatchify(const PatchGrid& g, const T* tokens, T* video);
// Gradients: patchify's backward is unpatchify of the token gradient, accumulated.
template <class T>
void patchify_backward(const PatchGrid& g, const T* dtokens, T* dvideo);
template <class T>
void unpatchify_backward(const PatchGrid& g, const T* dvideo, T* dtokens);

// ---- masked mean squared error over rows of width D -----------------------------------------
// loss = Σ_r m_r Σ_d (p - t)² / (D · Σ_r m_r); m_r = 1 when mask is null. 0 when no row counts.
template <class T>
double masked_mse_forward(const T* pred, const T* target, const T* mask, int64_t rows, int64_t D);
// dpred += dloss · ∂loss/∂pred
template <class T>
void masked_mse_backward(const T* pred, const T* target, const T* mask, int64_t rows, int64_t D, double dloss,
                         T* dpred);

}  // namespace covar
