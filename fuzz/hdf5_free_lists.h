// For the HDF5 fuzz targets: each HDF5 file, created or opened, gets a metadata cache whose struct
// (H5C_t, with a 64 Ki-entry hash table: over 0.5 MB) comes from HDF5's free lists; past their
// default per-list limit (64 KiB) HDF5 hands it back to malloc when the file closes, and under
// ASan a block that large is mmapped, zeroed and unmapped again for every file: three quarters of
// an execution's time went to that and its page faults (perf, docs/fuzzing.md). With the limits
// lifted HDF5 keeps the block for the next file. Only HDF5's own allocations are affected.
#pragma once

#include <hdf5.h>

namespace covar::fuzz {

inline void keep_hdf5_free_lists() {
  static const bool done = H5set_free_list_limits(-1, -1, -1, -1, -1, -1) >= 0;
  (void)done;
}

}  // namespace covar::fuzz
