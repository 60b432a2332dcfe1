#include "data/clip.h"

#include <xxhash.h>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cmath>
#include <numeric>

#include "core/config.h"
#include "core/error.h"
#include "core/rng.h"
#include "data/rollout.h"
#include "data/sim.h"

namespace covar::data {

void read_config(const ConfigNode& n, ClipConfig& c) {
  n.read_in_range("frames", c.frames, 1, 256);
  n.read_in_range("frame_stride", c.frame_stride, 1, 64);
  n.read_in_range("action_steps", c.action_steps, 1, 1024);
  n.read_in_range("action_stride", c.action_stride, 1, 64);
  int res = 0;
  if (n.read_in_range("resolution", res, 4, 1024)) c.height = c.width = res;
  n.read_in_range("height", c.height, 4, 1024);
  n.read_in_range("width", c.width, 4, 1024);
  for (const char* k : {"frames", "action_steps", "resolution", "height", "width"}) n.no_default(k, "follows [model]");
  n.read_kind("normalize", c.normalize, kActionNormNames);
  n.read_in_range("val_fraction", c.val_fraction, 0.0, 0.9);
  n.read("split_seed", c.split_seed);
  n.read_kind("start", c.start, kClipStartNames);
  n.read_kind("actions", c.actions, kClipActionsNames);
  if (n.read("tasks", c.tasks)) {
    try {
      expand_tasks(c.tasks);
    } catch (const Error& e) {
      n.fail("tasks", e.what());
    }
  }
  n.check_unknown();
}

ActionNormalizer::ActionNormalizer(const ActionStats& s, ActionNorm m) : mode(kind_name(m, kActionNormNames)) {
  const size_t l = s.mean.size();
  offset.assign(l, 0.0);
  scale.assign(l, 1.0);
  for (size_t d = 0; d < l; ++d) {
    if (m == ActionNorm::kMinmax) {
      offset[d] = 0.5 * (s.min[d] + s.max[d]);
      scale[d] = std::max(0.5 * (s.max[d] - s.min[d]), 1e-6);
    } else if (m == ActionNorm::kMeanstd) {
      offset[d] = s.mean[d];
      scale[d] = std::max(s.std[d], 1e-6);
    }
  }
}

void ActionNormalizer::normalize(const float* raw, float* out, int64_t rows) const {
  const int l = dims();
  for (int64_t r = 0; r < rows; ++r)
    for (int d = 0; d < l; ++d) {
      const size_t i = static_cast<size_t>(r * l + d);
      if (r > 0 && r < delta_rows && d < l - 1)
        out[i] = static_cast<float>((double(raw[i]) - raw[d] - delta_offset[i]) / delta_scale[i]);
      else
        out[i] = static_cast<float>((raw[i] - offset[d]) / scale[d]);
    }
}

void ActionNormalizer::denormalize(const float* norm, float* out, int64_t rows) const {
  const int l = dims();
  for (int64_t r = 0; r < rows; ++r)
    for (int d = 0; d < l; ++d) {
      const size_t i = static_cast<size_t>(r * l + d);
      if (r > 0 && r < delta_rows && d < l - 1)
        out[i] = static_cast<float>(double(out[d]) + norm[i] * delta_scale[i] + delta_offset[i]);
      else
        out[i] = static_cast<float>(norm[i] * scale[d] + offset[d]);
    }
}

namespace {

// Min-max statistics of a_{t0 + k·stride} - a_{t0} (clamped to the episode) per (row k, dim) over
// every start t0 of every episode: deterministic, the same for every split's sampler.
void delta_stats(const Dataset& ds, const ClipConfig& cfg, ActionNormalizer& n) {
  const int l = ds.action_dim, T = cfg.action_steps;
  std::vector<double> lo(size_t(T) * l, 0.0), hi(size_t(T) * l, 0.0);
  for (const Episode& ep : ds.episodes)
    for (int t0 = 0; t0 < ep.frames; ++t0)
      for (int k = 1; k < T; ++k) {
        const int t = std::min(t0 + k * cfg.action_stride, ep.frames - 1);
        for (int d = 0; d < l - 1; ++d) {
          const double v = double(ep.action(t)[d]) - ep.action(t0)[d];
          const size_t i = size_t(k) * l + d;
          lo[i] = std::min(lo[i], v);
          hi[i] = std::max(hi[i], v);
        }
      }
  n.delta_rows = T;
  n.delta_offset.assign(size_t(T) * l, 0.0);
  n.delta_scale.assign(size_t(T) * l, 1.0);
  for (size_t i = 0; i < lo.size(); ++i) {
    n.delta_offset[i] = 0.5 * (lo[i] + hi[i]);
    n.delta_scale[i] = std::max(0.5 * (hi[i] - lo[i]), 1e-3);
  }
}

}  // namespace

std::vector<bool> validation_mask(const Dataset& ds, const ClipConfig& cfg) {
  const size_t n = ds.episodes.size();
  std::vector<std::pair<double, size_t>> keyed;
  for (size_t i = 0; i < n; ++i) {
    const std::string& id = ds.episodes[i].id;
    const CounterRng rng(cfg.split_seed, RngStream::kSplit, 1, 0, XXH64(id.data(), id.size(), 0));
    keyed.emplace_back(rng.uniform(0), i);
  }
  std::sort(keyed.begin(), keyed.end());
  size_t nval = static_cast<size_t>(std::ceil(cfg.val_fraction * static_cast<double>(n) - 1e-9));
  if (cfg.val_fraction > 0 && n >= 2) nval = std::max<size_t>(nval, 1);
  nval = std::min(nval, n > 0 ? n - 1 : 0);
  std::vector<bool> mask(n, false);
  for (size_t k = 0; k < nval; ++k) mask[keyed[k].second] = true;
  return mask;
}

ClipSampler::ClipSampler(const Dataset& ds, const ClipConfig& cfg, Split split)
    : ds_(ds), cfg_(cfg), split_(split), norm_(ds.stats, cfg.normalize) {
  const std::vector<bool> val = validation_mask(ds, cfg);
  const std::vector<std::string> tasks = cfg.tasks.empty() ? std::vector<std::string>{} : expand_tasks(cfg.tasks);
  for (size_t i = 0; i < ds.episodes.size(); ++i) {
    if (split == Split::kTrain && val[i]) continue;
    if (split == Split::kVal && !val[i]) continue;
    if (!cfg.tasks.empty()) {
      const Episode& e = ds.episodes[i];
      bool keep = std::find(tasks.begin(), tasks.end(), e.task) != tasks.end() ||
                  std::find(cfg.tasks.begin(), cfg.tasks.end(), e.task_group) != cfg.tasks.end();
      if (!keep) continue;
    }
    episodes_.push_back(static_cast<int>(i));
  }
  if (cfg.actions == ClipActions::kDelta && ds.action_dim >= 2) delta_stats(ds, cfg, norm_);
  if (norm_.dims() != ds.action_dim)
    fail("{}: key 'action_stats': {} dims, the episodes have {}", ds.path, norm_.dims(), ds.action_dim);
}

int ClipSampler::span() const {
  return std::max((cfg_.frames - 1) * cfg_.frame_stride, (cfg_.action_steps - 1) * cfg_.action_stride) + 1;
}

Clip ClipSampler::sample(uint64_t seed, uint32_t stage, uint64_t step, uint64_t index) const {
  if (episodes_.empty())
    fail("{}: key '/': no {} episodes to sample (of {}; val_fraction {}{})", ds_.path,
         split_ == Split::kTrain ? "training"
         : split_ == Split::kVal ? "validation"
                                 : "",
         ds_.episodes.size(), cfg_.val_fraction, cfg_.tasks.empty() ? "" : ", task filter");
  const CounterRng rng(seed, RngStream::kClip, stage, step, index);
  const int e = episodes_[rng.below(0, episodes_.size())];
  const int n = ds_.episodes[e].frames;
  // "random": any frame of the episode (past its end the clip holds the final frame and action),
  // so a closed-loop policy sees every state a rollout passes through.
  const int t0 = cfg_.start == ClipStart::kRandom ? static_cast<int>(rng.below(1, static_cast<uint64_t>(n))) : 0;
  return clip_at(e, t0);
}

ClipBatch ClipSampler::batch(uint64_t seed, uint32_t stage, uint64_t step, const ShardRange& r) const {
  ClipBatch b;
  b.size = r.size();
  b.frames = cfg_.frames;
  b.height = cfg_.height;
  b.width = cfg_.width;
  b.action_steps = cfg_.action_steps;
  b.action_dim = ds_.action_dim;
  for (int64_t i = r.begin; i < r.end; ++i) {
    Clip c = sample(seed, stage, step, static_cast<uint64_t>(i));
    b.video.insert(b.video.end(), c.video.begin(), c.video.end());
    b.actions.insert(b.actions.end(), c.actions.begin(), c.actions.end());
    b.raw_actions.insert(b.raw_actions.end(), c.raw_actions.begin(), c.raw_actions.end());
    b.instructions.push_back(c.instruction);
    c.video.clear();
    c.actions.clear();
    c.raw_actions.clear();
    b.clips.push_back(std::move(c));
  }
  return b;
}

Clip ClipSampler::clip_at(int e, int t0) const {
  const Episode& ep = ds_.episodes.at(e);
  COVAR_ASSERT(t0 >= 0 && t0 < ep.frames, "clip start {} outside episode of {} frames", t0, ep.frames);
  if (ep.rgb.empty()) fail("{}: episode '{}' was opened without images", ep.file, ep.id);
  Clip c;
  c.frames = cfg_.frames;
  c.height = cfg_.height;
  c.width = cfg_.width;
  c.action_steps = cfg_.action_steps;
  c.action_dim = ep.action_dim;
  c.episode = e;
  c.start = t0;
  c.episode_id = ep.id;
  c.task = ep.task;
  c.task_group = ep.task_group;
  c.instruction = ep.instruction;
  const int last = ep.frames - 1;

  const size_t plane = static_cast<size_t>(c.height) * c.width;
  c.video.resize(static_cast<size_t>(c.frames) * 3 * plane);  // (F, 3, H, W)
  for (int f = 0; f < c.frames; ++f) {
    const int t = std::min(t0 + f * cfg_.frame_stride, last);
    c.frame_index.push_back(t);
    frame_to_tensor(ep.frame(t), ep.height, ep.width, c.height, c.width,
                    c.video.data() + static_cast<size_t>(f) * 3 * plane);
  }
  const int l = c.action_dim;
  c.raw_actions.resize(static_cast<size_t>(c.action_steps) * l);  // (T, L)
  for (int k = 0; k < c.action_steps; ++k) c.action_index.push_back(std::min(t0 + k * cfg_.action_stride, last));
  clip_action_rows(ep.actions.data(), ep.frames, l, t0, c.action_steps, cfg_.action_stride, c.raw_actions.data());
  c.actions.resize(c.raw_actions.size());
  norm_.normalize(c.raw_actions.data(), c.actions.data(), c.action_steps);
  if (!ep.states.empty())
    c.init_state.assign(ep.states.begin() + static_cast<size_t>(t0) * ep.state_dim,
                        ep.states.begin() + static_cast<size_t>(t0 + 1) * ep.state_dim);
  return c;
}

void frame_to_tensor(const uint8_t* rgb, int src_h, int src_w, int h, int w, float* out) {
  const cv::Mat src(src_h, src_w, CV_8UC3, const_cast<uint8_t*>(rgb));
  cv::Mat resized;
  if (src_h != h || src_w != w) {
    const int interp = (h <= src_h && w <= src_w) ? cv::INTER_AREA : cv::INTER_LINEAR;
    cv::resize(src, resized, cv::Size(w, h), 0, 0, interp);
  }
  const cv::Mat& img = resized.empty() ? src : resized;
  COVAR_ASSERT(img.isContinuous(), "frame buffers are continuous");
  // v·(2/255) − 1, clamped so 255 maps to exactly 1 (with FMA contraction the product
  // overshoots by one ulp). A flat loop per channel plane vectorises; a lookup table does not.
  const size_t plane = static_cast<size_t>(h) * w;
  const uint8_t* px = img.ptr<uint8_t>(0);
  float* o0 = out;
  float* o1 = out + plane;
  float* o2 = out + 2 * plane;
  constexpr float k = 2.0f / 255.0f;
  for (size_t i = 0; i < plane; ++i) {
    o0[i] = std::min(px[3 * i] * k - 1.0f, 1.0f);
    o1[i] = std::min(px[3 * i + 1] * k - 1.0f, 1.0f);
    o2[i] = std::min(px[3 * i + 2] * k - 1.0f, 1.0f);
  }
}

Clip sample_clip(const Dataset& ds, const ClipConfig& cfg, uint64_t seed, uint32_t stage, uint64_t step, uint64_t index,
                 Split split) {
  return ClipSampler(ds, cfg, split).sample(seed, stage, step, index);
}

ShardRange shard_range(int64_t global_batch, int shards, int shard) {
  COVAR_ASSERT(shards >= 1 && shard >= 0 && shard < shards, "shard {} of {}", shard, shards);
  COVAR_ASSERT(global_batch >= 0, "global batch {}", global_batch);
  const int64_t base = global_batch / shards, extra = global_batch % shards;
  ShardRange r;
  r.begin = shard * base + std::min<int64_t>(shard, extra);
  r.end = r.begin + base + (shard < extra ? 1 : 0);
  return r;
}

}  // namespace covar::data
