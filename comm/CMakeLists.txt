find_package(CycloneDDS REQUIRED)

# The protocol: comm/protocol.idl -> <build>/comm/comm/protocol.{h,c} (#include "comm/protocol.h").
idlc_generate(TARGET covar_protocol FILES protocol.idl BASE_DIR ${PROJECT_SOURCE_DIR} DEFAULT_EXTENSIBILITY final)

# The default DDS config is compiled in, so it does not depend on the working directory.
set(loopback_xml ${PROJECT_SOURCE_DIR}/configs/dds/loopback.xml)
set(loopback_cpp ${CMAKE_CURRENT_BINARY_DIR}/loopback_xml.cpp)
add_custom_command(
  OUTPUT ${loopback_cpp}
  COMMAND ${CMAKE_COMMAND} -DIN=${loopback_xml} -DOUT=${loopback_cpp} -P ${CMAKE_CURRENT_SOURCE_DIR}/embed_xml.cmake
  DEPENDS ${loopback_xml} ${CMAKE_CURRENT_SOURCE_DIR}/embed_xml.cmake
  COMMENT "Embedding configs/dds/loopback.xml")

# The generated protocol code is compiled into covar_comm (BUILD_INTERFACE: the idlc target is not
# exported; its header is installed beside comm/'s, cmake/install.cmake).
add_library(covar_comm crypto.cpp dds.cpp session.cpp setup.cpp netplan.cpp shm.cpp coordinator.cpp worker.cpp inject.cpp ${loopback_cpp})
target_link_libraries(covar_comm
  PUBLIC covar_core
  PRIVATE $<BUILD_INTERFACE:covar_protocol> CycloneDDS::ddsc PkgConfig::XXHASH PkgConfig::SODIUM PkgConfig::EXPAT)
# AES-256-GCM of the run traffic (crypto.cpp): Intel's libipsec-mb (Debian's libipsec-mb-dev),
# x86-64 only; elsewhere libsodium 1.0.18 has no AES either and every message is sealed with
# XChaCha20-Poly1305.
if(CMAKE_SYSTEM_PROCESSOR MATCHES "x86_64|AMD64|amd64")
  find_path(IPSEC_MB_INCLUDE_DIR intel-ipsec-mb.h)
  find_library(IPSEC_MB_LIBRARY IPSec_MB)
  if(NOT IPSEC_MB_INCLUDE_DIR OR NOT IPSEC_MB_LIBRARY)
    message(FATAL_ERROR "covar needs libipsec-mb on x86-64 for AES-256-GCM (bash scripts/install-deps.sh)")
  endif()
  target_compile_definitions(covar_comm PRIVATE COVAR_HAVE_IPSEC_MB=1)
  target_include_directories(covar_comm SYSTEM PRIVATE ${IPSEC_MB_INCLUDE_DIR})
  target_link_libraries(covar_comm PRIVATE ${IPSEC_MB_LIBRARY})
else()
  target_compile_definitions(covar_comm PRIVATE COVAR_HAVE_IPSEC_MB=0)
endif()
