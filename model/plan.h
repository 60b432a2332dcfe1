// `covar plan`: what a config costs before running it. Parameter counts come from the model's
// own parameter table; FLOPs from an analytic count of every matrix product (linear layers,
// convolutions, attention) that a test checks against the products the model really performs;
// activation memory is an estimate of what forward keeps for backward.
#pragma once

#include <cstdint>
#include <map>
#include <string>

#include "model/covar.h"
#include "model/refine.h"

namespace covar {

struct ModelPlan {
  std::map<std::string, int64_t> params;  // per component (text, video, action, coupling, head, refine)
  int64_t total_params = 0;
  double train_flops_per_sample = 0;  // forward + backward, products only
  double forward_flops_per_sample = 0;
  double refine_train_flops_per_sample = 0;
  double activation_bytes_per_sample = 0;  // estimate, float32
  double state_bytes = 0;                  // params + grads + AdamW moments + EMA, float32
};

ModelPlan plan_model(const ModelConfig& model, const RefineConfig* refine);

}  // namespace covar
