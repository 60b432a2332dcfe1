// Parameter initialisation by rule, shared by the models' init_parameters (model/covar.cpp,
// model/refine.cpp): each model maps a tensor's name to a rule; the draws are the tensor's own
// counter-based stream (core/rng.h), so a value depends on (seed, name, index) only.
#pragma once

#include <cmath>
#include <cstdint>

#include "core/rng.h"
#include "model/arena.h"

namespace covar {

enum class InitKind { kConstant, kNormal, kXavierUniform };
struct InitRule {
  InitKind kind = InitKind::kXavierUniform;
  double value = 0;  // kConstant: the value; kNormal: the standard deviation
};
inline InitRule init_constant(double v) {
  return {InitKind::kConstant, v};
}
inline InitRule init_normal(double std) {
  return {InitKind::kNormal, std};
}
inline InitRule init_xavier() {
  return {InitKind::kXavierUniform, 0};
}

// Fills the tensor e at p. Xavier-uniform over (fan_out, fan_in·kernel), as
// nn.init.xavier_uniform_.
template <class T>
void init_tensor(T* p, const TensorEntry& e, const CounterRng& rng, const InitRule& r) {
  switch (r.kind) {
    case InitKind::kConstant:
      for (size_t i = 0; i < e.numel; ++i) p[i] = T(r.value);
      return;
    case InitKind::kNormal:
      rng.for_each_normal(0, int64_t(e.numel), [&](int64_t i, double z) { p[i] = T(z * r.value); });
      return;
    case InitKind::kXavierUniform: {
      int64_t fan_out = e.shape[0], fan_in = e.shape.size() > 1 ? e.shape[1] : 1;
      for (size_t d = 2; d < e.shape.size(); ++d) fan_in *= e.shape[d], fan_out *= e.shape[d];
      const double bound = std::sqrt(6.0 / double(fan_in + fan_out));
      for (size_t i = 0; i < e.numel; ++i) p[i] = T((2 * rng.uniform(i) - 1) * bound);
      return;
    }
  }
}

}  // namespace covar
