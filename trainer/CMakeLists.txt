add_library(covar_trainer run_config.cpp run_dir.cpp trainer.cpp shards.cpp local_workers.cpp evaluate.cpp bundle.cpp)
target_link_libraries(covar_trainer PUBLIC covar_worker covar_checkpoints covar_optim covar_data covar_comm covar_report)
