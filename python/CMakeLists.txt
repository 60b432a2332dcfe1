# The `covar` Python module: build/python/covar.cpython-*.so, imported with
# PYTHONPATH=build/python (docs/python.md).
pybind11_add_module(covar_python MODULE NO_EXTRAS covar_module.cpp)
set_target_properties(covar_python PROPERTIES OUTPUT_NAME covar)
target_include_directories(covar_python PRIVATE ${PROJECT_SOURCE_DIR})
target_link_libraries(covar_python PRIVATE covar_trainer covar_flags)
