#include "core/rng.h"

#include <numbers>

namespace covar {

std::array<uint32_t, 4> philox4x32(std::array<uint32_t, 4> c, std::array<uint32_t, 2> k) {
  constexpr uint32_t kM0 = 0xD2511F53u, kM1 = 0xCD9E8D57u;
  constexpr uint32_t kW0 = 0x9E3779B9u, kW1 = 0xBB67AE85u;
  for (int round = 0; round < 10; ++round) {
    const uint64_t p0 = static_cast<uint64_t>(kM0) * c[0];
    const uint64_t p1 = static_cast<uint64_t>(kM1) * c[2];
    c = {static_cast<uint32_t>(p1 >> 32) ^ c[1] ^ k[0], static_cast<uint32_t>(p1),
         static_cast<uint32_t>(p0 >> 32) ^ c[3] ^ k[1], static_cast<uint32_t>(p0)};
    k[0] += kW0;
    k[1] += kW1;
  }
  return c;
}

namespace {
uint64_t splitmix64(uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}
}  // namespace

CounterRng::CounterRng(uint64_t seed, RngStream stream, uint32_t stage, uint64_t step, uint64_t sample) {
  const uint64_t k = splitmix64(seed ^ splitmix64((static_cast<uint64_t>(stream) << 32) | stage));
  key_ = {static_cast<uint32_t>(k), static_cast<uint32_t>(k >> 32)};
  step_ = static_cast<uint32_t>(step);
  sample_ = static_cast<uint32_t>(sample);
  high_ = static_cast<uint32_t>(splitmix64(((step >> 32) << 32) | (sample >> 32)));
}

std::array<uint32_t, 4> CounterRng::block(uint64_t b) const {
  // Counter = (block, high words, step, sample).
  return philox4x32({static_cast<uint32_t>(b), static_cast<uint32_t>(b >> 32) ^ high_, step_, sample_}, key_);
}

uint32_t CounterRng::draw(uint64_t i) const {
  return block(i >> 2)[i & 3];  // the word index picks a block and a lane
}

double CounterRng::box_muller(uint32_t w1, uint32_t w2) {
  return std::sqrt(-2.0 * std::log(unit(w1))) * std::cos(2.0 * std::numbers::pi * unit(w2));
}

double CounterRng::normal(uint64_t i) const {
  // Draws 2i and 2i+1 are lanes 2(i & 1) and 2(i & 1) + 1 of block i / 2.
  const std::array<uint32_t, 4> w = block(i >> 1);
  const int lane = int(i & 1) * 2;
  return box_muller(w[lane], w[lane + 1]);
}

void CounterRng::normals(uint64_t first, int64_t n, double* out) const {
  int64_t j = 0;
  if (n > 0 && (first & 1)) out[j++] = normal(first);
  for (; j + 2 <= n; j += 2) {
    const std::array<uint32_t, 4> w = block((first + j) >> 1);
    out[j] = box_muller(w[0], w[1]);
    out[j + 1] = box_muller(w[2], w[3]);
  }
  if (j < n) out[j] = normal(first + j);
}

}  // namespace covar
