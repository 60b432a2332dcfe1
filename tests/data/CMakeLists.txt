find_package(HDF5 REQUIRED COMPONENTS C)
covar_test(test_data test_sim.cpp test_io.cpp test_spline.cpp test_bad_input.cpp
           test_hostile_input.cpp)
target_link_libraries(test_data PRIVATE covar_data ${HDF5_C_LIBRARIES} ${HDF5_LIBRARIES})
target_include_directories(test_data PRIVATE ${HDF5_C_INCLUDE_DIRS} ${HDF5_INCLUDE_DIRS})
# The bad-input table also checks the binary's exit code when the binary has been built.
if(TARGET covar)
  target_compile_definitions(test_data PRIVATE COVAR_BINARY="$<TARGET_FILE:covar>" COVAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
endif()
