// Little-endian scalars in byte buffers, for the readers and writers of binary formats
// (safetensors, .npy, zip fixtures). covar only builds for little-endian hosts (x86-64), so a
// copy is the conversion.
#pragma once

#include <cstdint>
#include <cstring>
#include <vector>

namespace covar {

// The T stored at p (no alignment needed).
template <class T>
T load_le(const uint8_t* p) {
  T v;
  std::memcpy(&v, p, sizeof(T));
  return v;
}

// Appends v's bytes to b.
template <class T>
void append_le(std::vector<uint8_t>& b, T v) {
  const size_t n = b.size();
  b.resize(n + sizeof(T));
  std::memcpy(b.data() + n, &v, sizeof(T));
}

}  // namespace covar
