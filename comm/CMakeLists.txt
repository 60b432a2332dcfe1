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
add_library(covar_comm crypto.cpp dds.cpp session.cpp setup.cpp netplan.cpp coordinator.cpp worker.cpp inject.cpp ${loopback_cpp})
target_link_libraries(covar_comm
  PUBLIC covar_core
  PRIVATE $<BUILD_INTERFACE:covar_protocol> CycloneDDS::ddsc PkgConfig::XXHASH PkgConfig::SODIUM PkgConfig::LIBCRYPTO PkgConfig::EXPAT)
