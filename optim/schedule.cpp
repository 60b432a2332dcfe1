#include "optim/schedule.h"

#include <algorithm>
#include <cmath>
#include <numbers>

#include "core/config.h"
#include "core/error.h"

namespace covar {

void read_config(const ConfigNode& n, ScheduleConfig& c) {
  n.read_kind("kind", c.kind, kScheduleKindNames);
  n.read_in_range<int64_t>("warmup_steps", c.warmup_steps, 0, INT64_MAX);
  n.read_in_range<int64_t>("total_steps", c.total_steps, 0, INT64_MAX);
  n.read_in_range("final_frac", c.final_frac, 0.0, 1.0);
  n.read_in_range<int64_t>("step_size", c.step_size, 1, INT64_MAX);
  n.no_default("step_size", "required by kind = \"step\"");
  n.read("milestones", c.milestones);
  n.read_in_range("gamma", c.gamma, 0.0, 1e9);
  n.check_unknown();
  if ((c.kind == ScheduleKind::kCosine || c.kind == ScheduleKind::kWarmupCosine) && c.total_steps <= c.warmup_steps)
    n.fail("total_steps", fmt::format("must be greater than warmup_steps ({}) for a {} schedule", c.warmup_steps,
                                      kind_name(c.kind, kScheduleKindNames)));
  if (c.kind == ScheduleKind::kLinearWarmup && c.warmup_steps == 0)
    n.fail("warmup_steps", "must be positive for a linear_warmup schedule");
  if (c.kind == ScheduleKind::kStep && c.step_size <= 0) n.fail("step_size", "must be set for a step schedule");
  if (!std::is_sorted(c.milestones.begin(), c.milestones.end())) n.fail("milestones", "must be in increasing order");
}

double lr_factor(const ScheduleConfig& c, int64_t step) {
  COVAR_ASSERT(step >= 0);
  const bool has_warmup = c.kind != ScheduleKind::kConstant && c.kind != ScheduleKind::kCosine;
  if (has_warmup && step < c.warmup_steps) return static_cast<double>(step + 1) / static_cast<double>(c.warmup_steps);
  if (c.kind == ScheduleKind::kConstant || c.kind == ScheduleKind::kLinearWarmup) return 1.0;
  if (c.kind == ScheduleKind::kCosine || c.kind == ScheduleKind::kWarmupCosine) {
    const int64_t w = c.kind == ScheduleKind::kCosine ? 0 : c.warmup_steps;
    const double span = static_cast<double>(c.total_steps - w);
    const double p = std::clamp(static_cast<double>(step - w) / span, 0.0, 1.0);
    return c.final_frac + (1.0 - c.final_frac) * 0.5 * (1.0 + std::cos(std::numbers::pi * p));
  }
  if (c.kind == ScheduleKind::kStep) {
    COVAR_ASSERT(c.step_size > 0);
    return std::pow(c.gamma, static_cast<double>((step - c.warmup_steps) / c.step_size));
  }
  if (c.kind == ScheduleKind::kMultistep) {
    const auto n = std::upper_bound(c.milestones.begin(), c.milestones.end(), step) - c.milestones.begin();
    return std::pow(c.gamma, static_cast<double>(n));
  }
  COVAR_ASSERT(false, "unknown schedule kind {}", static_cast<int>(c.kind));
  return 1.0;
}

}  // namespace covar
