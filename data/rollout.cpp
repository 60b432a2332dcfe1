#include "data/rollout.h"

#include "core/error.h"

namespace covar::data {

RolloutResult rollout(const Sim& sim, const TaskSpec& task, const SimState& init, const float* actions,
                      int rows, int action_stride, SmoothingSpline* spline, int hold_frames) {
  const int l = sim.action_dim();
  COVAR_ASSERT(rows >= 1 && action_stride >= 1, "rollout rows={} stride={}", rows, action_stride);
  std::vector<double> y(actions, actions + static_cast<size_t>(rows) * l);
  RolloutResult r;
  if (action_stride == 1) {
    r.controls = y;
  } else {
    SmoothingSpline local;
    r.controls = (spline ? *spline : local).resample(y.data(), rows, l, action_stride);
  }
  const int m = static_cast<int>(r.controls.size() / l);
  const std::vector<double> last(r.controls.end() - l, r.controls.end());
  for (int k = 0; k < hold_frames; ++k) r.controls.insert(r.controls.end(), last.begin(), last.end());
  SimState s = init;
  std::vector<double> a(l);
  const int total = m + hold_frames;
  for (int t = 1; t < total; ++t) {
    std::copy(r.controls.begin() + static_cast<size_t>(t) * l, r.controls.begin() + static_cast<size_t>(t + 1) * l,
              a.begin());
    sim.step(s, a);
    ++r.frames;
    if (!r.success && Sim::success(task, s)) {
      r.success = true;
      r.success_frame = t;
    }
  }
  r.final_state = s;
  return r;
}

}  // namespace covar::data
