add_library(covar_optim glob.cpp schedule.cpp adamw.cpp ema.cpp)
target_link_libraries(covar_optim PUBLIC covar_model covar_core)
