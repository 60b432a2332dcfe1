#include "data/rollout.h"

#include <opencv2/core.hpp>

#include <algorithm>

#include "core/error.h"
#include "data/clip.h"

namespace covar::data {

std::vector<double> plan_to_controls(const float* plan, int rows, int l, const ExecConfig& exec,
                                     SmoothingSpline& spline) {
  const int s = exec.action_stride;
  COVAR_ASSERT(rows >= 1 && s >= 1 && l >= 2, "plan rows={} stride={} dims={}", rows, s, l);
  const std::vector<double> y(plan, plan + static_cast<size_t>(rows) * l);
  std::vector<double> z = s == 1 ? y : spline.resample(y.data(), rows, l, s);
  if (exec.binary_gripper) {
    // The gripper is an event, not a curve: a smoothed 0→1→0 press between two rows can peak
    // below the 0.5 threshold and vanish. Command frame t with the nearest row's value,
    // thresholded (rows are s frames apart, so a press lasts s frames, switched half-way between
    // rows). Row 0 is the current state and keeps its value.
    const int m = static_cast<int>(z.size() / l);
    for (int t = 1; t < m; ++t) {
      const int k = std::min(rows - 1, (t + s / 2) / s);
      z[static_cast<size_t>(t) * l + l - 1] = plan[static_cast<size_t>(k) * l + l - 1] >= 0.5f ? 1.0 : 0.0;
    }
  }
  return z;
}

namespace {

// Executes control rows [from, to) of `controls` (row 0 = the state's own command), recording
// them and the first success.
void execute(const Sim& sim, const TaskSpec& task, SimState& s, const std::vector<double>& controls, int from, int to,
             RolloutResult& r, bool stop_at_success) {
  const int l = sim.action_dim();
  std::vector<double> a(l);
  for (int t = from; t < to; ++t) {
    std::copy_n(controls.begin() + static_cast<size_t>(t) * l, l, a.begin());
    sim.step(s, a);
    ++r.frames;
    r.controls.insert(r.controls.end(), a.begin(), a.end());
    if (!r.success && Sim::success(task, s)) {
      r.success = true;
      r.success_frame = r.frames;
      if (stop_at_success) return;
    }
  }
}

}  // namespace

std::vector<RolloutResult> run_episodes(const Sim& sim, const std::vector<EvalEpisode>& episodes, int rows,
                                        const ExecConfig& exec, const Planner& plan) {
  const int l = sim.action_dim();
  COVAR_ASSERT(exec.replan_every <= 0 || (rows >= 2 && exec.max_frames >= 1), "closed loop needs plans of 2+ rows");
  const size_t n = episodes.size();
  std::vector<RolloutResult> out(n);
  std::vector<SimState> states(n);
  for (size_t i = 0; i < n; ++i) {
    states[i] = episodes[i].init;
    out[i].controls = sim.action_of(states[i]);
  }
  SmoothingSpline spline;
  std::vector<std::vector<float>> plans;
  for (int round = 0;; ++round) {
    std::vector<int> live;
    for (size_t i = 0; i < n; ++i) {
      const bool done = exec.replan_every <= 0 ? round > 0 : out[i].success || out[i].frames >= exec.max_frames;
      if (!done) live.push_back(static_cast<int>(i));
    }
    if (live.empty()) break;
    std::vector<SimState> at;
    for (int i : live) at.push_back(states[i]);
    plans.assign(live.size(), {});
    plan(round, live, at, plans);
    for (size_t j = 0; j < live.size(); ++j) {
      const int i = live[j];
      COVAR_ASSERT(plans[j].size() == static_cast<size_t>(rows) * l, "plan of {} values, want {}x{}", plans[j].size(),
                   rows, l);
      const EvalEpisode& ep = episodes[i];
      RolloutResult& r = out[i];
      ++r.plans;
      std::vector<double> controls = plan_to_controls(plans[j].data(), rows, l, exec, spline);
      const int m = static_cast<int>(controls.size() / l);
      if (exec.replan_every <= 0) {
        const std::vector<double> last(controls.end() - l, controls.end());
        for (int k = 0; k < exec.hold_frames; ++k) controls.insert(controls.end(), last.begin(), last.end());
        execute(sim, *ep.task, states[i], controls, 1, m + exec.hold_frames, r, false);
      } else {
        const int todo = std::min({exec.replan_every, m - 1, exec.max_frames - r.frames});
        execute(sim, *ep.task, states[i], controls, 1, 1 + todo, r, true);
      }
    }
  }
  for (size_t i = 0; i < n; ++i) out[i].final_state = states[i];
  return out;
}

RolloutResult rollout(const Sim& sim, const TaskSpec& task, const SimState& init, const float* plan, int rows,
                      const ExecConfig& exec) {
  ExecConfig open = exec;
  open.replan_every = 0;
  const Planner fixed = [&](int, const std::vector<int>&, const std::vector<SimState>&,
                            std::vector<std::vector<float>>& plans) {
    plans[0].assign(plan, plan + static_cast<size_t>(rows) * sim.action_dim());
  };
  return run_episodes(sim, {EvalEpisode{&task, init, ""}}, rows, open, fixed)[0];
}

void clip_action_rows(const float* frames, int n, int l, int t0, int rows, int stride, float* out) {
  COVAR_ASSERT(n >= 1 && t0 >= 0 && t0 < n, "clip start {} of {} frames", t0, n);
  for (int k = 0; k < rows; ++k) {
    const int t = std::min(t0 + k * stride, n - 1);
    std::copy_n(frames + static_cast<size_t>(t) * l, l, out + static_cast<size_t>(k) * l);
  }
}

std::vector<EvalEpisode> make_eval_episodes(const Sim& sim, const std::vector<std::string>& tasks, uint64_t seed,
                                            int per_task, bool held_out) {
  std::vector<EvalEpisode> out;
  for (const std::string& name : expand_tasks(tasks)) {
    const TaskSpec& task = find_task(name);
    const auto& pool = held_out && !task.eval_instructions.empty() ? task.eval_instructions : task.train_instructions;
    for (int e = 0; e < per_task; ++e)
      out.push_back({&task, sim.reset(task, seed, 1'000'000 + static_cast<uint64_t>(e), 0), pool[e % pool.size()]});
  }
  return out;
}

std::vector<float> observation(const Sim& sim, const SimState& s, int render_h, int render_w, int h, int w) {
  cv::Mat img;
  sim.render(s, render_h, render_w, img);
  std::vector<float> out(static_cast<size_t>(3) * h * w);
  frame_to_tensor(img.data, render_h, render_w, h, w, out.data());
  return out;
}

}  // namespace covar::data
