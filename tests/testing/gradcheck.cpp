#include "testing/gradcheck.h"

#include <fmt/format.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <numeric>

#include "core/rng.h"

namespace covar::testing {

std::vector<double> random_values(size_t n, uint64_t seed, double scale) {
  std::vector<double> v(n);
  fill_random(v.data(), n, seed, scale);
  return v;
}

void fill_random(double* p, size_t n, uint64_t seed, double scale) {
  const CounterRng rng(seed, RngStream::kTest, 0, 0, 0);
  for (size_t i = 0; i < n; ++i) p[i] = scale * (2.0 * rng.uniform(i) - 1.0);
}

double dot(const std::vector<double>& y, const std::vector<double>& w) {
  return std::inner_product(y.begin(), y.end(), w.begin(), 0.0);
}

std::string GradCheckResult::summary() const {
  std::string s;
  for (const auto& t : tensors)
    s += fmt::format("  {:<40} max_rel_err {:.3e} over {} coords\n", t.name, t.max_rel_error, t.checked);
  return s;
}

GradCheckResult check_gradients(const std::string& case_name, const std::vector<GradTensor>& tensors,
                                const std::function<double()>& loss, const std::function<void()>& backward,
                                const GradCheckOptions& opts) {
  for (const auto& t : tensors) std::fill(t.grad, t.grad + t.size, 0.0);
  loss();
  backward();
  // Copy the analytic gradients: the finite-difference loop below runs forward many times.
  std::vector<std::vector<double>> analytic;
  for (const auto& t : tensors) analytic.emplace_back(t.grad, t.grad + t.size);

  GradCheckResult result;
  const CounterRng pick(opts.seed, RngStream::kTest, 1, 0, 0);
  for (size_t ti = 0; ti < tensors.size(); ++ti) {
    const auto& t = tensors[ti];
    std::vector<size_t> coords(t.size);
    std::iota(coords.begin(), coords.end(), size_t{0});
    if (t.size > opts.max_coords) {
      // A seeded partial Fisher–Yates shuffle picks max_coords distinct coordinates.
      for (size_t i = 0; i < opts.max_coords; ++i)
        std::swap(coords[i], coords[i + pick.below(ti * 1000003 + i, t.size - i)]);
      coords.resize(opts.max_coords);
    }
    TensorError err{t.name, 0.0, coords.size()};
    for (size_t c : coords) {
      const double saved = t.value[c];
      t.value[c] = saved + opts.eps;
      const double up = loss();
      t.value[c] = saved - opts.eps;
      const double down = loss();
      t.value[c] = saved;
      const double numeric = (up - down) / (2 * opts.eps);
      const double a = analytic[ti][c];
      const double rel = std::abs(a - numeric) / std::max({std::abs(a), std::abs(numeric), opts.floor});
      if (!std::isfinite(rel) || !std::isfinite(a))
        err.max_rel_error = INFINITY;
      else
        err.max_rel_error = std::max(err.max_rel_error, rel);
    }
    result.worst = std::max(result.worst, err.max_rel_error);
    if (!(err.max_rel_error <= opts.tolerance)) result.ok = false;
    result.tensors.push_back(err);
  }
  std::printf("gradcheck %-28s worst_rel_err %.3e %s\n%s", case_name.c_str(), result.worst, result.ok ? "ok" : "FAILED",
              result.summary().c_str());
  std::fflush(stdout);
  return result;
}

}  // namespace covar::testing
