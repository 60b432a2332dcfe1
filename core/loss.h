// What one shard's forward pass reports, from the model through the worker and the wire to the
// trainer: per-modality loss sums and the sample counts they are over. The trainer adds the
// shards of a step in shard order, so the step's losses do not depend on who computed them.
#pragma once

#include <array>
#include <bit>
#include <cstddef>
#include <cstdint>
#include <cstring>

namespace covar {

struct ShardLoss {
  enum Slot : size_t { kVideo = 0, kAction = 1, kTotal = 2, kRefine = 3, kSlots = 4 };
  std::array<double, kSlots> sum{};    // Σ over samples of each sample's loss (kTotal: weighted)
  std::array<double, kSlots> count{};  // the samples each sum is over (0: not this stage's)
  // The sender's wall time computing the shard, for the trainer's step timing (travels with the
  // statistics; never part of a result, never added).
  double compute_seconds = 0.0;

  void add(const ShardLoss& o) {
    for (size_t j = 0; j < kSlots; ++j) sum[j] += o.sum[j], count[j] += o.count[j];
  }
  double mean(Slot s) const { return count[s] > 0 ? sum[s] / count[s] : 0.0; }
  bool operator==(const ShardLoss&) const = default;
  // Bit for bit: a NaN loss is the same loss in every chunk of a shard (operator== says no).
  bool same_bits(const ShardLoss& o) const {
    return std::memcmp(sum.data(), o.sum.data(), sizeof sum) == 0 &&
           std::memcmp(count.data(), o.count.data(), sizeof count) == 0 &&
           std::memcmp(&compute_seconds, &o.compute_seconds, sizeof compute_seconds) == 0;
  }
};

// 1 when x is a NaN or an infinity (all exponent bits set), else 0: the test a step's gradient
// gets, whether the coordinator adds the shards (trainer) or the workers do (worker), so a
// non-finite shard is found the same way in both. Branch-free, to ride along in a summing loop.
inline uint32_t nonfinite_bit(float x) {
  return uint32_t((std::bit_cast<uint32_t>(x) & 0x7f800000u) == 0x7f800000u);
}

}  // namespace covar
