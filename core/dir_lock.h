// One owner per directory: an advisory flock(2) on DIR/lock, held for the owner's life. The
// file names the holder (PID and host) for the message a second process gets; the kernel
// releases the lock when the holder exits however it exits, so a stale lock of a dead process
// is simply taken over. Readers (eval, report, ckpt inspect) do not take it.
//
//   DirLock lock = DirLock::acquire(run_dir, "run directory");  // fails with one line if held
#pragma once

#include <filesystem>
#include <string>

namespace covar {

class DirLock {
 public:
  DirLock() = default;
  DirLock(DirLock&& o) noexcept : fd_(o.fd_), path_(std::move(o.path_)) { o.fd_ = -1; }
  DirLock& operator=(DirLock&& o) noexcept;
  DirLock(const DirLock&) = delete;
  DirLock& operator=(const DirLock&) = delete;
  ~DirLock();

  // Creates dir if needed and takes DIR/lock without waiting; `what` names the directory in
  // the error ("run directory", "sweep directory") when another live process holds it.
  static DirLock acquire(const std::filesystem::path& dir, const std::string& what);
  bool held() const { return fd_ >= 0; }
  const std::filesystem::path& path() const { return path_; }

 private:
  int fd_ = -1;
  std::filesystem::path path_;
};

}  // namespace covar
