// The safetensors reader (checkpoints/safetensors.cpp) as `covar ckpt inspect` and init.from use
// it: parse and validate the header, then convert every tensor.
#include "checkpoints/safetensors.h"

#include "fuzz.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace covar;
  fuzz::expect_covar_error_or_success([&] {
    const SafetensorsFile f = SafetensorsFile::parse(std::vector<uint8_t>(data, data + size), "fuzz.safetensors");
    for (const auto& t : f.tensors()) {
      if (f.find(t.name) != &t) __builtin_trap();
      if (f.bytes(t).size() != t.numel * dtype_size(t.dtype)) __builtin_trap();
      fuzz::expect_covar_error_or_success([&] { f.to_float(t); });
      fuzz::expect_covar_error_or_success([&] { f.to_int64(t); });
    }
  });
  return 0;
}
