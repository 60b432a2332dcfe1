# Writes OUT: a C++ file defining covar::comm::kLoopbackXml with the text of IN.
file(READ "${IN}" xml)
file(WRITE "${OUT}.tmp" "// Generated from configs/dds/loopback.xml by comm/embed_xml.cmake. Do not edit.\nnamespace covar::comm {\nextern const char* const kLoopbackXml;\nconst char* const kLoopbackXml = R\"covarxml(${xml})covarxml\";\n}\n")
file(COPY_FILE "${OUT}.tmp" "${OUT}" ONLY_IF_DIFFERENT)
