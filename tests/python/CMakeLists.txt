# The Python module (issue 19), run by Debian's /usr/bin/python3 (it has numpy): a bundle's actions
# from Python equal `covar sample`'s bitwise; errors, threads and the GIL; the simulator loop.
if(TARGET covar_python)
  add_test(NAME Python.Policy COMMAND ${Python_EXECUTABLE} ${CMAKE_CURRENT_SOURCE_DIR}/test_policy.py)
  set_tests_properties(Python.Policy PROPERTIES TIMEOUT 300
    ENVIRONMENT "PYTHONPATH=$<TARGET_FILE_DIR:covar_python>;COVAR=$<TARGET_FILE:covar>;COVAR_SOURCE_DIR=${PROJECT_SOURCE_DIR}")
endif()
