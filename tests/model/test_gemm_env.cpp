// Alone in its binary, so that the product library starts here and nowhere earlier.
#include <gtest/gtest.h>

#include <cstdlib>
#include <string>

#include "model/gemm.h"

namespace covar {

// libxsmm's initialisation adds OMP_PROC_BIND=TRUE (and I_MPI_SHM_HEAP=1) to the environment;
// every child of covar (local workers, sweep trials) inherited it, and libgomp then bound each
// child's main thread to the first CPU, so two local workers shared one core (model/gemm.cpp).
TEST(GemmLibrary, StartingItLeavesTheEnvironmentForChildProcessesAsItWas) {
  ASSERT_EQ(::unsetenv("OMP_PROC_BIND"), 0);
  ASSERT_EQ(::setenv("I_MPI_SHM_HEAP", "0", 1), 0);  // one the user set stays as it was
  set_gemm_precision(GemmPrecision::kFp32);          // starts libxsmm (where the build has it)
  EXPECT_EQ(std::getenv("OMP_PROC_BIND"), nullptr);
  ASSERT_NE(std::getenv("I_MPI_SHM_HEAP"), nullptr);
  EXPECT_EQ(std::string(std::getenv("I_MPI_SHM_HEAP")), "0");
}

}  // namespace covar
