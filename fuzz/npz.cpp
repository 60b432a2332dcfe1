// A zip archive of .npy members (data/numpy_io.cpp: zip directory, zip64 extras, stored and
// deflated members, CRC), as CALVIN's episode_XXXXXXX.npz frames are read.
#include "data/numpy_io.h"
#include "fuzz.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace covar;
  const data::Bytes zip(data, data + size);
  fuzz::expect_covar_error_or_success([&] {
    for (const auto& [key, a] : data::parse_npz(zip, "fuzz.npz"))
      if (!a.is_object()) data::npy_to_double(a, "fuzz.npz: key '" + key + "'");
  });
  return 0;
}
