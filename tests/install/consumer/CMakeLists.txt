# A project that uses an installed covar (README "Installing"), built by tests/install/test_install.sh
# against a temporary prefix:
#   cmake -S tests/install/consumer -B build-consumer -DCMAKE_PREFIX_PATH=<prefix>
cmake_minimum_required(VERSION 3.25)
project(covar_consumer LANGUAGES C CXX)
set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)

find_package(covar 0.1 REQUIRED)

add_executable(consumer main.cpp)
# covar::trainer brings the other libraries and their dependencies with it.
target_link_libraries(consumer PRIVATE covar::trainer)
target_compile_definitions(consumer PRIVATE COVAR_EXE="$<TARGET_FILE:covar::covar>"
                                            COVAR_CONFIGS="${covar_CONFIGS_DIR}")
