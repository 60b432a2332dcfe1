// The float-only safetensors reader of precomputed text embeddings and video latents
// (data/embeddings.cpp, separate from checkpoints/safetensors.cpp), on a file's bytes.
#include "data/embeddings.h"
#include "fuzz.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace covar;
  fuzz::expect_covar_error_or_success([&] {
    for (const auto& [name, t] :
         data::parse_safetensors(std::vector<uint8_t>(data, data + size), "fuzz_embeddings.safetensors"))
      if (static_cast<int64_t>(t.data.size()) != t.numel()) __builtin_trap();
  });
  return 0;
}
