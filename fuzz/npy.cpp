// One .npy file (data/numpy_io.cpp) as the CALVIN reader takes it: parse, then numeric arrays
// converted to double and object arrays unpickled (np.load(allow_pickle=True)).
#include "data/numpy_io.h"
#include "fuzz.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace covar;
  fuzz::expect_covar_error_or_success([&] {
    const data::NpyArray a = data::parse_npy(data::Bytes(data, data + size), "fuzz.npy");
    if (a.is_object()) {
      data::unpickle(a.data, "fuzz.npy");
    } else {
      const std::vector<double> v = data::npy_to_double(a, "fuzz.npy");
      if (static_cast<int64_t>(v.size()) != a.numel()) __builtin_trap();
    }
  });
  return 0;
}
