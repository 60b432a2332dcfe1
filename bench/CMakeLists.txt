add_executable(bench_core bench_core.cpp)
target_include_directories(bench_core PRIVATE ${PROJECT_SOURCE_DIR})
target_link_libraries(bench_core PRIVATE covar_model covar_optim benchmark::benchmark)

add_executable(bench_model bench_model.cpp)
target_include_directories(bench_model PRIVATE ${PROJECT_SOURCE_DIR})
target_compile_definitions(bench_model PRIVATE COVAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_link_libraries(bench_model PRIVATE covar_trainer benchmark::benchmark)

# The run traffic's AEAD (comm/crypto.h, internal to comm/: the generated protocol header is
# only on the include path, its code stays linked into covar_comm alone).
find_package(CycloneDDS REQUIRED)
add_executable(bench_crypto bench_crypto.cpp)
target_include_directories(bench_crypto PRIVATE ${PROJECT_SOURCE_DIR}
                           $<TARGET_PROPERTY:covar_protocol,INTERFACE_INCLUDE_DIRECTORIES>)
target_link_libraries(bench_crypto PRIVATE covar_comm CycloneDDS::ddsc PkgConfig::SODIUM benchmark::benchmark)

# Checkpoint save/load MB/s against the disk (docs/checkpoints.md).
add_executable(ckpt_bench ckpt_bench.cpp)
target_include_directories(ckpt_bench PRIVATE ${PROJECT_SOURCE_DIR})
target_link_libraries(ckpt_bench PRIVATE covar_checkpoints)

# Transfer benchmark: comm_bench [MB] [reps] [chunk_bytes] (docs/protocol.md). Its peer is the
# comm tests' child program, so it is built with the tests.
if(TARGET comm_peer)
  add_executable(comm_bench comm_bench.cpp)
  target_include_directories(comm_bench PRIVATE ${PROJECT_SOURCE_DIR} ${PROJECT_SOURCE_DIR}/tests/comm)
  target_link_libraries(comm_bench PRIVATE covar_comm GTest::gtest)
  target_compile_definitions(comm_bench PRIVATE COMM_PEER_EXE="$<TARGET_FILE:comm_peer>")
  add_dependencies(comm_bench comm_peer)
else()
  message(STATUS "covar: comm_bench needs the tests' comm_peer: not built (COVAR_BUILD_TESTS is off)")
endif()
