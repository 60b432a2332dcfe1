#include "checkpoints/weights_hash.h"

#include <xxhash.h>

#include <algorithm>

#include "checkpoints/safetensors.h"
#include "core/error.h"

namespace covar {
namespace {

class Hasher {
 public:
  Hasher() : s_(XXH3_createState()) { XXH3_64bits_reset(s_); }
  ~Hasher() { XXH3_freeState(s_); }
  void u64(uint64_t v) { bytes(&v, 8); }  // little-endian host (static_assert in safetensors.cpp)
  void bytes(const void* p, size_t n) { XXH3_64bits_update(s_, p, n); }
  void str(std::string_view s) { u64(s.size()), bytes(s.data(), s.size()); }
  void tensor(std::string_view name, std::string_view dtype, const std::vector<int64_t>& shape, const void* data,
              size_t nbytes) {
    str(name), str(dtype), u64(shape.size());
    for (int64_t d : shape) u64(static_cast<uint64_t>(d));
    u64(nbytes), bytes(data, nbytes);
  }
  uint64_t digest() const { return XXH3_64bits_digest(s_); }

 private:
  XXH3_state_t* s_;
};

}  // namespace

uint64_t weights_hash(const std::vector<TensorEntry>& entries, std::span<const float> params) {
  std::vector<const TensorEntry*> order;
  for (const auto& e : entries) order.push_back(&e);
  std::sort(order.begin(), order.end(), [](auto* a, auto* b) { return a->name < b->name; });
  Hasher h;
  for (const TensorEntry* e : order) {
    COVAR_ASSERT(e->offset + e->numel <= params.size());
    h.tensor(e->name, "F32", e->shape, params.data() + e->offset, e->numel * sizeof(float));
  }
  return h.digest();
}

uint64_t weights_hash(const SafetensorsFile& file) {
  Hasher h;
  for (const auto& t : file.tensors()) {  // sorted by name
    const auto b = file.bytes(t);
    h.tensor(t.name, dtype_name(t.dtype), t.shape, b.data(), b.size());
  }
  return h.digest();
}

}  // namespace covar
