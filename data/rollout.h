// Rollouts (DESIGN §3): execute an action sequence in the simulator from a given state and score
// it with the task's success predicate, as the paper scores generated actions.
#pragma once

#include <string>
#include <vector>

#include "data/sim.h"
#include "data/spline.h"

namespace covar::data {

struct RolloutResult {
  bool success = false;
  int success_frame = -1;        // first control frame at which the predicate held
  int frames = 0;                // control frames executed
  std::vector<double> controls;  // (frames + 1, L) the control-rate actions, row 0 = a0
  SimState final_state;
};

// actions: (rows, L) raw (denormalised) absolute joint positions + gripper, action_stride
// control frames apart, row 0 = a0 at the initial state. They are brought to the control rate by
// the smoothing spline (linear when rows < 4), then executed frame by frame; hold_frames more
// frames repeat the last action. spline may be null (a local one is used).
RolloutResult rollout(const Sim& sim, const TaskSpec& task, const SimState& init,
                      const float* actions, int rows, int action_stride,
                      SmoothingSpline* spline = nullptr, int hold_frames = 0);

// Evaluation scenes: per task, `per_task` initial states that never coincide with generated
// training scenes (episode numbers from 1'000'000 on), each with an instruction: the held-out
// paraphrases in turn (held_out) or the training ones.
struct EvalEpisode {
  const TaskSpec* task = nullptr;
  SimState init;
  std::string instruction;
};
std::vector<EvalEpisode> make_eval_episodes(const Sim& sim, const std::vector<std::string>& tasks,
                                            uint64_t seed, int per_task, bool held_out = true);

// The observation the policy sees: the state rendered at the dataset's resolution, then brought
// to the model's (3, h, w) in [-1, 1] exactly as clips are.
std::vector<float> observation(const Sim& sim, const SimState& s, int render_h, int render_w, int h,
                               int w);

}  // namespace covar::data
