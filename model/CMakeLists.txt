add_library(covar_model arena.cpp workspace.cpp gemm.cpp layers.cpp conv1d.cpp attention.cpp blocks.cpp heads.cpp keypoints.cpp text.cpp covar.cpp flow.cpp refine.cpp plan.cpp)
target_link_libraries(covar_model PUBLIC covar_core Eigen3::Eigen)

# libxsmm (Debian's libxsmm-dev: static, PIC) for the float GEMM tiles (model/gemm.cpp,
# docs/performance.md "GEMM kernels"). Only with AVX2 or AVX-512 code (-march=native): the
# portable x86-64 build keeps Eigen's kernels.
option(COVAR_LIBXSMM "float GEMM tiles through libxsmm when it is installed and the build targets AVX2 or better" ON)
find_path(LIBXSMM_INCLUDE_DIR libxsmm.h)
find_library(LIBXSMM_LIBRARY NAMES libxsmm.a xsmm)
find_library(LIBXSMM_NOBLAS_LIBRARY NAMES libxsmmnoblas.a xsmmnoblas)
if(COVAR_LIBXSMM AND COVAR_NATIVE AND LIBXSMM_INCLUDE_DIR AND LIBXSMM_LIBRARY AND LIBXSMM_NOBLAS_LIBRARY)
  file(STRINGS ${LIBXSMM_INCLUDE_DIR}/libxsmm_version.h xsmm_version REGEX "define LIBXSMM_CONFIG_VERSION \"")
  string(REGEX REPLACE ".*\"(.*)\".*" "\\1" xsmm_version "${xsmm_version}")
  message(STATUS "GEMM kernels: libxsmm ${xsmm_version} (${LIBXSMM_LIBRARY})")
  # In the build fingerprint (apps/build_info.cpp): another kernel library computes other bits.
  set(COVAR_GEMM_KERNELS "libxsmm ${xsmm_version}" CACHE INTERNAL "")
  target_compile_definitions(covar_model PRIVATE COVAR_HAVE_LIBXSMM=1)
  target_include_directories(covar_model SYSTEM PRIVATE ${LIBXSMM_INCLUDE_DIR})
  # noblas: libxsmm's BLAS fallback symbols as stubs, so no BLAS library (and its threads) is linked.
  target_link_libraries(covar_model PRIVATE ${LIBXSMM_LIBRARY} ${LIBXSMM_NOBLAS_LIBRARY} Threads::Threads ${CMAKE_DL_LIBS} rt m)
else()
  message(STATUS "GEMM kernels: Eigen (libxsmm-dev not found, COVAR_LIBXSMM=OFF or a portable build)")
  set(COVAR_GEMM_KERNELS "Eigen" CACHE INTERNAL "")
endif()
