add_executable(bench_core bench_core.cpp)
target_include_directories(bench_core PRIVATE ${PROJECT_SOURCE_DIR})
target_link_libraries(bench_core PRIVATE covar_model benchmark::benchmark)
