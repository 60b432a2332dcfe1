covar_test(test_pipeline test_pipeline.cpp)
target_link_libraries(test_pipeline PRIVATE nlohmann_json::nlohmann_json covar_data covar_checkpoints)
target_compile_definitions(test_pipeline PRIVATE COVAR_BINARY="$<TARGET_FILE:covar>"
                                                 COVAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
                                                 COMM_PEER_EXE="$<TARGET_FILE:comm_peer>")
add_dependencies(test_pipeline covar comm_peer)
covar_test(test_run_config test_run_config.cpp)
target_link_libraries(test_run_config PRIVATE covar_trainer)
target_compile_definitions(test_run_config PRIVATE COVAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
covar_test(test_eval test_eval.cpp)
target_link_libraries(test_eval PRIVATE nlohmann_json::nlohmann_json)
target_compile_definitions(test_eval PRIVATE COVAR_BINARY="$<TARGET_FILE:covar>"
                                             COVAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
add_dependencies(test_eval covar)
covar_test(test_faults test_faults.cpp)
target_link_libraries(test_faults PRIVATE nlohmann_json::nlohmann_json)
target_compile_definitions(test_faults PRIVATE COVAR_BINARY="$<TARGET_FILE:covar>"
                                               COVAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
add_dependencies(test_faults covar)
# The fault matrix's short form (scripts/faults.sh --short: one run per row on configs/tiny.toml);
# fails when any row's outcome is not the expected one.
add_test(NAME Faults.MatrixShortForm COMMAND bash ${PROJECT_SOURCE_DIR}/scripts/faults.sh --short)
set_tests_properties(Faults.MatrixShortForm PROPERTIES ENVIRONMENT "COVAR=$<TARGET_FILE:covar>" TIMEOUT 300)
# Across network namespaces (root; skipped otherwise): tests/trainer/test_multihost.cpp, with
# link_hub (netem in user space) for the shaped links where the kernel has no netem.
add_executable(link_hub link_hub.cpp)
target_link_libraries(link_hub PRIVATE covar_flags)
covar_test(test_multihost test_multihost.cpp)
target_link_libraries(test_multihost PRIVATE nlohmann_json::nlohmann_json)
target_compile_definitions(test_multihost PRIVATE COVAR_BINARY="$<TARGET_FILE:covar>"
                                                  COVAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
                                                  COMM_PEER_EXE="$<TARGET_FILE:comm_peer>"
                                                  LINK_HUB_EXE="$<TARGET_FILE:link_hub>")
add_dependencies(test_multihost covar comm_peer link_hub)
