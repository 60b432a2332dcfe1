# The outsider of the hostile-peer tests (tests/comm/hostile.h): test-only, so not in covar_comm. It
# uses comm/'s internals (links.h, session.h) and the generated protocol header.
find_package(CycloneDDS REQUIRED)
add_library(covar_comm_hostile STATIC hostile.cpp)
target_include_directories(covar_comm_hostile PUBLIC ${PROJECT_SOURCE_DIR}/tests
                           PRIVATE $<TARGET_PROPERTY:covar_protocol,INTERFACE_INCLUDE_DIRECTORIES>)
target_link_libraries(covar_comm_hostile PUBLIC covar_comm PRIVATE CycloneDDS::ddsc PkgConfig::SODIUM)

# The child process the comm tests start (a worker, or a small coordinator, of a run).
add_executable(comm_peer comm_peer.cpp)
target_link_libraries(comm_peer PRIVATE covar_comm covar_comm_hostile)

covar_test(test_comm test_comm.cpp test_loopback.cpp test_hostile.cpp test_netplan.cpp)
target_link_libraries(test_comm PRIVATE covar_comm covar_comm_hostile)
target_compile_definitions(test_comm PRIVATE COMM_PEER_EXE="$<TARGET_FILE:comm_peer>" COVAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
add_dependencies(test_comm comm_peer)


# The sealing internals (comm/crypto.h): the generated protocol header only on the include path.
covar_test(test_crypto test_crypto.cpp)
target_include_directories(test_crypto PRIVATE $<TARGET_PROPERTY:covar_protocol,INTERFACE_INCLUDE_DIRECTORIES>)
target_link_libraries(test_crypto PRIVATE covar_comm CycloneDDS::ddsc PkgConfig::SODIUM)
