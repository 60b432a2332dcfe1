#include "core/log.h"

#include <fcntl.h>
#include <spdlog/sinks/basic_file_sink.h>
#include <spdlog/sinks/stdout_sinks.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

#include "core/error.h"

namespace covar {

namespace {
// A run's logs name its DDS domain, partition, hosts and pids: readable by the run's user only.
// Created 0600 (never through a symbolic link), and an existing log is narrowed to 0600 too,
// before spdlog opens it for appending.
void create_private(const std::string& file) {
  const int fd = ::open(file.c_str(), O_WRONLY | O_CREAT | O_APPEND | O_NOFOLLOW | O_CLOEXEC, 0600);
  if (fd < 0) fail("{}: cannot create the log: {}", file, std::strerror(errno));
  const int rc = ::fchmod(fd, 0600);
  const int err = errno;
  ::close(fd);
  if (rc != 0) fail("{}: cannot make the log private (chmod 0600): {}", file, std::strerror(err));
}
}  // namespace

void init_logging(const std::string& process_name, const std::string& file, bool verbose) {
  std::vector<spdlog::sink_ptr> sinks;
  auto err = std::make_shared<spdlog::sinks::stderr_sink_mt>();
  err->set_level(verbose ? spdlog::level::debug : spdlog::level::warn);
  sinks.push_back(err);
  if (!file.empty()) {
    create_private(file);
    auto f = std::make_shared<spdlog::sinks::basic_file_sink_mt>(file, false);
    f->set_level(spdlog::level::debug);
    sinks.push_back(f);
  }
  auto logger = std::make_shared<spdlog::logger>(process_name, sinks.begin(), sinks.end());
  logger->set_level(spdlog::level::debug);
  logger->set_pattern("%Y-%m-%d %H:%M:%S.%e [%n] %l: %v");
  logger->flush_on(spdlog::level::info);
  spdlog::set_default_logger(logger);
}

}  // namespace covar
