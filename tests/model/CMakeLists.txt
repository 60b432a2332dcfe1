covar_test(test_layers test_layers.cpp)
