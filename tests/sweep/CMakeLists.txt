covar_test(test_search test_search.cpp)
target_link_libraries(test_search PRIVATE covar_sweep)

covar_test(test_sweep test_sweep.cpp)
target_link_libraries(test_sweep PRIVATE nlohmann_json::nlohmann_json)
target_compile_definitions(test_sweep PRIVATE COVAR_BINARY="$<TARGET_FILE:covar>"
                                              COVAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
add_dependencies(test_sweep covar)
