covar_test(test_core test_core.cpp)
