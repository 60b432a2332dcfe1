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

uint32_t CounterRng::draw(uint64_t i) const {
  // Counter = (block, high words, step, sample); the word index picks a block and a lane.
  const uint64_t block = i >> 2;
  const std::array<uint32_t, 4> c = {static_cast<uint32_t>(block), static_cast<uint32_t>(block >> 32) ^ high_, step_,
                                     sample_};
  return philox4x32(c, key_)[i & 3];
}

double CounterRng::normal(uint64_t i) const {
  const double u1 = uniform(2 * i), u2 = uniform(2 * i + 1);
  return std::sqrt(-2.0 * std::log(u1)) * std::cos(2.0 * std::numbers::pi * u2);
}

}  // namespace covar
