covar_test(test_optim test_optim.cpp)
target_link_libraries(test_optim PRIVATE covar_optim)
