# The run and sweep pages (issue 10, docs/report.md). Depends on core only, so the trainer can
# call write_run_report() at every evaluation without a cycle.
add_library(covar_report run_data.cpp svg.cpp report.cpp variants.cpp compare.cpp)
target_include_directories(covar_report PUBLIC $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}>)
target_link_libraries(covar_report PUBLIC covar_core PRIVATE nlohmann_json::nlohmann_json)
