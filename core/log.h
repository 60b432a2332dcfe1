// Logging through spdlog: one logger per process, to stderr and optionally a file
// (runs/NAME/logs/<process>.log). Levels: debug, info, warn, error.
#pragma once

#include <spdlog/spdlog.h>

#include <string>

namespace covar {

// Sets up the process logger; file may be empty (stderr only).
void init_logging(const std::string& process_name, const std::string& file, bool verbose = false);

}  // namespace covar
