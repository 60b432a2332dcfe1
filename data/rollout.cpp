#include "data/rollout.h"

#include <opencv2/core.hpp>

#include "core/error.h"
#include "data/clip.h"

namespace covar::data {

RolloutResult rollout(const Sim& sim, const TaskSpec& task, const SimState& init,
                      const float* actions, int rows, int action_stride, SmoothingSpline* spline,
                      int hold_frames) {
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
  for (int k = 0; k < hold_frames; ++k)
    r.controls.insert(r.controls.end(), last.begin(), last.end());
  SimState s = init;
  std::vector<double> a(l);
  const int total = m + hold_frames;
  for (int t = 1; t < total; ++t) {
    std::copy(r.controls.begin() + static_cast<size_t>(t) * l,
              r.controls.begin() + static_cast<size_t>(t + 1) * l, a.begin());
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

std::vector<EvalEpisode> make_eval_episodes(const Sim& sim, const std::vector<std::string>& tasks,
                                            uint64_t seed, int per_task, bool held_out) {
  std::vector<EvalEpisode> out;
  for (const std::string& name : expand_tasks(tasks)) {
    const TaskSpec& task = find_task(name);
    const auto& pool = held_out && !task.eval_instructions.empty() ? task.eval_instructions
                                                                   : task.train_instructions;
    for (int e = 0; e < per_task; ++e)
      out.push_back({&task, sim.reset(task, seed, 1'000'000 + static_cast<uint64_t>(e), 0),
                     pool[e % pool.size()]});
  }
  return out;
}

std::vector<float> observation(const Sim& sim, const SimState& s, int render_h, int render_w, int h,
                               int w) {
  cv::Mat img;
  sim.render(s, render_h, render_w, img);
  std::vector<float> out(static_cast<size_t>(3) * h * w);
  frame_to_tensor(img.data, render_h, render_w, h, w, out.data());
  return out;
}

}  // namespace covar::data
