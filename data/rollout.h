// Rollouts (DESIGN §3): execute generated action plans in the simulator and score them with the
// task's success predicate, as the paper scores generated actions.
//
// A plan is what the model generates: (rows, L) raw (denormalised) absolute joint positions +
// gripper, action_stride control frames apart, row 0 = a0 at the state it was generated from.
// plan_to_controls() brings it to the control rate — the joints by the smoothing spline, the
// gripper as a binary command (docs/training.md, "Executing a plan"). Execution is
//  - open loop (replan_every = 0): one plan from the initial state, executed whole, then its last
//    row held for hold_frames frames;
//  - closed loop (replan_every = K): K control frames of the plan are executed, then a new plan is
//    generated from the new observation and joint state, until the task succeeds or max_frames
//    control frames have run (the paper's real-robot rollouts).
// A success at any executed frame counts.
#pragma once

#include <functional>
#include <string>
#include <vector>

#include "data/sim.h"
#include "data/spline.h"

namespace covar {
class ConfigNode;
}

namespace covar::data {

struct ExecConfig {
  int action_stride = 1;       // control frames between plan rows (the clip's action_stride)
  int replan_every = 0;        // K control frames per plan; 0 = open loop
  int hold_frames = 0;         // open loop: frames the last row is held after the plan
  int max_frames = 160;        // closed loop: control frames per episode
  bool binary_gripper = true;  // gripper as a 0/1 command (threshold 0.5, switched at the row)
};

// (rows, L) -> ((rows-1)·stride + 1, L) control-rate commands, row 0 = a0.
std::vector<double> plan_to_controls(const float* plan, int rows, int l, const ExecConfig& exec,
                                     SmoothingSpline& spline);

struct RolloutResult {
  bool success = false;
  int success_frame = -1;        // first control frame at which the predicate held
  int frames = 0;                // control frames executed
  int plans = 0;                 // plans generated (1 for open loop)
  std::vector<double> controls;  // (frames + 1, L) the executed commands, row 0 = a0
  SimState final_state;
};

// Evaluation scenes: per task, `per_task` initial states that never coincide with generated
// training scenes (episode numbers from 1'000'000 on), each with an instruction: the held-out
// paraphrases in turn (held_out) or the training ones.
struct EvalEpisode {
  const TaskSpec* task = nullptr;
  SimState init;
  std::string instruction;
};
std::vector<EvalEpisode> make_eval_episodes(const Sim& sim, const std::vector<std::string>& tasks, uint64_t seed,
                                            int per_task, bool held_out = true);

// A policy for many episodes at once (one batched generation per round): for each i, a plan of
// `rows` rows (raw, row 0 = a0) for episode episodes[i] from states[i]; `round` counts the plans
// already made for those episodes (0 for the first), so sampling seeds can depend on it.
using Planner = std::function<void(int round, const std::vector<int>& episodes, const std::vector<SimState>& states,
                                   std::vector<std::vector<float>>& plans)>;

// Runs every episode open or closed loop as `exec` says; episodes that are still running plan
// together, in episode order. Deterministic given a deterministic planner.
std::vector<RolloutResult> run_episodes(const Sim& sim, const std::vector<EvalEpisode>& episodes, int rows,
                                        const ExecConfig& exec, const Planner& plan);

// One given plan executed open loop from init (run_episodes with that plan).
RolloutResult rollout(const Sim& sim, const TaskSpec& task, const SimState& init, const float* plan, int rows,
                      const ExecConfig& exec);

// The rows a clip takes from a per-frame action sequence (N, L): rows k = 0..T-1 at frames
// t0 + k·stride, past the end the last frame (the arm holds still). The one subsampling used by
// clips (data/clip.cpp) and by the oracle, so both see the same targets. The expert's gripper
// presses last 3 frames at >= 0.5, so strides up to 3 keep every one; at stride 4 a quarter of
// them fall between rows (docs/training.md, "Executing a plan").
void clip_action_rows(const float* frames, int n, int l, int t0, int rows, int stride, float* out);

// The observation the policy sees: the state rendered at the dataset's resolution, then brought
// to the model's (3, h, w) in [-1, 1] exactly as clips are.
std::vector<float> observation(const Sim& sim, const SimState& s, int render_h, int render_w, int h, int w);

}  // namespace covar::data
