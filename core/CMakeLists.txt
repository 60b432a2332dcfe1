add_library(covar_core error.cpp rng.cpp parallel.cpp config.cpp config_file.cpp dir_lock.cpp file_io.cpp log.cpp spawn.cpp)
target_include_directories(covar_core PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(covar_core PUBLIC covar_flags fmt::fmt spdlog::spdlog PkgConfig::TOMLPP Threads::Threads
                      PRIVATE PkgConfig::XXHASH)
