// Clip sampling (DESIGN §3, docs/datasets.md "Clips").
//
// A clip starting at episode frame t0 holds
//   video  frames t0 + f·frame_stride,  f = 0..F-1          (F, 3, H, W) float in [-1, 1]
//   actions      t0 + k·action_stride, k = 0..T-1           (T, L) normalised per dimension
// so video frame 0 is the observation v0 and action row 0 is the arm state a0 at that same frame
// (actions[t] of an episode is the absolute joint state + gripper at frame t). Indices past the
// episode's last frame repeat the last frame / action (the arm holds still after a demo ends).
// t0 is uniform over [0, N - 1] with start = "random" (clips past the end are padded), or 0 with
// start = "episode_start".
//
// Which episode and t0 a sample gets is a pure function of (seed, stage, step, index) through
// CounterRng(seed, kClip, stage, step, index); `index` is the sample's position in the GLOBAL
// batch, and shard_range() cuts the global batch into S micro-shards fixed by the config, so no
// result depends on how many workers there are.
//
//   ClipConfig cfg;  read_config(node, cfg);
//   ClipSampler train(ds, cfg, Split::kTrain);
//   ShardRange r = shard_range(global_batch, cfg_shards, shard);
//   for (int64_t i = r.begin; i < r.end; ++i) Clip c = train.sample(seed, stage, step, i);
#pragma once

#include <array>
#include <cstdint>
#include <string>
#include <vector>

#include "data/dataset.h"

namespace covar {
class ConfigNode;
}

namespace covar::data {

// Kinds of the [data.clip] keys below (ConfigNode::read_kind).
enum class ActionNorm { kMinmax, kMeanstd, kNone };
inline constexpr std::array<const char*, 3> kActionNormNames{"minmax", "meanstd", "none"};
enum class ClipStart { kRandom, kEpisodeStart };
inline constexpr std::array<const char*, 2> kClipStartNames{"random", "episode_start"};
enum class ClipActions { kAbsolute, kDelta };
inline constexpr std::array<const char*, 2> kClipActionsNames{"absolute", "delta"};

struct ClipConfig {
  int frames = 8;                                // F
  int frame_stride = 2;                          // episode frames between video frames
  int action_steps = 16;                         // T
  int action_stride = 1;                         // episode frames between action rows
  int height = 32, width = 32;                   // model resolution (`resolution = R` sets both)
  ActionNorm normalize = ActionNorm::kMinmax;    // minmax -> [-1, 1] | meanstd -> z-score | none
  double val_fraction = 0.1;                     // episodes held out for validation
  uint64_t split_seed = 0;                       // which episodes are validation (independent of the run seed)
  ClipStart start = ClipStart::kRandom;          // random | episode_start
  ClipActions actions = ClipActions::kAbsolute;  // absolute | delta: rows k >= 1 relative to row 0 (below)
  std::vector<std::string> tasks;                // only these tasks or task groups (empty = all)
};
void read_config(const ConfigNode& n, ClipConfig& c);

enum class Split { kTrain, kVal, kAll };

// Per-dimension normalisation from dataset statistics (stored in checkpoints later). It works on
// clip-shaped arrays: rows 0..rows-1 of a clip, row 0 = a0.
//  - absolute: every row (raw - offset) / scale per dimension;
//  - delta (ClipConfig::actions = "delta"): row 0 and the last dimension (the gripper) as
//    absolute; rows k >= 1 of the other dims as a_k - a_0, min-max normalised per (row, dim)
//    over every clip start of the dataset, so the few frames a closed-loop policy executes are
//    resolved as finely as the whole plan (a joint error of 0.1 normalised units is then a tenth
//    of the motion at that row, not a tenth of the joint's range).
struct ActionNormalizer {
  std::string mode = "minmax";                    // kActionNormNames: as the bundle names it
  std::vector<double> offset, scale;              // normalised = (raw - offset) / scale
  std::vector<double> delta_offset, delta_scale;  // (delta_rows, L) for delta actions; empty: absolute
  int delta_rows = 0;

