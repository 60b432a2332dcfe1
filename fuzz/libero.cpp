// The LIBERO reader (data/libero.cpp) on an HDF5 file image in memory, images loaded as
// `covar data preview` and training do. HDF5 itself is not instrumented: a crash inside it is
// reported too (with an uninstrumented stack), but coverage guides only through covar's code.
#include "data/libero.h"
#include "fuzz.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace covar;
  fuzz::expect_covar_error_or_success([&] {
    data::LiberoTaskInfo info;
    data::read_libero_image(std::span<const uint8_t>(data, size), "fuzz_demo.hdf5", true, &info);
  });
  return 0;
}
