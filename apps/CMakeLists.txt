add_executable(covar main.cpp cmd_train.cpp cmd_sweep.cpp cmd_eval.cpp cmd_export.cpp cmd_data.cpp cmd_config.cpp
               cmd_ckpt.cpp cmd_plan.cpp cmd_bench.cpp cmd_report.cpp alloc_count.cpp)
target_include_directories(covar PRIVATE ${PROJECT_SOURCE_DIR})
# `covar bench` finds configs/bench.toml here when run outside the source tree.
target_compile_definitions(covar PRIVATE COVAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_link_libraries(covar PRIVATE covar_core CLI11::CLI11)
# Every library that has landed (DESIGN §1: apps sits on top of everything).
foreach(lib covar_model covar_data covar_optim covar_checkpoints covar_comm covar_worker covar_trainer covar_sweep covar_report)
  if(TARGET ${lib})
    target_link_libraries(covar PRIVATE ${lib})
  endif()
endforeach()
