# libFuzzer targets (docs/fuzzing.md): one per reader of untrusted bytes. Each links libFuzzer's
# main; scripts/fuzz.sh runs them on fuzz/corpus/<target>/, ctest runs each for a few seconds.
find_package(HDF5 REQUIRED COMPONENTS C)

set(covar_fuzz_seconds 10 CACHE STRING "Seconds each fuzz target runs under ctest")

function(covar_fuzz_target name)
  add_executable(fuzz_${name} ${name}.cpp ${ARGN})
  target_link_libraries(fuzz_${name} PRIVATE covar_core)
  target_link_options(fuzz_${name} PRIVATE -fsanitize=fuzzer)
  # New inputs go to a scratch directory in the build tree (the first corpus directory), so the
  # repository's seeds stay as they are.
  set(work ${CMAKE_CURRENT_BINARY_DIR}/work/${name})
  add_test(NAME Fuzz.${name}
           COMMAND ${CMAKE_COMMAND} -E env ASAN_OPTIONS=detect_leaks=1
                   LSAN_OPTIONS=suppressions=${CMAKE_CURRENT_SOURCE_DIR}/lsan.supp
                   $<TARGET_FILE:fuzz_${name}> -max_total_time=${covar_fuzz_seconds}
                   -rss_limit_mb=2048 -timeout=25 ${work} ${CMAKE_CURRENT_SOURCE_DIR}/corpus/${name})
  set_tests_properties(Fuzz.${name} PROPERTIES TIMEOUT 300)
  file(MAKE_DIRECTORY ${work})
endfunction()

covar_fuzz_target(safetensors ${PROJECT_SOURCE_DIR}/checkpoints/safetensors.cpp)
target_link_libraries(fuzz_safetensors PRIVATE nlohmann_json::nlohmann_json)
covar_fuzz_target(config)
foreach(t npy npz pickle embeddings)
  covar_fuzz_target(${t})
  target_link_libraries(fuzz_${t} PRIVATE covar_data)
endforeach()
foreach(t libero libero_layout)
  covar_fuzz_target(${t})
  target_link_libraries(fuzz_${t} PRIVATE covar_data ${HDF5_C_LIBRARIES} ${HDF5_LIBRARIES})
  target_include_directories(fuzz_${t} PRIVATE ${HDF5_C_INCLUDE_DIRS} ${HDF5_INCLUDE_DIRS})
endforeach()
# The coordinator's and the worker's message handlers (comm/links.h).
find_package(CycloneDDS REQUIRED)
covar_fuzz_target(messages)
target_link_libraries(fuzz_messages PRIVATE covar_comm covar_protocol CycloneDDS::ddsc)

# Writes the seed corpora (fuzz/make_corpus.cpp); not a fuzz target.
# The writers of the formats read are test-only code (tests/testing/fixture_writers.h).
add_executable(fuzz_make_corpus make_corpus.cpp ${PROJECT_SOURCE_DIR}/checkpoints/safetensors.cpp
               ${PROJECT_SOURCE_DIR}/tests/testing/fixture_writers.cpp)
target_include_directories(fuzz_make_corpus PRIVATE ${PROJECT_SOURCE_DIR}/tests)
find_package(ZLIB REQUIRED)
target_link_libraries(fuzz_make_corpus PRIVATE covar_data nlohmann_json::nlohmann_json ZLIB::ZLIB
                      ${HDF5_C_LIBRARIES} ${HDF5_LIBRARIES})
target_compile_definitions(fuzz_make_corpus PRIVATE COVAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_include_directories(fuzz_make_corpus PRIVATE ${HDF5_C_INCLUDE_DIRS} ${HDF5_INCLUDE_DIRS})
