# covar report (issue 10): the page of a tiny run in headless Chromium, a resumed run's curves,
# bad input, the sweep page; plus unit tests of the pieces.
covar_test(test_report test_report.cpp)
target_link_libraries(test_report PRIVATE covar_report nlohmann_json::nlohmann_json)
target_compile_definitions(test_report PRIVATE COVAR_BINARY="$<TARGET_FILE:covar>"
                                               COVAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
                                               COVAR_CHROMIUM="/usr/bin/chromium")
add_dependencies(test_report covar)

# covar bench (issue 9): figures consistent with each other and the plan, the --workers split.
# The test that compares measured speeds (covar's GEMM below the FMA peak) runs alone: with
# another test on the other core (on a host whose vCPUs are hyperthread siblings) the FMA loop
# shares its units and read 18% under the GEMM in one CI run.
add_executable(test_bench test_bench.cpp)
target_link_libraries(test_bench PRIVATE covar_testing GTest::gtest_main)
set(speed_test "Bench.TinyFiguresAreConsistentWithEachOtherAndWithThePlan")
gtest_discover_tests(test_bench TEST_FILTER "-${speed_test}" DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)
gtest_discover_tests(test_bench TEST_FILTER "${speed_test}" DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300 RUN_SERIAL TRUE)
target_link_libraries(test_bench PRIVATE covar_trainer covar_model nlohmann_json::nlohmann_json)
target_compile_definitions(test_bench PRIVATE COVAR_BINARY="$<TARGET_FILE:covar>"
                                              COVAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
add_dependencies(test_bench covar)

# covar export (issue 19): a bundle of a tiny run samples and evaluates as the run, bitwise,
# without the dataset; bad bundles and starts; a failed export leaves nothing.
covar_test(test_export test_export.cpp)
target_link_libraries(test_export PRIVATE covar_trainer nlohmann_json::nlohmann_json)
target_compile_definitions(test_export PRIVATE COVAR_BINARY="$<TARGET_FILE:covar>"
                                               COVAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
add_dependencies(test_export covar)

# covar completion bash (issue 19): `covar tr<TAB>` is train, flags per subcommand, *.toml for
# config arguments; the generated file the install rules ship is the binary's output.
add_test(NAME Completion.Bash COMMAND /bin/bash ${CMAKE_CURRENT_SOURCE_DIR}/test_completion.sh
         $<TARGET_FILE:covar> ${PROJECT_BINARY_DIR}/apps/covar.bash)
set_tests_properties(Completion.Bash PROPERTIES TIMEOUT 60)
