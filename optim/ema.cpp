#include "optim/ema.h"

#include <algorithm>

#include "core/config.h"
#include "core/error.h"

namespace covar {

void read_config(const ConfigNode& n, EmaConfig& c) {
  n.read("enabled", c.enabled);
  n.read_in_range("decay", c.decay, 0.0, 1.0);
  n.read_in_range<int64_t>("start_step", c.start_step, 0, INT64_MAX);
  n.read("warmup", c.warmup);
  n.read("use_for_inference", c.use_for_inference);
  n.check_unknown();
}

void Ema::update(std::span<const float> params, int64_t step, int64_t stage_updates) {
  COVAR_ASSERT(params.size() == weights_.size());
  if (step <= config_.start_step) {
    std::copy(params.begin(), params.end(), weights_.begin());
    return;
  }
  const double k = double(stage_updates);
  const double d = config_.warmup ? std::min(config_.decay, (1.0 + k) / (10.0 + k)) : config_.decay;
  for (size_t i = 0; i < weights_.size(); ++i)
    weights_[i] = static_cast<float>(d * weights_[i] + (1.0 - d) * params[i]);
}

}  // namespace covar
