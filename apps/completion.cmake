# cmake -DCOVAR=<covar binary> -DOUT=<file> -P completion.cmake: writes `covar completion bash`.
execute_process(COMMAND ${COVAR} completion bash OUTPUT_FILE ${OUT}.tmp RESULT_VARIABLE rc)
if(NOT rc EQUAL 0)
  file(REMOVE ${OUT}.tmp)
  message(FATAL_ERROR "${COVAR} completion bash failed: ${rc}")
endif()
file(RENAME ${OUT}.tmp ${OUT})
