// Exponential moving average of the parameters (a flat buffer in the arena's layout).
//
//   [ema]
//   enabled = true
//   decay = 0.9999
//   start_step = 0    # until the step counter passes start_step, the EMA copies the weights
//   warmup = true     # decay_k = min(decay, (1 + k) / (10 + k)), k = the stage's updates so far
//   use_for_inference = true   # evaluation, sampling, the refine stage's coarse actions and
//                              # the next stage's initialisation take the EMA weights
//                              # (false: the raw weights)
//
// update(params, step, k) is called after an applied update with step = updates now applied in
// the run (1 after the first update) and k = updates now applied in the stage: step <= start_step
// copies, later steps do ema = d * ema + (1 - d) * params with d = decay, or with warmup
// d = min(decay, (1 + k) / (10 + k)) (the warm-up of timm's and diffusers' EMA): a stage of a few
// hundred steps with decay 0.999 would otherwise end with an EMA that is still mostly its
// initial weights. A skipped (non-finite) step does not call it.
#pragma once

#include <cstdint>
#include <span>
#include <vector>

namespace covar {

class ConfigNode;

struct EmaConfig {
  bool enabled = true;
  double decay = 0.9999;
  int64_t start_step = 0;
  bool warmup = true;
  bool use_for_inference = true;
  // Every consumer of a trained model (evaluation, sampling, coarse actions, the next stage's
  // initialisation) takes the EMA weights.
  bool for_inference() const { return enabled && use_for_inference; }
};

void read_config(const ConfigNode& n, EmaConfig& c);

class Ema {
 public:
  Ema(EmaConfig config, std::span<const float> params) : config_(config), weights_(params.begin(), params.end()) {}

  void update(std::span<const float> params, int64_t step, int64_t stage_updates);

  std::span<float> weights() { return weights_; }
  std::span<const float> weights() const { return weights_; }
  const EmaConfig& config() const { return config_; }

 private:
  EmaConfig config_;
  std::vector<float> weights_;
};

}  // namespace covar
