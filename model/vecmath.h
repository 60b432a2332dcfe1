// Vectorised elementwise math for float: exp, tanh and the activation chains built on them, on
// Eigen's packets (AVX-512 / AVX2 as compiled; exp and sqrt are covar's, below). Every element
// goes through the same packet code whatever its address or position: a tail shorter than a
// packet is loaded into a padded packet, never computed by a scalar path. So a result does not depend on buffer
// alignment or on how a loop is split between threads. Doubles (gradient checks) keep libm.
#pragma once

#include <Eigen/Core>
#if defined(__SSE__)
#include <immintrin.h>
#endif

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <limits>
#include <type_traits>

// Packet types carry vector attributes that GCC drops from template arguments, harmlessly.
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wignored-attributes"

namespace covar::vm {

using Pf = Eigen::internal::packet_traits<float>::type;
inline constexpr int kLanes = Eigen::internal::unpacket_traits<Pf>::size;

inline Pf load(const float* p) {
  return Eigen::internal::ploadu<Pf>(p);
}
inline void store(float* p, Pf v) {
  Eigen::internal::pstoreu(p, v);
}
inline Pf set1(float v) {
  return Eigen::internal::pset1<Pf>(v);
}
// The first k < kLanes values at p, the other lanes `fill`; and storing a packet's first k lanes.
// With AVX-512 these are masked loads and stores: a padded copy would be read back as a packet
// from narrower stores, which the CPU cannot forward (a stall of tens of cycles per row).
inline Pf load_first(const float* p, int64_t k, float fill) {
#if defined(__AVX512F__)
  return _mm512_mask_loadu_ps(_mm512_set1_ps(fill), static_cast<__mmask16>((1u << k) - 1), p);
#else
  alignas(64) float t[kLanes];
  std::fill(t, t + kLanes, fill);
  std::copy(p, p + k, t);
  return load(t);
#endif
}
inline void store_first(float* p, Pf v, int64_t k) {
#if defined(__AVX512F__)
  _mm512_mask_storeu_ps(p, static_cast<__mmask16>((1u << k) - 1), v);
#else
  alignas(64) float t[kLanes];
  store(t, v);
  std::copy(t, t + k, p);
#endif
}

// v with the lanes from k on set to 0.
inline Pf keep_first(Pf v, int64_t k) {
#if defined(__AVX512F__)
  return _mm512_maskz_mov_ps(static_cast<__mmask16>((1u << k) - 1), v);
#else
  alignas(64) float t[kLanes];
  store(t, v);
  std::fill(t + k, t + kLanes, 0.f);
  return load(t);
#endif
}

inline Pf tanh(Pf x) {
  return Eigen::internal::ptanh(x);
}
inline Pf add(Pf a, Pf b) {
  return Eigen::internal::padd(a, b);
}
inline Pf sub(Pf a, Pf b) {
  return Eigen::internal::psub(a, b);
}
inline Pf mul(Pf a, Pf b) {
  return Eigen::internal::pmul(a, b);
}
inline Pf div(Pf a, Pf b) {
  return Eigen::internal::pdiv(a, b);
}
inline Pf madd(Pf a, Pf b, Pf c) {
  return Eigen::internal::pmadd(a, b, c);
}  // a·b + c
// Correctly rounded, as std::sqrt (Eigen's psqrt may be an approximation under EIGEN_FAST_MATH).
inline Pf sqrt(Pf x) {
#if defined(__AVX512F__)
  return _mm512_sqrt_ps(x);
#elif defined(__AVX__)
  return _mm256_sqrt_ps(x);
#elif defined(__SSE__)
  return _mm_sqrt_ps(x);
#else
  alignas(64) float t[kLanes];
  store(t, x);
  for (float& v : t) v = std::sqrt(v);
  return load(t);
#endif
}
inline Pf min(Pf a, Pf b) {
  return Eigen::internal::pmin(a, b);
}
inline Pf max(Pf a, Pf b) {
  return Eigen::internal::pmax(a, b);
}

// e^x as 2ⁿ·e^r, n = round(x·log₂e), r = x − n·ln 2 (ln 2 in two parts), e^r by Cephes' degree-7
// polynomial: within 1 ulp of e^x wherever that is a normal float (tests/model/test_layers.cpp),
// 0 far below, ∞ above 88.72, NaN kept. 2ⁿ is applied by VSCALEFPS where there is AVX-512, else
// by Eigen's exact pldexp. The clamp to ±104 keeps n finite for ±∞. (Eigen's own pexp scales by
// one power of 2: it gives ∞ for x in [88.38, 88.72] and is 4.5 ulp off near −87.)
inline Pf exp(Pf x) {
  namespace ei = Eigen::internal;
#if defined(__AVX512F__)
  x = _mm512_max_ps(set1(-104.f), _mm512_min_ps(set1(104.f), x));  // each returns x when x is NaN
#else
  x = ei::pmax<Eigen::PropagateNaN>(set1(-104.f), ei::pmin<Eigen::PropagateNaN>(set1(104.f), x));
#endif
  const Pf n = ei::print(mul(x, set1(1.44269504088896341f)));
  const Pf r = madd(n, set1(2.12194440e-4f), madd(n, set1(-0.693359375f), x));
  Pf y = set1(1.9875691500e-4f);
  for (const float c :
       {1.3981999507e-3f, 8.3334519073e-3f, 4.1665795894e-2f, 1.6666665459e-1f, 5.0000001201e-1f, 1.f, 1.f})
    y = madd(y, r, set1(c));
#if defined(__AVX512F__)
  return _mm512_scalef_ps(y, n);
#else
  return ei::pldexp(y, n);
#endif
}

// GELU, tanh approximation: 0.5·x·(1 + tanh(k·(x + c·x³))).
inline constexpr float kGeluK = 0.7978845608028654f, kGeluC = 0.044715f;
inline Pf gelu(Pf x) {
  const Pf x2 = mul(x, x);
  const Pf u = mul(set1(kGeluK), mul(x, madd(set1(kGeluC), x2, set1(1.f))));
  return mul(mul(set1(0.5f), x), add(set1(1.f), tanh(u)));
}
// dy · GELU'(x)
inline Pf gelu_grad(Pf x, Pf dy) {
  const Pf x2 = mul(x, x);
  const Pf th = tanh(mul(set1(kGeluK), mul(x, madd(set1(kGeluC), x2, set1(1.f)))));
  const Pf sech2 = sub(set1(1.f), mul(th, th));
  const Pf du = mul(set1(kGeluK), madd(set1(3.f * kGeluC), x2, set1(1.f)));
  const Pf d = madd(mul(set1(0.5f), x), mul(sech2, du), mul(set1(0.5f), add(set1(1.f), th)));
  return mul(dy, d);
}
inline Pf sigmoid(Pf x) {
  return div(set1(1.f), add(set1(1.f), exp(sub(set1(0.f), x))));
}
inline Pf silu(Pf x) {
  return mul(x, sigmoid(x));
}
inline Pf silu_grad(Pf x, Pf dy) {
  const Pf s = sigmoid(x);
  return mul(dy, mul(s, madd(x, sub(set1(1.f), s), set1(1.f))));
}
// Mish: x·tanh(softplus(x)). With e = exp(x), tanh(log(1+e)) = n/(n+2), n = e·(e+2); above
// x = 20 the ratio is 1 in float, so x is clamped there to keep e finite.
inline Pf tanh_softplus(Pf x, Pf* e_out) {
  const Pf e = exp(min(x, set1(20.f)));
  const Pf n = mul(e, add(e, set1(2.f)));
  if (e_out) *e_out = e;
  return div(n, add(n, set1(2.f)));
}
inline Pf mish(Pf x) {
  return mul(x, tanh_softplus(x, nullptr));
}
inline Pf mish_grad(Pf x, Pf dy) {
  Pf e;
  const Pf th = tanh_softplus(x, &e);
  const Pf sig = div(e, add(e, set1(1.f)));
  return mul(dy, madd(mul(x, sub(set1(1.f), mul(th, th))), sig, th));
}

// out[i] = f(v) for i < n, where v[j] is the packet of in[j] at i (a null input reads as
// `fill`); out may be one of the inputs. A tail is computed in a packet padded with `fill`.
template <int N, class F>
inline void mapn(int64_t n, const std::array<const float*, N>& in, float* out, F&& f, float fill = 0.f) {
  std::array<Pf, N> v;
  const Pf z = set1(fill);
  int64_t i = 0;
  for (; i + kLanes <= n; i += kLanes) {
    for (int j = 0; j < N; ++j) v[j] = in[j] ? load(in[j] + i) : z;
    store(out + i, f(v));
  }
  if (i == n) return;
  for (int j = 0; j < N; ++j) v[j] = in[j] ? load_first(in[j] + i, n - i, fill) : z;
  store_first(out + i, f(v), n - i);
}

// out[i] = f(a[i], b[i], c[i]) for i < n, each input optional (null reads as `fill`).
template <class F>
inline void map3(int64_t n, const float* a, const float* b, const float* c, float* out, F&& f, float fill = 0.f) {
  mapn<3>(
      n, {a, b, c}, out, [&](const std::array<Pf, 3>& v) { return f(v[0], v[1], v[2]); }, fill);
}

// Σ f(v) over i < n in a fixed order (packet lanes, then the lanes summed), v as in mapn; the
// padding lanes of a tail count 0 whatever f gives them.
template <int N, class F>
inline float reducen(int64_t n, const std::array<const float*, N>& in, F&& f) {
  std::array<Pf, N> v;
  Pf acc = set1(0.f);
  int64_t i = 0;
  for (; i + kLanes <= n; i += kLanes) {
    for (int j = 0; j < N; ++j) v[j] = in[j] ? load(in[j] + i) : set1(0.f);
    acc = add(acc, f(v));
  }
  if (i < n) {
    for (int j = 0; j < N; ++j) v[j] = in[j] ? load_first(in[j] + i, n - i, 0.f) : set1(0.f);
    acc = add(acc, keep_first(f(v), n - i));
  }
  return Eigen::internal::predux(acc);
}

// Σ a[i]·b[i] in a fixed order: packet lanes, then the lanes summed.
inline float dot(const float* a, const float* b, int64_t n) {
  Pf acc = set1(0.f);
  int64_t i = 0;
  for (; i + kLanes <= n; i += kLanes) acc = madd(load(a + i), load(b + i), acc);
  if (i < n) acc = madd(load_first(a + i, n - i, 0.f), load_first(b + i, n - i, 0.f), acc);
  return Eigen::internal::predux(acc);
}

// In-place softmax of row[0..n) scaled by `scale`, keys with mask[j] == 0 excluded (probability 0);
// a row with no valid key becomes zeros. Returns false for that case. Masked keys, and the
// padding lanes of a row shorter than a packet, hold −inf: their exp is 0 or a denormal, which
// cannot change a sum that holds exp(0) = 1, and masked probabilities are set to exactly 0 below.
// A row's tail past its last whole packet is one packet padded with −inf (load_first), so every
// value goes through the same packet code. Two accumulators per pass keep the dependency chains
// short.
inline bool softmax_row(float* row, int64_t n, float scale, const uint8_t* mask) {
  constexpr float ninf = -std::numeric_limits<float>::infinity();
  if (mask)
    for (int64_t j = 0; j < n; ++j)
      if (!mask[j]) row[j] = ninf;
  const int64_t whole = n / kLanes * kLanes;
  const Pf tail = whole < n ? load_first(row + whole, n - whole, ninf) : set1(ninf);
  Pf m0 = tail, m1 = m0;
  int64_t i = 0;
  for (; i + 2 * kLanes <= whole; i += 2 * kLanes) {
    m0 = max(m0, load(row + i));
    m1 = max(m1, load(row + i + kLanes));
  }
  if (i < whole) m0 = max(m0, load(row + i));
  const float mx = Eigen::internal::predux_max(max(m0, m1));
  if (mx == ninf) {
    std::fill(row, row + n, 0.f);
    return false;
  }
  const Pf off = set1(-mx * scale), sc = set1(scale);
  Pf s0 = set1(0.f), s1 = s0;
  for (i = 0; i + 2 * kLanes <= whole; i += 2 * kLanes) {
    const Pf e0 = exp(madd(load(row + i), sc, off)), e1 = exp(madd(load(row + i + kLanes), sc, off));
    store(row + i, e0);
    store(row + i + kLanes, e1);
    s0 = add(s0, e0);
    s1 = add(s1, e1);
  }
  if (i < whole) {
    const Pf e = exp(madd(load(row + i), sc, off));
    store(row + i, e);
    s0 = add(s0, e);
  }
  Pf et = set1(0.f);
  if (whole < n) {
    et = exp(madd(tail, sc, off));
    s1 = add(s1, et);
  }
  const Pf inv = set1(1.f / Eigen::internal::predux(add(s0, s1)));
  for (i = 0; i < whole; i += kLanes) store(row + i, mul(load(row + i), inv));
  if (whole < n) store_first(row + whole, mul(et, inv), n - whole);
  if (mask)
    for (int64_t j = 0; j < n; ++j)
      if (!mask[j]) row[j] = 0.f;
  return true;
}

}  // namespace covar::vm

#pragma GCC diagnostic pop
