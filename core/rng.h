// Counter-based random numbers (Philox4x32-10). Every draw in covar is a pure function of
// (seed, stream, step, sample, index): no generator state to save, and results never depend on
// which worker or thread made them, or on how many there are.
#pragma once

#include <array>
#include <cmath>
#include <cstdint>
#include <string_view>

namespace covar {

// One Philox4x32-10 block: 4 random 32-bit words from a 128-bit counter and a 64-bit key.
std::array<uint32_t, 4> philox4x32(std::array<uint32_t, 4> counter, std::array<uint32_t, 2> key);

// Streams keep the draws of different purposes apart.
enum class RngStream : uint32_t {
  kClip = 1,      // which clip and frame offset a sample gets
  kTimestep = 2,  // rectified-flow timesteps
  kNoise = 3,     // rectified-flow noise x1
  kTextDrop = 4,  // CFG text dropout
  kInit = 5,      // parameter initialisation
  kSampler = 6,   // sampling noise
  kSim = 7,       // simulator scenes
  kSplit = 8,     // dataset splits and other bookkeeping
  kTest = 99,
};

// A view onto the random sequence of one (seed, stream, stage, step, sample). draw(i) is the i-th
// 32-bit word; uniform(i) and normal(i) are pure functions of i as well.
class CounterRng {
 public:
  CounterRng(uint64_t seed, RngStream stream, uint32_t stage, uint64_t step, uint64_t sample);

  uint32_t draw(uint64_t i) const;
  // Uniform in (0, 1), never exactly 0 or 1.
  double uniform(uint64_t i) const { return unit(draw(i)); }
  // Standard normal by Box–Muller on draws 2i and 2i+1 (one Philox block holds both).
  double normal(uint64_t i) const;
  // out[j] = normal(first + j) for j < n: the same values, one Philox block per two of them.
  void normals(uint64_t first, int64_t n, double* out) const;
  // f(j, normal(first + j)) for j = 0 .. n-1 in order, the values drawn by normals() in chunks.
  template <class F>
  void for_each_normal(uint64_t first, int64_t n, F&& f) const {
    double z[256];
    for (int64_t j0 = 0; j0 < n; j0 += 256) {
      const int64_t c = n - j0 < 256 ? n - j0 : 256;
      normals(first + uint64_t(j0), c, z);
      for (int64_t j = 0; j < c; ++j) f(j0 + j, z[j]);
    }
  }
  // Uniform integer in [0, n).
  uint64_t below(uint64_t i, uint64_t n) const {
    return static_cast<uint64_t>(uniform(i) * static_cast<double>(n)) % n;
  }

 private:
  std::array<uint32_t, 4> block(uint64_t b) const;  // words 4b .. 4b+3
  static double unit(uint32_t w) { return (static_cast<double>(w) + 0.5) * (1.0 / 4294967296.0); }
  static double box_muller(uint32_t w1, uint32_t w2);

  std::array<uint32_t, 2> key_;    // from (seed, stream, stage)
  uint32_t step_, sample_, high_;  // counter words besides the block index
};

// FNV-1a, 64 bits: a stable small hash of a name (a parameter's init stream, a run's DDS domain).
constexpr uint64_t fnv1a64(std::string_view s) {
  uint64_t h = 0xcbf29ce484222325ull;
  for (const char c : s) h = (h ^ static_cast<unsigned char>(c)) * 0x100000001b3ull;
  return h;
}

}  // namespace covar
