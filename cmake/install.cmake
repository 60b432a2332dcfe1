# Install rules and the exported CMake package (README "Installing"): `find_package(covar)` in
# another project gives covar::core, covar::model, ... (the libraries, static, with their include
# directory and dependencies), covar::covar (the binary) and covar::flags (what code that shares
# Eigen types with the libraries must be compiled with). Tested by tests/consumer/.
include(CMakePackageConfigHelpers)

set(covar_libraries core model data optim checkpoints comm worker report trainer sweep)
set(covar_export_targets covar_flags)
set_target_properties(covar_flags PROPERTIES EXPORT_NAME flags)
foreach(lib ${covar_libraries})
  if(TARGET covar_${lib})
    set_target_properties(covar_${lib} PROPERTIES EXPORT_NAME ${lib})
    list(APPEND covar_export_targets covar_${lib})
    # Headers keep their folder: #include "model/covar.h" from <prefix>/include/covar.
    install(DIRECTORY ${PROJECT_SOURCE_DIR}/${lib}/ DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/covar/${lib}
            FILES_MATCHING PATTERN "*.h")
  endif()
endforeach()
if(TARGET covar)
  list(APPEND covar_export_targets covar)
  # What `covar bench` runs (apps/CMakeLists.txt); next to covar, not exported.
  install(TARGETS covar-bench RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
endif()
install(TARGETS ${covar_export_targets} EXPORT covarTargets
        ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR}
        LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR}
        RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
if(TARGET covar_comm)
  # comm/dds.h includes the header idlc generates from comm/protocol.idl.
  install(FILES ${PROJECT_BINARY_DIR}/comm/comm/protocol.h DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/covar/comm)
endif()
# The shipped configs (covar bench's default, the demo, the tiny run, model sizes, DDS XML).
install(DIRECTORY ${PROJECT_SOURCE_DIR}/configs/ DESTINATION ${CMAKE_INSTALL_DATADIR}/covar/configs)

set(covar_cmake_dir ${CMAKE_INSTALL_LIBDIR}/cmake/covar)
install(EXPORT covarTargets NAMESPACE covar:: DESTINATION ${covar_cmake_dir})
configure_package_config_file(${CMAKE_CURRENT_LIST_DIR}/covarConfig.cmake.in
                              ${PROJECT_BINARY_DIR}/covarConfig.cmake
                              INSTALL_DESTINATION ${covar_cmake_dir} PATH_VARS CMAKE_INSTALL_DATADIR)
write_basic_package_version_file(${PROJECT_BINARY_DIR}/covarConfigVersion.cmake
                                 COMPATIBILITY SameMinorVersion)
install(FILES ${PROJECT_BINARY_DIR}/covarConfig.cmake ${PROJECT_BINARY_DIR}/covarConfigVersion.cmake
        DESTINATION ${covar_cmake_dir})
