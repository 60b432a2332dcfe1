find_package(PkgConfig REQUIRED)
pkg_check_modules(NLOPT REQUIRED IMPORTED_TARGET nlopt)
add_library(covar_sweep search.cpp sweep_config.cpp sweep.cpp)
target_link_libraries(covar_sweep PUBLIC covar_trainer covar_core nlohmann_json::nlohmann_json
                      PkgConfig::NLOPT PkgConfig::XXHASH)
