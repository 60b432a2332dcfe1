covar_test(test_layers test_layers.cpp)
covar_test(test_determinism test_determinism.cpp)
covar_test(test_covar test_covar.cpp)
