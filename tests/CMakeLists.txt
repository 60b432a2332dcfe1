# One test binary per area; gtest_discover_tests registers every TEST with ctest.
find_package(ZLIB REQUIRED)
add_library(covar_testing STATIC testing/gradcheck.cpp testing/fixture_writers.cpp)
target_include_directories(covar_testing PUBLIC ${PROJECT_SOURCE_DIR} ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(covar_testing PUBLIC covar_model covar_data GTest::gtest PRIVATE ZLIB::ZLIB)

function(covar_test name)
  add_executable(${name} ${ARGN})
  target_link_libraries(${name} PRIVATE covar_testing GTest::gtest_main)
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)
endfunction()

foreach(area core model data optim checkpoints comm worker trainer sweep apps python)
  if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/${area}/CMakeLists.txt)
    add_subdirectory(${area})
  endif()
endforeach()

# The install rules and find_package(covar) (issue 19): install into a temporary prefix, then
# configure, build and run the project in install/consumer/ against it. And a training-only
# machine (no test packages) configures, with AUTO parts off and saying so.
add_test(NAME Install.ConsumerProject
         COMMAND /bin/bash ${CMAKE_CURRENT_SOURCE_DIR}/install/test_install.sh ${PROJECT_BINARY_DIR}
                 ${PROJECT_SOURCE_DIR})
set_tests_properties(Install.ConsumerProject PROPERTIES TIMEOUT 300)
add_test(NAME Install.TrainingOnlyConfigure
         COMMAND /bin/bash ${CMAKE_CURRENT_SOURCE_DIR}/install/test_training_only.sh ${PROJECT_SOURCE_DIR})
set_tests_properties(Install.TrainingOnlyConfigure PROPERTIES TIMEOUT 300)
