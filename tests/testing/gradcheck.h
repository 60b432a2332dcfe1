// The shared finite-difference gradient checker. Every layer's test is one call: give it the
// tensors to check (value and analytic-gradient buffers, double precision), a function that
// runs the forward pass and returns the scalar loss, and one that runs the backward pass
// (filling the gradient buffers from zero). Central differences are taken on every coordinate
// of small tensors and on a seeded sample of large ones; the worst relative error per tensor is
// printed and returned.
#pragma once

#include <cstdint>
#include <functional>
#include <string>
#include <vector>

namespace covar::testing {

struct GradTensor {
  std::string name;
  double* value;
  double* grad;
  size_t size;
};

struct GradCheckOptions {
  double eps = 1e-5;        // central-difference step
  double tolerance = 1e-5;  // worst relative error allowed
  // |a−n| / max(|a|, |n|, floor): gradients below the floor compare absolutely, because a
  // gradient that is zero in exact arithmetic (a key bias under softmax) is finite-difference
  // noise of ~1e-10 there.
  double floor = 1e-4;
  size_t max_coords = 48;  // per tensor; larger tensors are sampled
  uint64_t seed = 1;
};

struct TensorError {
  std::string name;
  double max_rel_error = 0;
  size_t checked = 0;
};

struct GradCheckResult {
  std::vector<TensorError> tensors;
  double worst = 0;
  bool ok = true;
  std::string summary() const;
};

GradCheckResult check_gradients(const std::string& case_name, const std::vector<GradTensor>& tensors,
                                const std::function<double()>& loss, const std::function<void()>& backward,
                                const GradCheckOptions& opts = {});

// Seeded values in [-scale, scale] (uniform), for inputs, parameters and loss projections.
std::vector<double> random_values(size_t n, uint64_t seed, double scale = 1.0);
void fill_random(double* p, size_t n, uint64_t seed, double scale = 1.0);

// Σ y_i · w_i, the usual projection of a layer output onto a scalar loss; dy = w.
double dot(const std::vector<double>& y, const std::vector<double>& w);

}  // namespace covar::testing

// Asserts a check passed; the message lists every tensor's worst error.
#define EXPECT_GRADIENTS_OK(result) EXPECT_TRUE((result).ok) << (result).summary()
