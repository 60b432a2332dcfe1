#include "model/attention.h"

#include <cmath>
#include <limits>
#include <type_traits>
#include <vector>

#include "core/error.h"
#include "core/parallel.h"
#include "model/gemm.h"
#include "model/vecmath.h"

namespace covar {

namespace {
// Row softmax of scale·row over the keys mask allows (all when null); a row with no valid key
// becomes zeros. Float through the packet form (model/vecmath.h).
template <class T>
void softmax_row(T* row, int64_t nk, T scale, const uint8_t* m) {
  if constexpr (std::is_same_v<T, float>) {
    vm::softmax_row(row, nk, scale, m);
  } else {
    T mx = -std::numeric_limits<T>::infinity();
    for (int64_t j = 0; j < nk; ++j)
      if (!m || m[j]) mx = std::max(mx, row[j] * scale);
    if (mx == -std::numeric_limits<T>::infinity()) {
      std::fill(row, row + nk, T(0));
      return;
    }
    T sum = 0;
    for (int64_t j = 0; j < nk; ++j) {
      row[j] = (!m || m[j]) ? std::exp(row[j] * scale - mx) : T(0);
      sum += row[j];
    }
    const T inv = T(1) / sum;
    for (int64_t j = 0; j < nk; ++j) row[j] *= inv;
  }
}
}  // namespace

// ---- scaled dot-product attention -------------------------------------------------------------

// Queries are taken in blocks of kQueryBlock rows, so a block's scores (kQueryBlock × nk) stay in
// cache from Q·Kᵀ through softmax to P·V (and, backward, through dP and the softmax gradient);
// probs keeps the normalised scores for the backward pass. Block sizes depend on the shape only.
// Groups with at most kSmallLen keys and queries (temporal attention over frames) use direct
// loops: a GEMM call per 8×8 product costs more than its arithmetic.
constexpr int64_t kQueryBlock = 64;
constexpr int64_t kSmallLen = 16;

namespace {

template <class T>
T dot(const T* a, const T* b, int64_t n) {
  if constexpr (std::is_same_v<T, float>) {
    return vm::dot(a, b, n);
  } else {
    T s = 0;
    for (int64_t i = 0; i < n; ++i) s += a[i] * b[i];
    return s;
  }
}

// dS = P ∘ (dP − rowsum(dP ∘ P)) · scale, in place over dP (rows × nk, contiguous).
template <class T>
void softmax_backward_rows(const T* P, T* dS, int64_t rows, int64_t nk, T scale) {
  for (int64_t i = 0; i < rows; ++i) {
    const T* p = P + i * nk;
    T* d = dS + i * nk;
    const T dt = dot(d, p, nk);
    for (int64_t j = 0; j < nk; ++j) d[j] = p[j] * (d[j] - dt) * scale;
  }
}

// Strided head slices: row i of a (len × D) matrix at base + i·ld.
template <class T>
struct Rows {
  T* base;
  int64_t ld;
  T* operator[](int64_t i) const { return base + i * ld; }
};

// small_forward in float packets, for D a multiple of the packet width: with Kᵀ in rows of
// kSmallLen, a query's scores are D broadcast multiply-adds (in place of nk dot products, each
// ending in a horizontal sum), and its output row D/kLanes packet sums over the keys. Queries go
// kRowsAtOnce at a time, so that as many multiply-add chains run side by side.
constexpr int kSmallMaxDim = 128;
constexpr int kRowsAtOnce = 4;
inline void small_forward_packets(Rows<const float> Q, Rows<const float> K, Rows<const float> V, Rows<float> O,
                                  float* P, int64_t nq, int64_t nk, int D, float scale, const uint8_t* m, float* S) {
  constexpr int kPer = kSmallLen / vm::kLanes;  // packets per score row
  alignas(64) float kt[kSmallMaxDim * kSmallLen];
  for (int64_t i = 0; i < D * kSmallLen; i += vm::kLanes) vm::store(kt + i, vm::set1(0.f));
  for (int64_t j = 0; j < nk; ++j) {
    const float* kj = K[j];
    for (int d = 0; d < D; ++d) kt[d * kSmallLen + j] = kj[d];
  }
  for (int64_t i0 = 0; i0 < nq; i0 += kRowsAtOnce) {
    const int r = int(std::min<int64_t>(kRowsAtOnce, nq - i0));
    vm::Pf acc[kRowsAtOnce][kPer];
    for (auto& row : acc)
      for (auto& a : row) a = vm::set1(0.f);
    for (int d = 0; d < D; ++d)
      for (int c = 0; c < kPer; ++c) {
        const vm::Pf k = vm::load(kt + d * kSmallLen + c * vm::kLanes);
        for (int u = 0; u < r; ++u) acc[u][c] = vm::madd(vm::set1(Q[i0 + u][d]), k, acc[u][c]);
      }
    for (int u = 0; u < r; ++u)
      for (int c = 0; c < kPer; ++c) vm::store(S + (i0 + u) * kSmallLen + c * vm::kLanes, acc[u][c]);
  }
  for (int64_t i = 0; i < nq; ++i) vm::softmax_row(S + i * kSmallLen, nk, scale, m);
  if (P)
    for (int64_t i = 0; i < nq; ++i) std::copy(S + i * kSmallLen, S + i * kSmallLen + nk, P + i * nk);
  const int np = D / vm::kLanes;
  for (int64_t i0 = 0; i0 < nq; i0 += kRowsAtOnce) {
    const int r = int(std::min<int64_t>(kRowsAtOnce, nq - i0));
    for (int c = 0; c < np; ++c) {
      vm::Pf acc[kRowsAtOnce];
      for (auto& a : acc) a = vm::set1(0.f);
      for (int64_t j = 0; j < nk; ++j) {
        const vm::Pf v = vm::load(V[j] + c * vm::kLanes);
        for (int u = 0; u < r; ++u) acc[u] = vm::madd(vm::set1(S[(i0 + u) * kSmallLen + j]), v, acc[u]);
      }
      for (int u = 0; u < r; ++u) vm::store(O[i0 + u] + c * vm::kLanes, acc[u]);
    }
  }
}

// Direct loops for a small group; P (nq × nk) receives the probabilities, or is null.
template <class T>
void small_forward(Rows<const T> Q, Rows<const T> K, Rows<const T> V, Rows<T> O, T* P, int64_t nq, int64_t nk, int D,
                   T scale, const uint8_t* m) {
  // The scores go to rows of kSmallLen (64 bytes in float), all of them before the first softmax:
  // a packet load right after scalar stores to the same bytes, or after a store to the other half
  // of its cache line, waits for those stores to retire (measured: 47 ns against 9 ns a row of 8).
  alignas(64) T S[kSmallLen * kSmallLen];
  if constexpr (std::is_same_v<T, float>) {
    if (D % vm::kLanes == 0 && D <= kSmallMaxDim) {
      small_forward_packets(Q, K, V, O, P, nq, nk, D, scale, m, S);
      return;
    }
  }
  for (int64_t i = 0; i < nq; ++i)
    for (int64_t j = 0; j < nk; ++j) S[i * kSmallLen + j] = dot(Q[i], K[j], D);
  for (int64_t i = 0; i < nq; ++i) softmax_row(S + i * kSmallLen, nk, scale, m);
  for (int64_t i = 0; i < nq; ++i) {
    const T* p = S + i * kSmallLen;
    if (P) std::copy(p, p + nk, P + i * nk);
    T* o = O[i];
    std::fill(o, o + D, T(0));
    for (int64_t j = 0; j < nk; ++j) {
      const T w = p[j];
      const T* vj = V[j];
      for (int d = 0; d < D; ++d) o[d] += w * vj[d];
    }
  }
}

// small_backward's sums in float packets (D a multiple of the packet width): each packet of a
// gradient row is held in a register while its terms are added, one multiply-add each in the
// order of the loops below, so that the bits are theirs (a += b·c there is one multiply-add).
inline void small_backward_packets(Rows<const float> Q, Rows<const float> K, Rows<const float> dO, const float* P,
                                   const float* dS, Rows<float> dQ, Rows<float> dK, Rows<float> dV, int64_t nq,
                                   int64_t nk, int D) {
  for (int64_t j = 0; j < nk; ++j)
    for (int c = 0; c < D; c += vm::kLanes) {
      vm::Pf dv = vm::load(dV[j] + c), dk = vm::load(dK[j] + c);
      for (int64_t i = 0; i < nq; ++i) {
        dv = vm::madd(vm::set1(P[i * nk + j]), vm::load(dO[i] + c), dv);
        dk = vm::madd(vm::set1(dS[i * nk + j]), vm::load(Q[i] + c), dk);
      }
      vm::store(dV[j] + c, dv);
      vm::store(dK[j] + c, dk);
    }
  for (int64_t i = 0; i < nq; ++i)
    for (int c = 0; c < D; c += vm::kLanes) {
      vm::Pf dq = vm::load(dQ[i] + c);
      for (int64_t j = 0; j < nk; ++j) dq = vm::madd(vm::set1(dS[i * nk + j]), vm::load(K[j] + c), dq);
      vm::store(dQ[i] + c, dq);
    }
}

template <class T>
void small_backward(Rows<const T> Q, Rows<const T> K, Rows<const T> V, Rows<const T> dO, const T* P, Rows<T> dQ,
                    Rows<T> dK, Rows<T> dV, int64_t nq, int64_t nk, int D, T scale) {
  T dS[kSmallLen * kSmallLen];
  for (int64_t i = 0; i < nq; ++i)
    for (int64_t j = 0; j < nk; ++j) dS[i * nk + j] = dot(dO[i], V[j], D);
  softmax_backward_rows(P, dS, nq, nk, scale);
  if constexpr (std::is_same_v<T, float>) {
    if (D % vm::kLanes == 0) {
      small_backward_packets(Q, K, dO, P, dS, dQ, dK, dV, nq, nk, D);
      return;
    }
  }
  for (int64_t j = 0; j < nk; ++j) {
    T* dv = dV[j];
    T* dk = dK[j];
    for (int64_t i = 0; i < nq; ++i) {
      const T p = P[i * nk + j], ds = dS[i * nk + j];
      const T* doi = dO[i];
      const T* qi = Q[i];
      for (int d = 0; d < D; ++d) {
        dv[d] += p * doi[d];
        dk[d] += ds * qi[d];
      }
    }
  }
  for (int64_t i = 0; i < nq; ++i) {
    T* dq = dQ[i];
    for (int64_t j = 0; j < nk; ++j) {
      const T ds = dS[i * nk + j];
      const T* kj = K[j];
      for (int d = 0; d < D; ++d) dq[d] += ds * kj[d];
    }
  }
}

// Where group g's head h starts in each buffer: the offset in the query layout (q, o, their
// gradients) and in the key/value layout (k, v, theirs).
struct HeadAt {
  int64_t q, k, v, o;
};
HeadAt head_at(const SdpaShape& s, int64_t g, int64_t h) {
  const int64_t qr = s.q.row(g, 0), kr = s.kv.row(g, 0), col = h * s.head_dim;
  return {qr * s.ldq + col, kr * s.ldk + col, kr * s.ldv + col, qr * s.ldo + col};
}

// What sdpa_forward keeps for the backward pass: the probabilities, or nothing (and none kept from
// before, so that a backward would stop) in a forward-only pass.
template <class T>
Buf<T>* kept_probs(const ParamArena<T>& a, Buf<T>& probs) {
  if (!a.forward_only()) return &probs;
  probs.clear();
  return nullptr;
}

}  // namespace

template <class T>
void sdpa_forward(const SdpaShape& s, const T* q, const T* k, const T* v, const uint8_t* key_mask, T* o, Buf<T>* probs,
                  Workspace& ws) {
  const int64_t G = s.q.groups(), nq = s.q.len, nk = s.kv.len;
  const int NH = s.heads, D = s.head_dim;
  COVAR_ASSERT(s.kv.groups() == G, "query and key groups differ");
  if (probs) probs->resize(G * NH * nq * nk);
  add_flops(uint64_t(4 * G * NH * nq * nk * D));  // Q·Kᵀ and P·V
  const T scale = T(1) / std::sqrt(T(D));
  const int64_t qs = s.q.token_stride, ks = s.kv.token_stride;
  parallel_for(static_cast<int>(G * NH), [&](int task) {
    const int64_t g = task / NH;
    const HeadAt at = head_at(s, g, task % NH);
    const T* qg = q + at.q;
    const T* kg = k + at.k;
    const T* vg = v + at.v;
    T* og = o + at.o;
    T* pg = probs ? probs->data() + task * nq * nk : nullptr;
    const uint8_t* m = key_mask ? key_mask + g * nk : nullptr;
    if (nq <= kSmallLen && nk <= kSmallLen) {
      small_forward<T>({qg, qs * s.ldq}, {kg, ks * s.ldk}, {vg, ks * s.ldv}, {og, qs * s.ldo}, pg, nq, nk, D, scale, m);
      return;
    }
    const int64_t ldk = ks * s.ldk, ldv = ks * s.ldv, ldq = qs * s.ldq, ldo = qs * s.ldo;
    // Kᵀ (D × nk) once for all query blocks: the products are then untransposed (the form the
    // float kernels take, model/gemm.cpp). On the stack of the thread that runs this task.
    Workspace::Frame f(ws);
    T* const kt = f.take<T>(D * nk);
    T* const scores = pg ? nullptr : f.take<T>(kQueryBlock * nk);
    transpose_into(kg, nk, D, ldk, kt, nk, false);
    const PreparedB<T> kt_b(D, nk, kt, nk, f), v_b(nk, D, vg, ldv, f);  // the same for every query block
    for (int64_t i0 = 0; i0 < nq; i0 += kQueryBlock) {
      const int64_t r = std::min(kQueryBlock, nq - i0);
      T* P = pg ? pg + i0 * nk : scores;
      product_serial(r, qg + i0 * ldq, ldq, kt_b, P, nk, false, ws);  // Q·Kᵀ
      for (int64_t i = 0; i < r; ++i) softmax_row(P + i * nk, nk, scale, m);
      product_serial(r, P, nk, v_b, og + i0 * ldo, ldo, false, ws);  // P·V
    }
  });
}

template <class T>
void sdpa_backward(const SdpaShape& s, const T* q, const T* k, const T* v, const Buf<T>& probs, const T* dout, T* dq,
                   T* dk, T* dv, Workspace& ws) {
  const int64_t G = s.q.groups(), nq = s.q.len, nk = s.kv.len;
  const int NH = s.heads, D = s.head_dim;
  const T scale = T(1) / std::sqrt(T(D));
  COVAR_ASSERT(probs.size() == size_t(G * NH * nq * nk), "attention backward without its forward's probabilities");
  add_flops(uint64_t(8 * G * NH * nq * nk * D));  // dV, dP, dQ, dK
  const int64_t qs = s.q.token_stride, ks = s.kv.token_stride;
  parallel_for(static_cast<int>(G * NH), [&](int task) {
    const HeadAt at = head_at(s, task / NH, task % NH);
    const T *qg = q + at.q, *kg = k + at.k, *vg = v + at.v, *dog = dout + at.o;
    T *dqg = dq + at.q, *dkg = dk + at.k, *dvg = dv + at.v;
    const T* pg = probs.data() + task * nq * nk;
    if (nq <= kSmallLen && nk <= kSmallLen) {
      small_backward<T>({qg, qs * s.ldq}, {kg, ks * s.ldk}, {vg, ks * s.ldv}, {dog, qs * s.ldo}, pg, {dqg, qs * s.ldq},
                        {dkg, ks * s.ldk}, {dvg, ks * s.ldv}, nq, nk, D, scale);
      return;
    }
    Workspace::Frame f(ws);
    T* const dS = f.take<T>(kQueryBlock * nk);  // dP of a query block
    T* const vt = f.take<T>(D * nk);            // Vᵀ (D × nk), as Kᵀ in the forward
    // dVᵀ and dKᵀ (D × nk), summed over the query blocks and added into dV and dK at the end. As
    // dV += Pᵀ·dO the transposed operand would be the block's P (r × nk), which a bf16 product
    // rounds and transposes at about three times the cost of rounding it untransposed; as
    // dVᵀ += dOᵀ·P it is the block's dO (r × D).
    T* const dvt = f.zeros<T>(D * nk);
    T* const dkt = f.zeros<T>(D * nk);
    const int64_t ldk = ks * s.ldk, ldv = ks * s.ldv, ldq = qs * s.ldq, ldo = qs * s.ldo;
    transpose_into(vg, nk, D, ldv, vt, nk, false);
    const PreparedB<T> vt_b(D, nk, vt, nk, f), k_b(nk, D, kg, ldk, f);  // the same for every query block
    for (int64_t i0 = 0; i0 < nq; i0 += kQueryBlock) {
      const int64_t r = std::min(kQueryBlock, nq - i0);
      const T* P = pg + i0 * nk;
      const T* Q = qg + i0 * ldq;
      const T* dO = dog + i0 * ldo;
      product_serial(true, false, D, nk, r, dO, ldo, P, nk, dvt, nk, true, ws);  // dVᵀ += dOᵀ·P
      product_serial(r, dO, ldo, vt_b, dS, nk, false, ws);                       // dP = dO·Vᵀ
      softmax_backward_rows(P, dS, r, nk, scale);
      product_serial(r, dS, nk, k_b, dqg + i0 * ldq, ldq, true, ws);             // dQ += dS·K
      product_serial(true, false, D, nk, r, Q, ldq, dS, nk, dkt, nk, true, ws);  // dKᵀ += Qᵀ·dS
    }
    transpose_into(dvt, D, nk, nk, dvg, ldv, true);
    transpose_into(dkt, D, nk, nk, dkg, ldk, true);
  });
}

// ---- rotary -----------------------------------------------------------------------------------

template <class T>
void rope_apply(T* x, int64_t rows, int64_t ld, int heads, int head_dim, const int32_t* pos, bool inverse,
                Workspace& ws, double theta) {
  const int half = head_dim / 2;
  // cos/sin per (position value, pair), computed once per call: positions are few (frames).
  int32_t max_pos = 0;
  for (int64_t r = 0; r < rows; ++r) {
    COVAR_ASSERT(pos[r] >= 0, "rotary position {} is negative", pos[r]);
    max_pos = std::max(max_pos, pos[r]);
  }
  Workspace::Frame f(ws);
  T* const table = f.take<T>(int64_t(max_pos + 1) * half * 2);  // (max_pos + 1, half, 2)
  uint8_t* const used = f.zeros<uint8_t>(int64_t(max_pos) + 1);
  for (int64_t r = 0; r < rows; ++r) used[size_t(pos[r])] = 1;
  for (int32_t p = 0; p <= max_pos; ++p) {
    if (!used[size_t(p)]) continue;
    for (int i = 0; i < half; ++i) {
      const double a = double(p) * std::pow(theta, -2.0 * i / head_dim);
      table[(size_t(p) * half + i) * 2] = T(std::cos(a));
      table[(size_t(p) * half + i) * 2 + 1] = T(inverse ? -std::sin(a) : std::sin(a));
    }
  }
  for (int64_t r = 0; r < rows; ++r) {
    const T* cs = table + size_t(pos[r]) * half * 2;
    for (int h = 0; h < heads; ++h) {
      T* p = x + r * ld + int64_t(h) * head_dim;
      for (int i = 0; i < half; ++i) {
        const T c = cs[2 * i], sn = cs[2 * i + 1];
        const T x0 = p[2 * i], x1 = p[2 * i + 1];
        p[2 * i] = x0 * c - x1 * sn;
        p[2 * i + 1] = x0 * sn + x1 * c;
      }
    }
  }
}

// ---- self-attention ---------------------------------------------------------------------------

template <class T>
void SelfAttention<T>::init(ParamArena<T>& a, const std::string& name, int d, int h, bool norm) {
  COVAR_ASSERT(d % h == 0, "attention '{}': width {} not divisible by {} heads", name, d, h);
  dim = d;
  heads = h;
  qk_norm = norm;
  qkv.init(a, name + ".qkv", d, 3 * d);
  if (norm) {
    q_norm.init(a, name + ".q_norm", d / h);
    k_norm.init(a, name + ".k_norm", d / h);
  }
  proj.init(a, name + ".proj", d, d);
}

template <class T>
void SelfAttention<T>::forward(const T* x, T* y, int64_t rows, const TokenGroups& groups, const int32_t* pos,
                               const uint8_t* key_mask) {
  const int C = dim, D = dim / heads;
  qkv_out.resize(rows * 3 * C);
  T* qraw = qkv_out.data();
  T* kraw = qraw + rows * C;
  T* vraw = kraw + rows * C;
  qkv.forward_slice(0, C, x, qraw, rows, C, C);
  qkv.forward_slice(C, C, x, kraw, rows, C, C);
  qkv.forward_slice(2 * C, C, x, vraw, rows, C, C);
  qn.resize(rows * C);
  kn.resize(rows * C);
  if (qk_norm) {
    q_rrms.resize(rows * heads);
    k_rrms.resize(rows * heads);
    q_norm.forward(qraw, qn.data(), q_rrms.data(), rows * heads);
    k_norm.forward(kraw, kn.data(), k_rrms.data(), rows * heads);
  } else {
    std::copy(qraw, qraw + rows * C, qn.begin());
    std::copy(kraw, kraw + rows * C, kn.begin());
  }
  Workspace& ws = qkv.arena->workspace();
  if (pos) {
    rope_apply(qn.data(), rows, C, heads, D, pos, false, ws);
    rope_apply(kn.data(), rows, C, heads, D, pos, false, ws);
  }
  att.resize(rows * C);
  const SdpaShape s{groups, groups, heads, D, C, C, C, C};
  sdpa_forward(s, qn.data(), kn.data(), vraw, key_mask, att.data(), kept_probs(*qkv.arena, probs), ws);
  proj.forward(att.data(), y, rows);
}

template <class T>
void SelfAttention<T>::backward(const T* x, const T* dy, T* dx, int64_t rows, const TokenGroups& groups,
                                const int32_t* pos) {
  const int C = dim, D = dim / heads;
  Workspace& ws = qkv.arena->workspace();
  Workspace::Frame f(ws);
  T* const datt = f.take<T>(rows * C);
  proj.backward(att.data(), dy, datt, rows, -1, -1, /*add_dx=*/false);
  T* const dq = f.zeros<T>(rows * 3 * C);
  T* dk = dq + rows * C;
  T* dv = dk + rows * C;
  const T* qraw = qkv_out.data();
  const T* kraw = qraw + rows * C;
  const T* vraw = kraw + rows * C;
  const SdpaShape s{groups, groups, heads, D, C, C, C, C};
  T* const dqn_ = f.zeros<T>(rows * 2 * C);
  T* const dkn_ = dqn_ + rows * C;
  sdpa_backward(s, qn.data(), kn.data(), vraw, probs, datt, dqn_, dkn_, dv, ws);
  if (pos) {
    rope_apply(dqn_, rows, C, heads, D, pos, true, ws);
    rope_apply(dkn_, rows, C, heads, D, pos, true, ws);
  }
  if (qk_norm) {
    q_norm.backward(qraw, q_rrms.data(), dqn_, dq, rows * heads);
    k_norm.backward(kraw, k_rrms.data(), dkn_, dk, rows * heads);
  } else {
    std::copy(dqn_, dqn_ + rows * C, dq);
    std::copy(dkn_, dkn_ + rows * C, dk);
  }
  qkv.backward_slice(0, C, x, dq, dx, rows, C, C);
  qkv.backward_slice(C, C, x, dk, dx, rows, C, C);
  qkv.backward_slice(2 * C, C, x, dv, dx, rows, C, C);
}

// ---- cross-attention --------------------------------------------------------------------------

template <class T>
void CrossAttention<T>::init(ParamArena<T>& a, const std::string& name, int d, int cd, int h) {
  COVAR_ASSERT(d % h == 0, "attention '{}': width {} not divisible by {} heads", name, d, h);
  dim = d;
  heads = h;
  q.init(a, name + ".q_linear", d, d);
  kv.init(a, name + ".kv_linear", cd, 2 * d);
  proj.init(a, name + ".proj", d, d);
}

template <class T>
void CrossAttention<T>::forward(const T* x, int64_t rows_q, const T* ctx, int64_t rows_c, const TokenGroups& qg,
                                const TokenGroups& cg, const uint8_t* key_mask, T* y) {
  const int C = dim, D = dim / heads;
  qo.resize(rows_q * C);
  q.forward(x, qo.data(), rows_q);
  kvo.resize(rows_c * 2 * C);
  kv.forward(ctx, kvo.data(), rows_c);  // [k | v] per row, ld 2C
  att.resize(rows_q * C);
  const SdpaShape s{qg, cg, heads, D, C, 2 * C, 2 * C, C};
  sdpa_forward(s, qo.data(), kvo.data(), kvo.data() + C, key_mask, att.data(), kept_probs(*q.arena, probs),
               q.arena->workspace());
  proj.forward(att.data(), y, rows_q);
}

template <class T>
void CrossAttention<T>::backward(const T* x, int64_t rows_q, const T* ctx, int64_t rows_c, const TokenGroups& qg,
                                 const TokenGroups& cg, const T* dy, T* dx, T* dctx) {
  const int C = dim, D = dim / heads;
  Workspace& ws = q.arena->workspace();
  Workspace::Frame f(ws);
  T* const datt = f.take<T>(rows_q * C);
  proj.backward(att.data(), dy, datt, rows_q, -1, -1, /*add_dx=*/false);
  T* const dq = f.zeros<T>(rows_q * C);
  T* const dkv = f.zeros<T>(rows_c * 2 * C);
  const SdpaShape s{qg, cg, heads, D, C, 2 * C, 2 * C, C};
  sdpa_backward(s, qo.data(), kvo.data(), kvo.data() + C, probs, datt, dq, dkv, dkv + C, ws);
  q.backward(x, dq, dx, rows_q);
  kv.backward(ctx, dkv, dctx, rows_c);
}

// ---- joint (bridge) attention -----------------------------------------------------------------

template <class T>
void JointAttention<T>::init(ParamArena<T>& a, const std::string& name, const std::string& sa, const std::string& sb,
                             int d, int db, int h, bool norm) {
  COVAR_ASSERT(d % h == 0, "attention '{}': width {} not divisible by {} heads", name, d, h);
  dim = d;
  dim_b = db;
  heads = h;
  qk_norm = norm;
  qkv_a.init(a, name + ".qkv_" + sa, d, 3 * d);
  qkv_b.init(a, name + ".qkv_" + sb, db, 3 * d);
  if (norm) {
    q_norm_a.init(a, name + ".q_norm_" + sa, d / h);
    k_norm_a.init(a, name + ".k_norm_" + sa, d / h);
    q_norm_b.init(a, name + ".q_norm_" + sb, d / h);
    k_norm_b.init(a, name + ".k_norm_" + sb, d / h);
  }
  proj_a.init(a, name + ".proj_" + sa, d, d);
  proj_b.init(a, name + ".proj_" + sb, d, db);
}

// Layout: qkv_ao = raw [q | k | v] of set A, each (B·na, C); qkv_bo the same for B.
// qcat, kcat, vcat (B·(na+nb), C): sample b's A tokens then its B tokens.
template <class T>
void JointAttention<T>::forward(const T* xa, const T* xb, int batch, int na, int nb, T* ya, T* yb) {
  const int C = dim, D = dim / heads;
  const int64_t ra = int64_t(batch) * na, rb = int64_t(batch) * nb, n = na + nb;
  qkv_ao.resize(ra * 3 * C);
  qkv_bo.resize(rb * 3 * C);
  for (int part = 0; part < 3; ++part) {
    qkv_a.forward_slice(part * C, C, xa, qkv_ao.data() + part * ra * C, ra, C, C);
    qkv_b.forward_slice(part * C, C, xb, qkv_bo.data() + part * rb * C, rb, dim_b, C);
  }
  qcat.resize(batch * n * C);
  kcat.resize(batch * n * C);
  vcat.resize(batch * n * C);
  const T* qa = qkv_ao.data();
  const T* ka = qa + ra * C;
  const T* va = ka + ra * C;
  const T* qb = qkv_bo.data();
  const T* kb = qb + rb * C;
  const T* vb = kb + rb * C;
  if (qk_norm) {
    q_rrms_a.resize(ra * heads);
    k_rrms_a.resize(ra * heads);
    q_rrms_b.resize(rb * heads);
    k_rrms_b.resize(rb * heads);
  }
  for (int b = 0; b < batch; ++b) {
    const int64_t oa = int64_t(b) * na, ob = int64_t(b) * nb, oc = int64_t(b) * n;
    if (qk_norm) {
      q_norm_a.forward(qa + oa * C, qcat.data() + oc * C, q_rrms_a.data() + oa * heads, na * heads);
      k_norm_a.forward(ka + oa * C, kcat.data() + oc * C, k_rrms_a.data() + oa * heads, na * heads);
      q_norm_b.forward(qb + ob * C, qcat.data() + (oc + na) * C, q_rrms_b.data() + ob * heads, nb * heads);
      k_norm_b.forward(kb + ob * C, kcat.data() + (oc + na) * C, k_rrms_b.data() + ob * heads, nb * heads);
    } else {
      std::copy(qa + oa * C, qa + (oa + na) * C, qcat.begin() + oc * C);
      std::copy(ka + oa * C, ka + (oa + na) * C, kcat.begin() + oc * C);
      std::copy(qb + ob * C, qb + (ob + nb) * C, qcat.begin() + (oc + na) * C);
      std::copy(kb + ob * C, kb + (ob + nb) * C, kcat.begin() + (oc + na) * C);
    }
    std::copy(va + oa * C, va + (oa + na) * C, vcat.begin() + oc * C);
    std::copy(vb + ob * C, vb + (ob + nb) * C, vcat.begin() + (oc + na) * C);
  }
  att.resize(batch * n * C);
  const TokenGroups g = TokenGroups::contiguous(batch, n);
  const SdpaShape s{g, g, heads, D, C, C, C, C};
  sdpa_forward(s, qcat.data(), kcat.data(), vcat.data(), nullptr, att.data(), kept_probs(*qkv_a.arena, probs),
               qkv_a.arena->workspace());
  for (int b = 0; b < batch; ++b) {
    const int64_t oc = int64_t(b) * n;
    proj_a.forward(att.data() + oc * C, ya + int64_t(b) * na * C, na);
    proj_b.forward(att.data() + (oc + na) * C, yb + int64_t(b) * nb * dim_b, nb);
  }
}

template <class T>
void JointAttention<T>::backward(const T* xa, const T* xb, int batch, int na, int nb, const T* dya, const T* dyb,
                                 T* dxa, T* dxb) {
  const int C = dim, D = dim / heads;
  const int64_t ra = int64_t(batch) * na, rb = int64_t(batch) * nb, n = na + nb;
  Workspace& ws = qkv_a.arena->workspace();
  Workspace::Frame f(ws);
  T* const datt = f.take<T>(batch * n * C);  // every row written once by proj_a or proj_b
  for (int b = 0; b < batch; ++b) {
    const int64_t oc = int64_t(b) * n;
    proj_a.backward(att.data() + oc * C, dya + int64_t(b) * na * C, datt + oc * C, na, -1, -1, false);
    proj_b.backward(att.data() + (oc + na) * C, dyb + int64_t(b) * nb * dim_b, datt + (oc + na) * C, nb, -1, -1, false);
  }
  T* const dq = f.zeros<T>(3 * batch * n * C);
  T* dk = dq + batch * n * C;
  T* dv = dk + batch * n * C;
  const TokenGroups g = TokenGroups::contiguous(batch, n);
  const SdpaShape s{g, g, heads, D, C, C, C, C};
  sdpa_backward(s, qcat.data(), kcat.data(), vcat.data(), probs, datt, dq, dk, dv, ws);
  T* const dqkv_a = f.zeros<T>(ra * 3 * C);
  T* const dqkv_b = f.zeros<T>(rb * 3 * C);
  T* dqa = dqkv_a;
  T* dka = dqa + ra * C;
  T* dva = dka + ra * C;
  T* dqb = dqkv_b;
  T* dkb = dqb + rb * C;
  T* dvb = dkb + rb * C;
  const T* qa = qkv_ao.data();
  const T* ka = qa + ra * C;
  const T* qb = qkv_bo.data();
  const T* kb = qb + rb * C;
  for (int b = 0; b < batch; ++b) {
    const int64_t oa = int64_t(b) * na, ob = int64_t(b) * nb, oc = int64_t(b) * n;
    if (qk_norm) {
      q_norm_a.backward(qa + oa * C, q_rrms_a.data() + oa * heads, dq + oc * C, dqa + oa * C, na * heads);
      k_norm_a.backward(ka + oa * C, k_rrms_a.data() + oa * heads, dk + oc * C, dka + oa * C, na * heads);
      q_norm_b.backward(qb + ob * C, q_rrms_b.data() + ob * heads, dq + (oc + na) * C, dqb + ob * C, nb * heads);
      k_norm_b.backward(kb + ob * C, k_rrms_b.data() + ob * heads, dk + (oc + na) * C, dkb + ob * C, nb * heads);
    } else {
      std::copy(dq + oc * C, dq + (oc + na) * C, dqa + oa * C);
      std::copy(dk + oc * C, dk + (oc + na) * C, dka + oa * C);
      std::copy(dq + (oc + na) * C, dq + (oc + n) * C, dqb + ob * C);
      std::copy(dk + (oc + na) * C, dk + (oc + n) * C, dkb + ob * C);
    }
    std::copy(dv + oc * C, dv + (oc + na) * C, dva + oa * C);
    std::copy(dv + (oc + na) * C, dv + (oc + n) * C, dvb + ob * C);
  }
  for (int part = 0; part < 3; ++part) {
    qkv_a.backward_slice(part * C, C, xa, dqkv_a + part * ra * C, dxa, ra, C, C);
    qkv_b.backward_slice(part * C, C, xb, dqkv_b + part * rb * C, dxb, rb, dim_b, C);
  }
}

#define COVAR_INSTANTIATE(T)                                                                                          \
  template void sdpa_forward<T>(const SdpaShape&, const T*, const T*, const T*, const uint8_t*, T*, Buf<T>*,          \
                                Workspace&);                                                                          \
  template void sdpa_backward<T>(const SdpaShape&, const T*, const T*, const T*, const Buf<T>&, const T*, T*, T*, T*, \
                                 Workspace&);                                                                         \
  template void rope_apply<T>(T*, int64_t, int64_t, int, int, const int32_t*, bool, Workspace&, double);              \
  template struct SelfAttention<T>;                                                                                   \
  template struct CrossAttention<T>;                                                                                  \
  template struct JointAttention<T>;
COVAR_INSTANTIATE(float)
COVAR_INSTANTIATE(double)
#undef COVAR_INSTANTIATE

}  // namespace covar
