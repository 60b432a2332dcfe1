covar_test(test_data test_sim.cpp)
target_link_libraries(test_data PRIVATE covar_data)
