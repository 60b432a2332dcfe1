// A tiny model for whole-model checks: every path of the real model at a size where double-
// precision finite differences over every parameter tensor take a second.
#pragma once

#include <cstdint>
#include <vector>

#include "core/rng.h"
#include "model/covar.h"
#include "model/flow.h"

namespace covar::testing {

inline ModelConfig tiny_model(const std::string& coupling, const std::string& head) {
  ModelConfig c;
  c.frames = 3;
  c.channels = 3;
  c.height = 4;
  c.width = 4;
  c.patch = 2;
  c.hidden = 16;
  c.depth = 2;
  c.heads = 2;
  c.mlp_ratio = 2.0;
  c.action_steps = 4;
  c.action_dim = 3;
  c.action_hidden = coupling == "self" ? 16 : 12;
  c.action_heads = 2;
  c.coupling = kind_of<Coupling>(coupling, kCouplingNames);
  c.action_head = kind_of<ActionHead>(head, kActionHeadNames);
  c.unet.dims = {8, 12};
  c.unet.kernel = 3;
  c.unet.groups = 4;
  c.resnet_blocks = 1;
  c.text.tokens = 4;
  c.text.width = 8;
  c.text.depth = 1;
  c.text.heads = 2;
  c.text.vocab_size = 10;
  c.freq_dim = 8;
  return c;
}

// n values uniform in [-scale, scale), keyed by seed.
inline std::vector<float> tiny_values(size_t n, uint64_t seed, double scale) {
  const CounterRng rng(seed, RngStream::kTest, 0, 0, 0);
  std::vector<float> v(n);
  for (size_t i = 0; i < n; ++i) v[i] = float(scale * (2 * rng.uniform(i) - 1));
  return v;
}

// Inputs for a tiny model: B samples of clean tokens, actions and text.
struct TinyBatch {
  std::vector<std::vector<float>> video, actions;
  std::vector<std::vector<int32_t>> ids;
  std::vector<std::vector<uint8_t>> mask;
  std::vector<FlowSample> samples;

  TinyBatch(const ModelConfig& m, int B, uint64_t seed) {
    const int Lt = m.text.tokens;
    for (int b = 0; b < B; ++b) {
      video.push_back(tiny_values(size_t(m.video_tokens()) * m.patch_dim(), seed + 10 * b, 0.8));
      actions.push_back(tiny_values(size_t(m.action_steps) * m.action_dim, seed + 10 * b + 1, 0.8));
      ids.push_back(std::vector<int32_t>(Lt, 0));
      mask.push_back(std::vector<uint8_t>(Lt, 0));
      for (int k = 0; k < 2; ++k) ids[b][k] = 2 + (b * 3 + k) % 7, mask[b][k] = 1;
    }
    for (int b = 0; b < B; ++b)
      samples.push_back({video[b].data(), actions[b].data(), ids[b].data(), mask[b].data(), nullptr, uint64_t(b)});
  }
};

}  // namespace covar::testing
