add_library(covar_worker job.cpp worker.cpp)
target_link_libraries(covar_worker PUBLIC covar_model covar_data covar_comm)
