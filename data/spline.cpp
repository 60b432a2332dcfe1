#include "data/spline.h"

#include <cholmod.h>

#include <cmath>

#include "core/error.h"

namespace covar::data {

struct SmoothingSpline::Impl {
  cholmod_common c;
  std::map<int, cholmod_factor*> factors;  // by size m: symbolic analysis, numeric values reused
};

SmoothingSpline::SmoothingSpline(double lambda) : impl_(new Impl), lambda_(lambda) {
  cholmod_start(&impl_->c);
  impl_->c.nmethods = 1;
  impl_->c.method[0].ordering = CHOLMOD_NATURAL;
  impl_->c.postorder = 0;
  impl_->c.supernodal = CHOLMOD_SIMPLICIAL;
  impl_->c.print = 0;
}

SmoothingSpline::~SmoothingSpline() {
  for (auto& [m, f] : impl_->factors) cholmod_free_factor(&f, &impl_->c);
  cholmod_finish(&impl_->c);
  delete impl_;
}

std::vector<double> SmoothingSpline::resample(const double* y, int n, int dims, int factor) {
  COVAR_ASSERT(n >= 1 && dims >= 1 && factor >= 1, "spline sizes n={} dims={} factor={}", n, dims, factor);
  const int m = (n - 1) * factor + 1;
  std::vector<double> z(static_cast<size_t>(m) * dims);
  if (n < 4 || m < 5) {  // too few samples for the cubic null space: linear interpolation
    for (int t = 0; t < m; ++t) {
      const int i = std::min(t / factor, n - 1), i1 = std::min(i + 1, n - 1);
      const double a = static_cast<double>(t - i * factor) / factor;
      for (int d = 0; d < dims; ++d) z[t * dims + d] = (1 - a) * y[i * dims + d] + a * y[i1 * dims + d];
    }
    return z;
  }
  COVAR_ASSERT(lambda_ > 0 || factor == 1, "the smoothing spline needs lambda > 0 to upsample");
  cholmod_common* c = &impl_->c;
  // Upper band of A = SᵀS + λ' DᵀD, column-major (stype = 1: the upper triangle is stored).
  const double lam = lambda_ * std::pow(static_cast<double>(factor), 7);
  const double k4[5] = {1, -4, 6, -4, 1};
  std::vector<double> band(static_cast<size_t>(m) * 5, 0.0);  // band[j*5 + (j - i)], i <= j
  for (int r = 0; r + 4 < m; ++r)
    for (int a = 0; a < 5; ++a)
      for (int b = a; b < 5; ++b) band[static_cast<size_t>(r + b) * 5 + (b - a)] += lam * k4[a] * k4[b];
  for (int i = 0; i < n; ++i) band[static_cast<size_t>(i) * factor * 5] += 1.0;

  size_t nnz = 0;
  for (int j = 0; j < m; ++j) nnz += std::min(j, 4) + 1;
  cholmod_sparse* A = cholmod_allocate_sparse(m, m, nnz, 1, 1, 1, CHOLMOD_REAL, c);
  auto* Ap = static_cast<int*>(A->p);
  auto* Ai = static_cast<int*>(A->i);
  auto* Ax = static_cast<double*>(A->x);
  size_t k = 0;
  for (int j = 0; j < m; ++j) {
    Ap[j] = static_cast<int>(k);
    for (int i = std::max(0, j - 4); i <= j; ++i) {
      Ai[k] = i;
      Ax[k] = band[static_cast<size_t>(j) * 5 + (j - i)];
      ++k;
    }
  }
  Ap[m] = static_cast<int>(k);

  cholmod_factor*& L = impl_->factors[m];
  if (!L) {
    L = cholmod_analyze(A, c);
    ++analyses_;
  }
  if (!L || !cholmod_factorize(A, L, c) || c->status != CHOLMOD_OK) {
    cholmod_free_sparse(&A, c);
    fail("smoothing spline: CHOLMOD factorisation failed (status {})", c->status);
  }
  // B = Sᵀy: the data rows at every factor-th point.
  cholmod_dense* B = cholmod_zeros(m, dims, CHOLMOD_REAL, c);
  auto* Bx = static_cast<double*>(B->x);
  for (int i = 0; i < n; ++i)
    for (int d = 0; d < dims; ++d) Bx[static_cast<size_t>(d) * m + i * factor] = y[i * dims + d];
  cholmod_dense* X = cholmod_solve(CHOLMOD_A, L, B, c);
  const auto* Xx = static_cast<const double*>(X->x);
  for (int t = 0; t < m; ++t)
    for (int d = 0; d < dims; ++d) z[static_cast<size_t>(t) * dims + d] = Xx[static_cast<size_t>(d) * m + t];
  cholmod_free_dense(&X, c);
  cholmod_free_dense(&B, c);
  cholmod_free_sparse(&A, c);
  return z;
}

}  // namespace covar::data
