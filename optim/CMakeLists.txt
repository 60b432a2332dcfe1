add_library(covar_optim glob.cpp schedule.cpp adamw.cpp ema.cpp)
target_link_libraries(covar_optim PUBLIC covar_model covar_core)
# std::sqrt may set errno, and that side effect keeps GCC from vectorizing AdamW's elementwise
# update (a call and a branch per element). covar never reads errno after a math function; the
# results are IEEE's either way (sqrt is correctly rounded), so this changes speed, not bits.
target_compile_options(covar_optim PRIVATE $<$<CXX_COMPILER_ID:GNU,Clang>:-fno-math-errno>)
