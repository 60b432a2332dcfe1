// The one reader path (DESIGN §3): every format loads into a Dataset of Episodes, which clip
// sampling (data/clip.h) consumes. Formats are specified in docs/datasets.md.
//
//   Dataset ds = open_dataset("data/sim");          // a generated dir, one .hdf5, or a CALVIN dir
//   ClipSampler s(ds, clip_cfg, Split::kTrain);
//   Clip c = s.sample(seed, stage, step, index);
//
// Shape legend: N frames of an episode, H×W pixels, L action dims, D sim-state dims.
#pragma once

#include <nlohmann/json.hpp>

#include "data/sim.h"

#include <algorithm>
#include <cstdint>
#include <string>
#include <vector>

namespace covar::data {

// Per-dimension action statistics (over every frame of every episode).
struct ActionStats {
  std::vector<double> mean, std, min, max;  // (L) each
  int64_t count = 0;

  nlohmann::json to_json() const;
  // Fails naming file and key on a malformed object.
  static ActionStats from_json(const nlohmann::json& j, const std::string& file, int dims);
};

// Welford accumulation per dimension, in double: the one way action statistics are computed (a
// dataset on load, the generator while it writes).
class ActionStatsAccumulator {
 public:
  template <class T>
  void add(const T* a, size_t dims) {
    if (mean_.empty()) {
      mean_.assign(dims, 0);
      m2_.assign(dims, 0);
      min_.assign(dims, 1e300);
      max_.assign(dims, -1e300);
    }
    ++n_;
    for (size_t d = 0; d < dims; ++d) {
      const double v = a[d];
      const double delta = v - mean_[d];
      mean_[d] += delta / n_;
      m2_[d] += delta * (v - mean_[d]);
      min_[d] = std::min(min_[d], v);
      max_[d] = std::max(max_[d], v);
    }
  }
  ActionStats stats() const;

 private:
  std::vector<double> mean_, m2_, min_, max_;
  int64_t n_ = 0;
};

// Limits on untrusted input (docs/datasets.md): dimensions past these are refused before
// anything is allocated.
inline constexpr int64_t kMaxImageSide = 16384;                  // H and W
inline constexpr int64_t kMaxActionDims = 4096;                  // L (and D)
inline constexpr int64_t kMaxEpisodeFrames = 1 << 24;            // N of one episode or window
inline constexpr uint64_t kMaxDatasetBytes = uint64_t{1} << 32;  // one HDF5 dataset read

struct Episode {
  std::string id;           // "open_drawer/demo_3", "calvin/0000358-0000421"
  std::string file;         // where it came from (for messages)
  std::string task;         // "open_drawer" ("" when unknown)
  std::string task_group;   // "drawer" | "cabinet" | "light" | "pick" | "push" | "other"
  std::string instruction;  // natural language ("" when unannotated)
  int frames = 0, height = 0, width = 0, action_dim = 0, state_dim = 0;
  std::vector<uint8_t> rgb;    // (N, H, W, 3) RGB, upright (LIBERO's flip already undone)
  std::vector<float> actions;  // (N, L) raw (unnormalised); actions[0] is the initial state a0
  std::vector<double> states;  // (N, D) simulator states, empty for non-simulator data

  const uint8_t* frame(int t) const { return rgb.data() + static_cast<size_t>(t) * height * width * 3; }
  const float* action(int t) const { return actions.data() + static_cast<size_t>(t) * action_dim; }
};

struct Dataset {
  std::string path;
  std::string format;  // "libero" | "calvin"
  std::vector<Episode> episodes;
  ActionStats stats;  // from manifest.json when present, else computed on load
  int action_dim = 0;
  int sim_joints = 0;                   // > 0 when the episodes come from the embedded simulator
  std::string sim_scenes = "per_task";  // manifest sim.scenes; older datasets have none
  nlohmann::json manifest;              // null when the data has none

  // The simulator that made the episodes (sim_joints > 0): its joints, and its action space,
  // "ee" when an action is (x, y, gripper) (action_dim 3; joint actions have J + 1 >= 4), and
  // how its scenes were drawn (evaluation scenes are drawn the same way).
  SimConfig sim_config() const;

  int64_t total_frames() const;
};

struct DatasetOptions {
  bool load_images = true;                    // false: metadata, actions and states only (inspect)
  std::string calvin_action_key = "actions";  // CALVIN: "actions" (absolute) or "rel_actions"
};

// Opens a dataset: a directory with manifest.json (generated), a LIBERO-style directory of
// *.hdf5 files, a single .hdf5 file, or a CALVIN split directory (ep_start_end_ids.npy).
// Every malformed input fails with one line naming the file and the key.
Dataset open_dataset(const std::string& path, const DatasetOptions& opt = {});

// Statistics over all frames of the episodes (Welford, in double).
ActionStats compute_action_stats(const std::vector<Episode>& episodes);

// XXH3-64 of what training reads from a dataset: every episode's id, task, instruction, sizes,
// frames, actions and states, in order. Independent of file layout and HDF5 metadata (times), so
// a dataset generated again from the same settings by the same build hashes the same: how a
// remote worker checks that it trains on the coordinator's data (docs/multihost.md).
uint64_t content_hash(const Dataset& ds);

// A human-readable summary (`covar data inspect`).
std::string describe(const Dataset& ds);

}  // namespace covar::data
