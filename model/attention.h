// Multi-head scaled-dot-product attention, rotary positions, and the attention modules CoVAR
// uses: self-attention (spatial or temporal, with RMS qk-norm and optional rotary), cross-
// attention to text (with key-padding masks), and joint attention over two token sets with
// separate projections per set (Bridge Attention).
#pragma once

#include <cstdint>
#include <string>

#include "model/layers.h"

namespace covar {

// How the rows of a token buffer form attention sequences, without copying: token j of group g
// sits at row (g / inner)·outer_stride + (g % inner)·inner_stride + j·token_stride.
// Spatial attention over (B, F, S, C): outer = B·F, inner = 1, outer_stride = S, token_stride = 1.
// Temporal: outer = B, inner = S, outer_stride = F·S, inner_stride = 1, token_stride = S.
struct TokenGroups {
  int64_t outer = 1, inner = 1;
  int64_t outer_stride = 0, inner_stride = 0, token_stride = 1;
  int64_t len = 0;  // tokens per group

  int64_t groups() const { return outer * inner; }
  int64_t row(int64_t g, int64_t j) const {
    return (g / inner) * outer_stride + (g % inner) * inner_stride + j * token_stride;
  }
  static TokenGroups contiguous(int64_t groups, int64_t len) { return {groups, 1, len, 0, 1, len}; }
};

// The core: per group g and head h, O = softmax(scale · Q Kᵀ + mask) V with D = head_dim.
// Buffers q (rows, NH·D; ldq), k, v (ldk, ldv), o (ldo). Query and key groups pair by index;
// key groups must not share rows. key_mask (groups, nk) of 0/1 or null; a row with no valid key
// gives zeros. probs (groups, NH, nq, nk) is the cache backward reads; null keeps none (a
// forward-only pass: each query block's scores then live in the workspace).
struct SdpaShape {
  TokenGroups q, kv;
  int heads = 1, head_dim = 1;
  int64_t ldq = 0, ldk = 0, ldv = 0, ldo = 0;
};
template <class T>
void sdpa_forward(const SdpaShape& s, const T* q, const T* k, const T* v, const uint8_t* key_mask, T* o, Buf<T>* probs,
                  Workspace& ws);
// Accumulates dq, dk, dv (same strides as q, k, v).
template <class T>
void sdpa_backward(const SdpaShape& s, const T* q, const T* k, const T* v, const Buf<T>& probs, const T* dout, T* dq,
                   T* dk, T* dv, Workspace& ws);

// Rotary position embedding on interleaved pairs (x[2i], x[2i+1]) of each head, angle
// pos[r]·θ^(−2i/D). In place; inverse = true applies the transpose (the backward pass).
template <class T>
void rope_apply(T* x, int64_t rows, int64_t ld, int heads, int head_dim, const int32_t* pos, bool inverse,
                Workspace& ws, double theta = 10000.0);

// Self-attention: qkv Linear(C, 3C), RMS qk-norm per head (optional), rotary (optional), proj.
template <class T>
struct SelfAttention {
  Linear<T> qkv, proj;
  RMSNorm<T> q_norm, k_norm;
  int dim = 0, heads = 1;
  bool qk_norm = true;

  void init(ParamArena<T>& a, const std::string& name, int dim, int heads, bool qk_norm);
  // x, y (rows, C). pos (rows) for rotary or null; key_mask (groups, len) or null. y is
  // overwritten.
  void forward(const T* x, T* y, int64_t rows, const TokenGroups& groups, const int32_t* pos,
               const uint8_t* key_mask = nullptr);
  void backward(const T* x, const T* dy, T* dx, int64_t rows, const TokenGroups& groups, const int32_t* pos);

  // cache
  Buf<T> qkv_out, qn, kn, q_rrms, k_rrms, att, probs;
};

// Cross-attention: queries x (rows_q, C) attend to context c (rows_c, Cc); q Linear(C, C),
// kv Linear(Cc, 2C), proj Linear(C, C). Groups pair query groups with context groups.
template <class T>
struct CrossAttention {
  Linear<T> q, kv, proj;
  int dim = 0, heads = 1;

  void init(ParamArena<T>& a, const std::string& name, int dim, int context_dim, int heads);
  void forward(const T* x, int64_t rows_q, const T* ctx, int64_t rows_c, const TokenGroups& qg, const TokenGroups& cg,
               const uint8_t* key_mask, T* y);
  // dctx may be null.
  void backward(const T* x, int64_t rows_q, const T* ctx, int64_t rows_c, const TokenGroups& qg, const TokenGroups& cg,
                const T* dy, T* dx, T* dctx);

  Buf<T> qo, kvo, att, probs;
};

// Joint attention over two token sets with separate projections (Bridge Attention). Per sample
// b: set A has na tokens (rows b·na …) of width dim, set B has nb tokens of width dim_b;
// both project to the attention width dim; attention runs over their concatenation [A_b; B_b];
// outputs split back and pass through each set's own output projection (back to its width).
template <class T>
struct JointAttention {
  Linear<T> qkv_a, qkv_b, proj_a, proj_b;
  RMSNorm<T> q_norm_a, k_norm_a, q_norm_b, k_norm_b;
  int dim = 0, dim_b = 0, heads = 1;
  bool qk_norm = true;

  void init(ParamArena<T>& a, const std::string& name, const std::string& suffix_a, const std::string& suffix_b,
            int dim, int dim_b, int heads, bool qk_norm);
  void forward(const T* xa, const T* xb, int batch, int na, int nb, T* ya, T* yb);
  void backward(const T* xa, const T* xb, int batch, int na, int nb, const T* dya, const T* dyb, T* dxa, T* dxb);

  Buf<T> qkv_ao, qkv_bo, q_rrms_a, k_rrms_a, q_rrms_b, k_rrms_b;
  Buf<T> qcat, kcat, vcat, att, probs;  // (B·(na+nb), C)
};

}  // namespace covar
