// Starting a child process (`covar worker`, a sweep trial, a bench run) with its stdout and
// stderr in a log file and stdin from /dev/null. The caller owns the PID: it waits for it.
#pragma once

#include <sys/types.h>

#include <filesystem>
#include <string>
#include <vector>

namespace covar {

// argv[0] is the executable's path. append: add to the log (else truncate it). Returns the PID,
// or -1 with `error` set (errno text) when the process cannot be started.
pid_t spawn_logged(const std::vector<std::string>& argv, const std::filesystem::path& log, bool append,
                   std::string* error);

}  // namespace covar
