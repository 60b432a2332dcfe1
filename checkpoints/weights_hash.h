// weights_hash: one XXH3-64 over a set of named tensors, so two runs' weights can be compared
// with one line (`covar ckpt inspect` prints it). Defined (docs/checkpoints.md) as XXH3-64 of
// the concatenation, over tensors in byte-wise ascending name order, of
//   u64 len(name) | name | u64 len(dtype) | dtype ("F32") | u64 ndim | ndim x i64 dims |
//   u64 nbytes | raw little-endian data
// (all integers little-endian). An arena hashes as F32, so it equals the hash of the
// model.safetensors saved from it.
#pragma once

#include <cstdint>
#include <span>
#include <string>
#include <vector>

#include "model/arena.h"

namespace covar {

class SafetensorsFile;

uint64_t weights_hash(const std::vector<TensorEntry>& entries, std::span<const float> params);
inline uint64_t weights_hash(const ParamArena<float>& arena) {
  return weights_hash(arena.entries(), arena.params());
}
uint64_t weights_hash(const SafetensorsFile& file);

}  // namespace covar
