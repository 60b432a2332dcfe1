// Rollouts (DESIGN §3): execute an action sequence in the simulator from a given state and score
// it with the task's success predicate, as the paper scores generated actions.
#pragma once

#include <vector>

#include "data/sim.h"
#include "data/spline.h"

namespace covar::data {

struct RolloutResult {
  bool success = false;
  int success_frame = -1;         // first control frame at which the predicate held
  int frames = 0;                 // control frames executed
  std::vector<double> controls;   // (frames + 1, L) the control-rate actions, row 0 = a0
  SimState final_state;
};

// actions: (rows, L) raw (denormalised) absolute joint positions + gripper, action_stride
// control frames apart, row 0 = a0 at the initial state. They are brought to the control rate by
// the smoothing spline (linear when rows < 4), then executed frame by frame; hold_frames more
// frames repeat the last action. spline may be null (a local one is used).
RolloutResult rollout(const Sim& sim, const TaskSpec& task, const SimState& init, const float* actions,
                      int rows, int action_stride, SmoothingSpline* spline = nullptr, int hold_frames = 0);

}  // namespace covar::data
