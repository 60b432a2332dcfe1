add_executable(bench_core bench_core.cpp)
target_include_directories(bench_core PRIVATE ${PROJECT_SOURCE_DIR})
target_link_libraries(bench_core PRIVATE covar_model benchmark::benchmark)

add_executable(bench_model bench_model.cpp)
target_include_directories(bench_model PRIVATE ${PROJECT_SOURCE_DIR})
target_compile_definitions(bench_model PRIVATE COVAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_link_libraries(bench_model PRIVATE covar_trainer benchmark::benchmark)
