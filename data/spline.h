// Bringing actions to the control rate (DESIGN §3): a discrete smoothing spline solved with
// CHOLMOD.
//
// Given n samples y_i at coarse times i·factor, the m = (n-1)·factor + 1 control-rate values z
// minimise   sum_i (z[i·factor] - y_i)^2 + lambda·factor^7 · sum_k (Δ⁴z)_k^2
// (Δ⁴ the fourth difference on the fine grid; factor^7 makes lambda the weight of ∫(z'''')² in
// coarse time units, independent of the factor). This is the Whittaker–Henderson form of a
// smoothing spline: the system (SᵀS + λ'DᵀD) z = Sᵀy is banded (bandwidth 4) SPD for n >= 4,
// and its null-space penalty is exactly the cubics, so cubic data is reproduced exactly for every
// lambda > 0; lambda -> 0 is interpolation. Several action dims are solved as right-hand sides of
// one factorisation. The symbolic analysis (natural ordering: the band has no fill) is done once
// per size m and reused by every later call; only the numeric factorisation is redone.
// n < 4 falls back to linear interpolation. Not thread-safe: one instance per thread.
#pragma once

#include <map>
#include <vector>

namespace covar::data {

class SmoothingSpline {
 public:
  explicit SmoothingSpline(double lambda = 1e-4);
  ~SmoothingSpline();
  SmoothingSpline(const SmoothingSpline&) = delete;
  SmoothingSpline& operator=(const SmoothingSpline&) = delete;

  // y: (n, dims) row-major at coarse times 0, factor, 2·factor, ...; returns ((n-1)·factor+1,
  // dims).
  std::vector<double> resample(const double* y, int n, int dims, int factor);

  double lambda() const { return lambda_; }
  void set_lambda(double l) { lambda_ = l; }
  int symbolic_analyses() const { return analyses_; }

 private:
  struct Impl;
  Impl* impl_;
  double lambda_;
  int analyses_ = 0;
};

}  // namespace covar::data
