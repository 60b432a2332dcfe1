// A batch of synthetic inputs of a model's shapes, for benchmarks (`covar bench`,
// bench/bench_model): video in [-1, 1] from the test RNG stream, constant actions and text.
// Speed does not depend on the values.
#pragma once

#include <cstdint>
#include <vector>

#include "core/rng.h"
#include "model/flow.h"

namespace covar {

struct SyntheticBatch {
  std::vector<std::vector<float>> video, actions, text;
  std::vector<std::vector<int32_t>> ids;
  std::vector<std::vector<uint8_t>> mask;
  std::vector<FlowSample> samples;

  SyntheticBatch(const ModelConfig& m, int B) {
    for (int b = 0; b < B; ++b) {
      const CounterRng r(b, RngStream::kTest, 0, 0, 0);
      video.emplace_back(size_t(m.video_tokens()) * m.patch_dim());
      for (size_t i = 0; i < video[b].size(); ++i) video[b][i] = float(2 * r.uniform(i) - 1);
      actions.emplace_back(size_t(m.action_steps) * m.action_dim, 0.1f);
      ids.emplace_back(m.text.tokens, 2);
      mask.emplace_back(m.text.tokens, 1);
      text.emplace_back(
          m.text.encoder == TextSource::kPrecomputed ? size_t(m.text.tokens) * m.text.precomputed_width() : 0, 0.f);
    }
    for (int b = 0; b < B; ++b)
      samples.push_back({video[b].data(), m.with_action ? actions[b].data() : nullptr, ids[b].data(), mask[b].data(),
                         text[b].empty() ? nullptr : text[b].data(), uint64_t(b)});
  }
  // The first sample as a sampling request (its first frame, a0, text).
  SampleRequest request(uint64_t seed) const {
    return {video[0].data(), samples[0].actions, ids[0].data(), mask[0].data(), samples[0].text_precomputed, seed};
  }
};

}  // namespace covar
