# covar_data: the embedded simulator, dataset readers/writers, clip sampling (DESIGN §3).
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs videoio)
find_package(HDF5 REQUIRED COMPONENTS C)
find_path(CHOLMOD_INCLUDE_DIR cholmod.h PATH_SUFFIXES suitesparse REQUIRED)
find_library(CHOLMOD_LIBRARY cholmod REQUIRED)

add_library(covar_data
  sim.cpp
  libero.cpp
  dataset.cpp
  generate.cpp
  numpy_io.cpp
  calvin.cpp
  clip.cpp
  preview.cpp
  video.cpp
  spline.cpp
  rollout.cpp
  embeddings.cpp
)
target_include_directories(covar_data PUBLIC $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}>)
target_include_directories(covar_data PRIVATE ${HDF5_C_INCLUDE_DIRS} ${HDF5_INCLUDE_DIRS}
                           ${CHOLMOD_INCLUDE_DIR})
target_include_directories(covar_data SYSTEM PUBLIC ${OpenCV_INCLUDE_DIRS})
target_compile_definitions(covar_data PRIVATE ${HDF5_C_DEFINITIONS} ${HDF5_DEFINITIONS})
target_link_libraries(covar_data
  PUBLIC covar_core Eigen3::Eigen nlohmann_json::nlohmann_json ${OpenCV_LIBS}
  PRIVATE ${HDF5_C_LIBRARIES} ${HDF5_LIBRARIES} PkgConfig::LIBZIP ${CHOLMOD_LIBRARY} PkgConfig::XXHASH)
