add_library(covar_core error.cpp fingerprint.cpp rng.cpp parallel.cpp config.cpp config_file.cpp dir_lock.cpp file_io.cpp log.cpp spawn.cpp deadline.cpp)
# Headers are included as "core/error.h", "model/covar.h", ...: from the source tree when building,
# from <prefix>/include/covar when installed (cmake/install.cmake).
target_include_directories(covar_core PUBLIC $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}>
                           $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}/covar>)
target_link_libraries(covar_core PUBLIC covar_flags fmt::fmt spdlog::spdlog PkgConfig::TOMLPP Threads::Threads
                      PRIVATE PkgConfig::XXHASH)