  ActionNormalizer() = default;
  ActionNormalizer(const ActionStats& stats, ActionNorm mode);
  void normalize(const float* raw, float* out, int64_t rows) const;     // (rows, L)
  void denormalize(const float* norm, float* out, int64_t rows) const;  // (rows, L)
  int dims() const { return static_cast<int>(offset.size()); }
};

struct Clip {
  int frames = 0, height = 0, width = 0, action_steps = 0, action_dim = 0;
  std::vector<float> video;        // (F, 3, H, W) in [-1, 1]
  std::vector<float> actions;      // (T, L) normalised
  std::vector<float> raw_actions;  // (T, L) as stored
  std::vector<int> frame_index;    // (F) episode frame of each video frame
  std::vector<int> action_index;   // (T) episode frame of each action row
  int episode = -1;                // index into Dataset::episodes
  int start = 0;                   // t0
  std::string episode_id, task, task_group, instruction;
  std::vector<double> init_state;  // (D) simulator state at t0; empty for non-simulator data
};

// Micro-shard `shard` of S = shards over a global batch: contiguous [begin, end), the first
// global_batch % S shards one sample longer.
struct ShardRange {
  int64_t begin = 0, end = 0;
  int64_t size() const { return end - begin; }
};
ShardRange shard_range(int64_t global_batch, int shards, int shard);

// A shard's clips stacked (sample b = global index range.begin + b).
struct ClipBatch {
  int64_t size = 0;
  int frames = 0, height = 0, width = 0, action_steps = 0, action_dim = 0;
  std::vector<float> video;               // (B, F, 3, H, W)
  std::vector<float> actions;             // (B, T, L) normalised
  std::vector<float> raw_actions;         // (B, T, L)
  std::vector<std::string> instructions;  // (B)
  std::vector<Clip> clips;                // (B) metadata (video/actions moved out: empty)
};

// The episodes of one split. An empty split (e.g. val_fraction = 0) is allowed; sample() on it
// fails with one line. sample() and clip_at() are const and thread-safe.
class ClipSampler {
 public:
  ClipSampler(const Dataset& ds, const ClipConfig& cfg, Split split = Split::kTrain);

  Clip sample(uint64_t seed, uint32_t stage, uint64_t step, uint64_t index) const;
  // The samples [r.begin, r.end) of global batch `step`, stacked.
  ClipBatch batch(uint64_t seed, uint32_t stage, uint64_t step, const ShardRange& r) const;
  // A fixed clip (evaluation, preview).
  Clip clip_at(int episode, int start) const;

  const std::vector<int>& episodes() const { return episodes_; }  // indices into ds.episodes
  const ActionNormalizer& normalizer() const { return norm_; }
  const ClipConfig& config() const { return cfg_; }
  int span() const;

 private:
  const Dataset& ds_;
  ClipConfig cfg_;
  Split split_;
  std::vector<int> episodes_;
  ActionNormalizer norm_;
};

// Validation membership: the ceil(val_fraction · n) episodes (at least 1 when n >= 2 and
// val_fraction > 0) with the smallest hash u(split_seed, episode id). Depends only on the ids.
std::vector<bool> validation_mask(const Dataset& ds, const ClipConfig& cfg);

// One-call form of ClipSampler::sample (builds the episode list each call).
Clip sample_clip(const Dataset& ds, const ClipConfig& cfg, uint64_t seed, uint32_t stage, uint64_t step, uint64_t index,
                 Split split = Split::kTrain);

// One RGB frame (src_h, src_w, 3) uint8 -> (3, h, w) float in [-1, 1], resized exactly as clips
// are (INTER_AREA when shrinking, INTER_LINEAR when growing). Use it for observations rendered
// during evaluation so they match the training clips.
void frame_to_tensor(const uint8_t* rgb, int src_h, int src_w, int h, int w, float* out);

}  // namespace covar::data
