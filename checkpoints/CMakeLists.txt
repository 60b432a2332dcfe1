add_library(covar_checkpoints safetensors.cpp weights_hash.cpp checkpoint.cpp init_from.cpp)
target_link_libraries(covar_checkpoints PUBLIC covar_optim covar_model covar_core
                      nlohmann_json::nlohmann_json PRIVATE PkgConfig::XXHASH)
