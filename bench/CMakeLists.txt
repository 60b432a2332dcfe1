add_executable(bench_core bench_core.cpp)
target_include_directories(bench_core PRIVATE ${PROJECT_SOURCE_DIR})
target_link_libraries(bench_core PRIVATE covar_model benchmark::benchmark)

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
