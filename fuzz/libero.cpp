// The LIBERO reader (data/libero.cpp) on an HDF5 file image in memory, images loaded as
// `covar data preview` and training do. HDF5 itself is not instrumented: a crash inside it is
// reported too (with an uninstrumented stack), but coverage guides only through covar's code.
// HDF5 leaks on some corrupt files by itself (fuzz/regressions/libero/: H5Gopen2 failing on a
// damaged object header), so LeakSanitizer ignores allocations made inside libhdf5
// (fuzz/lsan.supp); what covar owes HDF5 — closing every handle it opened — is checked here.
#include <hdf5.h>

#include "data/libero.h"
#include "fuzz.h"
#include "hdf5_free_lists.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace covar;
  fuzz::keep_hdf5_free_lists();
  fuzz::expect_covar_error_or_success([&] {
    data::LiberoTaskInfo info;
    data::read_libero_image(std::span<const uint8_t>(data, size), "fuzz_demo.hdf5", true, &info);
  });
  if (H5Fget_obj_count(H5F_OBJ_ALL, H5F_OBJ_ALL) != 0) {
    std::fprintf(stderr, "HDF5 objects left open: %zd\n",
                 static_cast<ssize_t>(H5Fget_obj_count(H5F_OBJ_ALL, H5F_OBJ_ALL)));
    __builtin_trap();
  }
  return 0;
}
