// Vectorised elementwise math for float: exp, tanh and the activation chains built on them,
// through Eigen's packet functions (AVX-512 / AVX2 as compiled). Every element goes through the
// same packet code whatever its address or position: a tail shorter than a packet is copied
// into a padded packet, never computed by a scalar path. So a result does not depend on buffer
// alignment or on how a loop is split between threads. Doubles (gradient checks) keep libm.
#pragma once

#include <Eigen/Core>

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

inline Pf exp(Pf x) {
  return Eigen::internal::pexp(x);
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
inline Pf min(Pf a, Pf b) {
  return Eigen::internal::pmin(a, b);
}
inline Pf max(Pf a, Pf b) {
  return Eigen::internal::pmax(a, b);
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
  alignas(64) float t[N][kLanes], to[kLanes];
  for (int j = 0; j < N; ++j) {
    std::fill(t[j], t[j] + kLanes, fill);
    if (in[j]) std::copy(in[j] + i, in[j] + n, t[j]);
    v[j] = load(t[j]);
  }
  store(to, f(v));
  std::copy(to, to + (n - i), out + i);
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
    alignas(64) float t[N][kLanes] = {}, to[kLanes];
    for (int j = 0; j < N; ++j) {
      if (in[j]) std::copy(in[j] + i, in[j] + n, t[j]);
      v[j] = load(t[j]);
    }
    store(to, f(v));
    std::fill(to + (n - i), to + kLanes, 0.f);
    acc = add(acc, load(to));
  }
  return Eigen::internal::predux(acc);
}

// Σ a[i]·b[i] in a fixed order: packet lanes, then the lanes summed.
inline float dot(const float* a, const float* b, int64_t n) {
  Pf acc = set1(0.f);
  int64_t i = 0;
  for (; i + kLanes <= n; i += kLanes) acc = madd(load(a + i), load(b + i), acc);
  if (i < n) {
    alignas(64) float ta[kLanes] = {}, tb[kLanes] = {};
    std::copy(a + i, a + n, ta);
    std::copy(b + i, b + n, tb);
    acc = madd(load(ta), load(tb), acc);
  }
  return Eigen::internal::predux(acc);
}

// In-place softmax of row[0..n) scaled by `scale`, keys with mask[j] == 0 excluded (probability 0);
// a row with no valid key becomes zeros. Returns false for that case.
inline bool softmax_row(float* row, int64_t n, float scale, const uint8_t* mask) {
  constexpr float ninf = -std::numeric_limits<float>::infinity();
  if (mask)
    for (int64_t j = 0; j < n; ++j)
      if (!mask[j]) row[j] = ninf;
  Pf m = set1(ninf);
  int64_t i = 0;
  for (; i + kLanes <= n; i += kLanes) m = max(m, load(row + i));
  float mx = Eigen::internal::predux_max(m);
  for (; i < n; ++i) mx = std::max(mx, row[i]);
  if (mx == ninf) {
    std::fill(row, row + n, 0.f);
    return false;
  }
  const Pf off = set1(-mx * scale), sc = set1(scale);
  Pf acc = set1(0.f);
  // Masked keys and padding lanes hold −inf, whose exp is clamped to ≈3e-39: it cannot change a
  // sum that holds exp(0) = 1, and masked probabilities are set to exactly 0 below.
  map3(
      n, row, nullptr, nullptr, row,
      [&](Pf x, Pf, Pf) {
        const Pf e = exp(madd(x, sc, off));
        acc = add(acc, e);
        return e;
      },
      ninf);
  const Pf inv = set1(1.f / Eigen::internal::predux(acc));
  map3(n, row, nullptr, nullptr, row, [&](Pf x, Pf, Pf) { return mul(x, inv); });
  if (mask)
    for (int64_t j = 0; j < n; ++j)
      if (!mask[j]) row[j] = 0.f;
  return true;
}

}  // namespace covar::vm

#pragma GCC diagnostic pop
