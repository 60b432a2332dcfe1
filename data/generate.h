// `covar data generate`: expert demos from the embedded simulator, written in the LIBERO layout
// (one <task>_demo.hdf5 per task) plus manifest.json (docs/datasets.md). The directory is built
// as DIR.tmp-<pid>-<seed> and renamed to DIR at the end: a failure leaves nothing half-written.
#pragma once

#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "data/sim.h"

namespace covar {
class ConfigNode;
}

namespace covar::data {

inline constexpr int kManifestVersion = 1;

struct GenerateOptions {
  std::string out;    // the dataset directory (must not exist)
  int episodes = 20;  // per task
  uint64_t seed = 0;
  std::vector<std::string> tasks;  // task or group names; empty = all 15 tasks
  int height = 64, width = 64;
  SimConfig sim;
  int max_attempts = 10;  // scenes tried per episode until the expert succeeds
};

// Reads a [data.generate] table (episodes, seed, tasks, resolution, action_space, scenes) into g,
// keeping g's values for absent keys. The run config (trainer/) and a remote worker that
// regenerates the coordinator's data (worker/) read it here, the same way.
void read_config(const ConfigNode& generate, GenerateOptions& g);

struct GenerateReport {
  int64_t episodes = 0, frames = 0, expert_failures = 0;
};

// progress(task_index, task_count, episode, episodes) is called after every episode.
using GenerateProgress = std::function<void(int, int, int, int, const std::string&)>;

GenerateReport generate_dataset(const GenerateOptions& opt, const GenerateProgress& progress = {});

// The paraphrase a generated demo uses: a pure function of (seed, task, episode).
const std::string& demo_instruction(const TaskSpec& task, uint64_t seed, uint64_t episode);

}  // namespace covar::data
