#include "core/dir_lock.h"

#include <fcntl.h>
#include <sys/file.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <string>

#include "core/error.h"

namespace covar {
namespace fs = std::filesystem;

DirLock& DirLock::operator=(DirLock&& o) noexcept {
  if (this != &o) {
    if (fd_ >= 0) ::close(fd_);
    fd_ = o.fd_, path_ = std::move(o.path_);
    o.fd_ = -1;
  }
  return *this;
}

DirLock::~DirLock() {
  if (fd_ >= 0) ::close(fd_);  // releases the flock
}

DirLock DirLock::acquire(const fs::path& dir, const std::string& what) {
  std::error_code ec;
  fs::create_directories(dir, ec);
  if (ec) fail("{}: cannot create {} ({})", dir.string(), what, ec.message());
  DirLock l;
  l.path_ = dir / "lock";
  // Close-on-exec: a child started with exec must not keep the lock alive after its parent.
  l.fd_ = ::open(l.path_.c_str(), O_RDWR | O_CREAT | O_CLOEXEC, 0644);
  if (l.fd_ < 0) fail("{}: cannot open the lock file ({})", l.path_.string(), std::strerror(errno));
  if (::flock(l.fd_, LOCK_EX | LOCK_NB) != 0) {
    const int err = errno;
    if (err != EWOULDBLOCK) fail("{}: cannot lock ({})", l.path_.string(), std::strerror(err));
    char buf[256] = {};
    const ssize_t n = ::pread(l.fd_, buf, sizeof buf - 1, 0);
    std::string holder = n > 0 ? std::string(buf, size_t(n)) : std::string();
    while (!holder.empty() && (holder.back() == '\n' || holder.back() == ' ')) holder.pop_back();
    fail(
        "{} {} is in use by another covar process ({}): wait for it to finish or stop it, "
        "or choose another directory",
        what, dir.string(), holder.empty() ? "holder unknown" : holder);
  }
  char host[256] = {};
  ::gethostname(host, sizeof host - 1);
  const std::string text = "pid " + std::to_string(::getpid()) + " on host " + host + "\n";
  // The holder's line, for the message above; the lock itself is the flock, not the content.
  if (::ftruncate(l.fd_, 0) != 0 || ::pwrite(l.fd_, text.data(), text.size(), 0) != ssize_t(text.size()))
    fail("{}: cannot write the lock file ({})", l.path_.string(), std::strerror(errno));
  return l;
}

}  // namespace covar
