// AdamW with parameter groups, global-norm gradient clipping and non-finite step skipping.
// Works on the flat buffers of a parameter arena: params, grads and the moments exp_avg and
// exp_avg_sq share the arena's layout (entry offsets), so the update is one elementwise pass.
//
//   [optim]
//   lr = 3e-4                 # base LR (the schedule multiplies it, a group's lr_mult too)
//   betas = [0.9, 0.999]
//   eps = 1e-8
//   weight_decay = 0.01       # decoupled: p -= lr * wd * p (PyTorch AdamW)
//   grad_clip = 1.0           # max global L2 norm of the trainable grads; 0 = off
//   [[optim.groups]]          # first matching group wins; unmatched tensors: the default group
//   pattern = "video.*"       # glob on the parameter name (optim/glob.h)
//   lr_mult = 0.1
//   weight_decay = 0.0        # optional; defaults to optim.weight_decay
//   frozen = false            # never updated
//   frozen_until_step = 0     # not updated while step < N (its first update is step N's)
//
// Determinism: the global norm is a serial sum in double in arena order, the update an
// elementwise function of (p, g, m, v, scalars); the result depends on nothing else.
#pragma once

#include <cstdint>
#include <optional>
#include <span>
#include <string>
#include <vector>

#include "model/arena.h"

namespace covar {

class ConfigNode;

struct ParamGroupConfig {
  std::string pattern;
  double lr_mult = 1.0;
  std::optional<double> weight_decay;  // absent: the optimizer's weight_decay
  bool frozen = false;
  int64_t frozen_until_step = 0;
};

struct OptimConfig {
  double lr = 1e-4;
  double beta1 = 0.9, beta2 = 0.999;
  double eps = 1e-8;
  double weight_decay = 0.01;
  double grad_clip = 0.0;
  std::vector<ParamGroupConfig> groups;
};

void read_config(const ConfigNode& n, OptimConfig& c);

// What one step did.
struct StepReport {
  bool applied = false;           // false: skipped (non-finite gradient or update), nothing changed
  bool nonfinite_update = false;  // skipped because an updated weight or moment was not finite
  double grad_norm = 0.0;         // global L2 norm of the trainable gradients before clipping
  double clip_scale = 1.0;        // factor applied to the gradients (1 = not clipped)
  double lr = 0.0;                // the base LR used (before group multipliers)
};

// Where AdamW::step writes the updated weights, and who hears of them range by range as they are
// made (the next parameter publication: issue 18 item 5, docs/training.md "Publishing while the
// optimizer runs"). Nothing a sink is given is committed: the step may still be skipped
// (StepReport::applied false), and the sink's owner must then forget it.
class UpdateSink {
 public:
  virtual ~UpdateSink() = default;
  // A buffer of the optimizer's size to write the updated weights to; empty: its own scratch.
  virtual std::span<float> destination() = 0;
  // ready() comes every band() floats at least (then at the end).
  virtual size_t band() const = 0;
  // The updated weights [0, end) are final in `updated` (frozen tensors and padding copied over).
  virtual void ready(std::span<const float> updated, size_t end) = 0;
};

class AdamW {
 public:
  // entries: the arena's tensor table; size: the arena's flat size (with padding).
  AdamW(OptimConfig config, const std::vector<TensorEntry>& entries, size_t size);
  AdamW(OptimConfig config, const ParamArena<float>& arena) : AdamW(std::move(config), arena.entries(), arena.size()) {}

  // One update at step `step` (updates already applied, 0-based, on the same counter the
  // schedule uses: the trainer passes the step within the stage, so frozen_until_step counts
  // from the start of the stage) with base LR `lr`
  // (config.lr times the schedule's factor). grads are read, never modified: clipping scales
  // them inside the update. A NaN/Inf in any trainable gradient, or an update that would make
  // a weight or a moment NaN/Inf (overflow), skips the whole step: params, moments and update
  // counts stay as they were (bitwise), skipped_steps() grows and a warning is logged.
  // With a sink, the whole updated vector is handed to it range by range, in order, before the
  // verdict; the bits of params and moments are the same with or without one.
  StepReport step(std::span<float> params, std::span<const float> grads, double lr, int64_t step,
                  UpdateSink* sink = nullptr);
  StepReport step(ParamArena<float>& arena, double lr, int64_t step) {
    return this->step(arena.params(), arena.grads(), lr, step);
  }

  // Group index for each tensor (-1 = the default group), and whether it trains at `step`.
  int group_of(size_t tensor) const { return group_[tensor]; }
  bool trainable(size_t tensor, int64_t step) const;
  // One line per group: pattern, lr_mult, weight_decay, frozen, number of tensors / params.
  std::vector<std::string> describe() const;

  // Saved state (checkpoints/): moments, per-tensor update counts (bias correction; a tensor
  // frozen for N steps starts its own count at 0 like a PyTorch param without state) and the
  // number of skipped steps.
  std::span<float> exp_avg() { return m_; }
  std::span<const float> exp_avg() const { return m_; }
  std::span<float> exp_avg_sq() { return v_; }
  std::span<const float> exp_avg_sq() const { return v_; }
  std::vector<int64_t>& tensor_steps() { return tensor_steps_; }
  const std::vector<int64_t>& tensor_steps() const { return tensor_steps_; }
  int64_t skipped_steps() const { return skipped_; }
  void set_skipped_steps(int64_t n) { skipped_ = n; }
  // A step skipped by the caller (e.g. a non-finite loss with finite gradients): counted like
  // the optimizer's own skips.
  void count_skipped() { ++skipped_; }

  const OptimConfig& config() const { return config_; }
  const std::vector<TensorEntry>& entries() const { return entries_; }

 private:
  OptimConfig config_;
  std::vector<TensorEntry> entries_;
  std::vector<int> group_;         // per tensor
  std::vector<bool> train_;        // per tensor: trains at the current step (step()'s scratch)
  std::vector<double> norm_sums_;  // per tensor: its sum of squares (step()'s scratch)
  std::vector<float> m_, v_;       // same layout as params
  std::vector<int64_t> tensor_steps_;
  int64_t skipped_ = 0;
  // step()'s scratch, kept between steps: the update before it is committed (same layout as
  // params), the pieces of the elementwise pass, per-tensor scalars, per-piece non-finite flags.
  struct Piece {
    size_t tensor, begin, end;  // elements [begin, end) of the flat buffers
    bool update;                // false: weights copied to a sink's buffer (a frozen tensor, padding)
  };
  struct Scalars {
    double step_size, inv_sqrt_bc2, decay;
  };
  std::vector<float> next_p_, next_m_, next_v_;
  std::vector<Piece> pieces_;
  std::vector<Scalars> scalars_;
  std::vector<uint32_t> piece_bad_;
};

// Whether every value is finite (no NaN, no +-Inf): an exponent test on the bits, so it
// vectorizes and does not depend on floating-point flags.
bool all_finite(std::span<const float> x);

// Global L2 norm of grads over the given entries, from sums of squares in double: each tensor's
// in kGradNormLanes interleaved lanes added pairwise (sum_of_squares), the tensors' sums added in
// entry order. The order depends on the shapes only (bitwise the same for any thread count); the
// tensors are summed in parallel. Non-finite when any element is NaN or Inf. `scratch` holds the
// tensors' sums (a caller that keeps it allocates nothing per call).
inline constexpr size_t kGradNormLanes = 8;
double sum_of_squares(const float* g, size_t n);
double global_grad_norm(const std::vector<TensorEntry>& entries, std::span<const float> grads,
                        const std::vector<bool>* include = nullptr, std::vector<double>* scratch = nullptr);

}  // namespace covar
