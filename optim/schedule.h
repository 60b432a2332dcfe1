// Learning-rate schedules as pure functions of the step (no state to save beyond the config).
//
//   [schedule]
//   kind = "warmup_cosine"   # constant | linear_warmup | cosine | step | multistep | warmup_cosine
//   warmup_steps = 100       # linear_warmup, warmup_cosine (also allowed with step/multistep)
//   total_steps = 10000      # cosine, warmup_cosine: the step where the floor is reached
//   final_frac = 0.1         # cosine floor as a fraction of the base LR
//   step_size = 1000         # step: multiply by gamma every step_size steps
//   milestones = [3000, 6000]  # multistep: multiply by gamma at each milestone
//   gamma = 0.1
//
// `step` is the number of updates already applied (0 for the first update), so the update that
// makes checkpoint step-00000001 uses lr_factor(c, 0).
#pragma once

#include <array>
#include <cstdint>
#include <string>
#include <vector>

namespace covar {

class ConfigNode;

enum class ScheduleKind { kConstant, kLinearWarmup, kCosine, kStep, kMultistep, kWarmupCosine };
inline constexpr std::array<const char*, 6> kScheduleKindNames{"constant", "linear_warmup", "cosine",
                                                               "step",     "multistep",     "warmup_cosine"};

struct ScheduleConfig {
  ScheduleKind kind = ScheduleKind::kConstant;
  int64_t warmup_steps = 0;
  int64_t total_steps = 0;
  double final_frac = 0.0;
  int64_t step_size = 0;
  std::vector<int64_t> milestones;
  double gamma = 0.1;
};

void read_config(const ConfigNode& n, ScheduleConfig& c);

// Multiplier of the base LR for the update at `step` (0-based):
//   warmup (step < warmup_steps):  (step + 1) / warmup_steps
//   cosine: p = clamp((step - warmup_steps) / (total_steps - warmup_steps), 0, 1),
//           final_frac + (1 - final_frac) * (1 + cos(pi * p)) / 2
//   step:      gamma ^ floor((step - warmup_steps) / step_size)
//   multistep: gamma ^ (number of milestones <= step)
double lr_factor(const ScheduleConfig& c, int64_t step);

}  // namespace covar
