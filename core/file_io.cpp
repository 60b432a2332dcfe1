#include "core/file_io.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>
#include <xxhash.h>

#include <atomic>
#include <cerrno>
#include <cstdio>
#include <cstring>

#include "core/error.h"

namespace covar {
namespace fs = std::filesystem;

namespace {

std::string errno_text() {
  return std::strerror(errno);
}

class PosixSink : public FileSink {
 public:
  PosixSink(fs::path path, OpenMode mode) : path_(std::move(path)) {
    int flags = O_WRONLY | O_CREAT | O_CLOEXEC | O_NOFOLLOW;
    flags |= mode.kind == OpenMode::kAppend ? O_APPEND : mode.kind == OpenMode::kExclusive ? O_EXCL : O_TRUNC;
    fd_ = ::open(path_.c_str(), flags, mode.permissions);
    if (fd_ < 0) fail("{}: cannot create: {}", path_.string(), errno_text());
  }
  ~PosixSink() override {
    if (fd_ >= 0) ::close(fd_);
  }
  void write(const void* data, size_t n) override {
    const char* p = static_cast<const char*>(data);
    while (n > 0) {
      const ssize_t w = ::write(fd_, p, std::min<size_t>(n, size_t(1) << 30));
      if (w < 0 && errno == EINTR) continue;
      if (w <= 0) fail("{}: write failed: {}", path_.string(), w < 0 ? errno_text() : "no progress");
      p += w, n -= static_cast<size_t>(w);
    }
  }
  void sync() override {
    if (::fsync(fd_) != 0) fail("{}: fsync failed: {}", path_.string(), errno_text());
  }
  void close() override {
    const int fd = fd_;
    fd_ = -1;
    if (fd >= 0 && ::close(fd) != 0) fail("{}: close failed: {}", path_.string(), errno_text());
  }

 private:
  fs::path path_;
  int fd_ = -1;
};

}  // namespace

std::unique_ptr<FileSink> FileSystem::create(const fs::path& path, OpenMode mode) {
  return std::make_unique<PosixSink>(path, mode);
}

void FileSystem::make_dir(const fs::path& path) {
  if (::mkdir(path.c_str(), 0755) != 0) fail("{}: cannot create directory: {}", path.string(), errno_text());
}

void FileSystem::sync_dir(const fs::path& path) {
  const int fd = ::open(path.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (fd < 0) fail("{}: cannot open directory: {}", path.string(), errno_text());
  const int rc = ::fsync(fd);
  const int err = errno;
  ::close(fd);
  if (rc != 0) fail("{}: fsync of directory failed: {}", path.string(), std::strerror(err));
}

void FileSystem::rename(const fs::path& from, const fs::path& to) {
  if (std::rename(from.c_str(), to.c_str()) != 0)
    fail("cannot rename {} to {}: {}", from.string(), to.string(), errno_text());
}

void FileSystem::remove(const fs::path& path) noexcept {
  ::unlink(path.c_str());
}

FileSystem& default_file_system() {
  static FileSystem fs;
  return fs;
}

void write_file_atomic(const fs::path& path, std::string_view bytes, unsigned permissions, FileSystem& fsys) {
  static std::atomic<uint64_t> counter{0};
  const fs::path dir = path.has_parent_path() ? path.parent_path() : fs::path(".");
  const fs::path tmp = dir / fmt::format(".{}.tmp-{}-{}", path.filename().string(), ::getpid(), counter++);
  try {
    auto sink = fsys.create(tmp, {OpenMode::kExclusive, permissions});
    sink->write(bytes.data(), bytes.size());
    sink->sync();
    sink->close();
    fsys.rename(tmp, path);
  } catch (const Error& e) {
    fsys.remove(tmp);
    // The temporary's name in the message is replaced by the file the user knows.
    std::string what = e.what();
    if (const auto at = what.find(tmp.string()); at != std::string::npos)
      what.replace(at, tmp.string().size(), path.string());
    fail("{}", what);
  }
  fsys.sync_dir(dir);
}

AppendFile::AppendFile(const fs::path& path, FileSystem& fsys)
    : path_(path), sink_(fsys.create(path, {OpenMode::kAppend, 0644})) {}

void AppendFile::line(std::string_view text) {
  COVAR_ASSERT(sink_, "AppendFile used before it was opened");
  buf_.assign(text);
  buf_ += '\n';
  sink_->write(buf_.data(), buf_.size());
}

void AppendFile::sync() {
  COVAR_ASSERT(sink_, "AppendFile used before it was opened");
  sink_->sync();
}

HashingSink::HashingSink(std::unique_ptr<FileSink> inner) : inner_(std::move(inner)) {
  auto* s = XXH3_createState();
  COVAR_ASSERT(s);
  XXH3_64bits_reset(s);
  state_ = s;
}

HashingSink::~HashingSink() {
  XXH3_freeState(static_cast<XXH3_state_t*>(state_));
}

void HashingSink::write(const void* data, size_t n) {
  inner_->write(data, n);
  XXH3_64bits_update(static_cast<XXH3_state_t*>(state_), data, n);
  size_ += n;
}

uint64_t HashingSink::hash() const {
  return XXH3_64bits_digest(static_cast<XXH3_state_t*>(state_));
}

std::vector<uint8_t> read_file_bytes(const fs::path& path) {
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) fail("{}: cannot open: {}", path.string(), errno_text());
  struct stat sb {};
  const size_t expect = ::fstat(fd, &sb) == 0 && sb.st_size > 0 ? static_cast<size_t>(sb.st_size) : 0;
  // Sized from fstat plus one spare byte, so a file that grew is still read to its end.
  std::vector<uint8_t> out(expect + 1);
  size_t have = 0;
  for (;;) {
    if (have == out.size()) out.resize(out.size() * 2);
    const ssize_t r = ::read(fd, out.data() + have, out.size() - have);
    if (r < 0 && errno == EINTR) continue;
    if (r < 0) {
      const int err = errno;
      ::close(fd);
      fail("{}: read failed: {}", path.string(), std::strerror(err));
    }
    if (r == 0) break;
    have += static_cast<size_t>(r);
  }
  ::close(fd);
  out.resize(have);
  return out;
}

FileDigest digest_file(const fs::path& path) {
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) fail("{}: cannot open: {}", path.string(), errno_text());
  XXH3_state_t* s = XXH3_createState();
  XXH3_64bits_reset(s);
  std::vector<char> buf(1 << 20);
  FileDigest d;
  for (;;) {
    const ssize_t r = ::read(fd, buf.data(), buf.size());
    if (r < 0 && errno == EINTR) continue;
    if (r < 0) {
      const int err = errno;
      ::close(fd);
      XXH3_freeState(s);
      fail("{}: read failed: {}", path.string(), std::strerror(err));
    }
    if (r == 0) break;
    XXH3_64bits_update(s, buf.data(), static_cast<size_t>(r));
    d.size += static_cast<uint64_t>(r);
  }
  ::close(fd);
  d.xxh3 = XXH3_64bits_digest(s);
  XXH3_freeState(s);
  return d;
}

uint64_t xxh3_64(const void* data, size_t n) {
  return XXH3_64bits(data, n);
}

std::string hex64(uint64_t v) {
  return fmt::format("{:016x}", v);
}

}  // namespace covar
