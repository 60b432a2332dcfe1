// File writes behind an interface, so tests can make a write fail after N bytes (fault
// injection) and no writer touches the OS directly. Every file covar writes whole goes through
// write_file_atomic(); every file it appends to (metrics.jsonl, config-changes.jsonl, a sweep's
// trials.jsonl) through AppendFile. Both check every call and name the file in the error.
#pragma once

#include <cstdint>
#include <filesystem>
#include <memory>
#include <string>
#include <string_view>
#include <vector>

namespace covar {

// One file being written. Every method throws covar::Error (naming the file) on failure.
class FileSink {
 public:
  virtual ~FileSink() = default;
  virtual void write(const void* data, size_t n) = 0;
  virtual void sync() = 0;  // fsync
  virtual void close() = 0;
};

// How a file is opened for writing. Never through a symbolic link (O_NOFOLLOW).
struct OpenMode {
  enum Kind { kTruncate, kExclusive, kAppend } kind = kTruncate;  // kExclusive: O_EXCL, new only
  unsigned permissions = 0644;                                    // at creation, under the umask
};

class FileSystem {
 public:
  virtual ~FileSystem() = default;
  // Opens a file for writing (by default: creates or truncates it, mode 0644).
  virtual std::unique_ptr<FileSink> create(const std::filesystem::path& path, OpenMode mode = {});
  virtual void make_dir(const std::filesystem::path& path);
  virtual void sync_dir(const std::filesystem::path& path);
  // rename(2): atomic within one file system; `to` must not be a non-empty directory.
  virtual void rename(const std::filesystem::path& from, const std::filesystem::path& to);
  // unlink(2), errors ignored (clean-up after a failed write).
  virtual void remove(const std::filesystem::path& path) noexcept;
};

// The real (POSIX) file system.
FileSystem& default_file_system();

// The one way covar writes a whole file: a new temporary file in the same directory
// (".NAME.tmp-PID-N", created exclusively with `permissions`), write, fsync, close, rename over
// `path`, fsync of the directory. Every step is checked. On failure (a full disk, a read-only
// directory) the temporary file is removed, `path` keeps its previous contents, and the error
// names `path`.
void write_file_atomic(const std::filesystem::path& path, std::string_view bytes, unsigned permissions = 0644,
                       FileSystem& fs = default_file_system());

// Appends whole lines to a file (created if missing), one checked write(2) per line, so each
// line is in the file when line() returns; a line that does not fit fails naming the file (a
// reader drops a torn last line).
class AppendFile {
 public:
  AppendFile() = default;
  explicit AppendFile(const std::filesystem::path& path, FileSystem& fs = default_file_system());
  bool is_open() const { return sink_ != nullptr; }
  void line(std::string_view text);  // writes text and '\n'
  void sync();                       // fsync

 private:
  std::filesystem::path path_;
  std::unique_ptr<FileSink> sink_;
  std::string buf_;
};

// A sink that forwards to another and keeps the XXH3-64 and byte count of what went through.
class HashingSink : public FileSink {
 public:
  explicit HashingSink(std::unique_ptr<FileSink> inner);
  ~HashingSink() override;
  void write(const void* data, size_t n) override;
  void sync() override { inner_->sync(); }
  void close() override { inner_->close(); }
  uint64_t hash() const;
  uint64_t size() const { return size_; }

 private:
  std::unique_ptr<FileSink> inner_;
  void* state_;  // XXH3_state_t
  uint64_t size_ = 0;
};

// Whole-file read; fails with the path on error.
std::vector<uint8_t> read_file_bytes(const std::filesystem::path& path);
// XXH3-64 of a file (streamed) and its size.
struct FileDigest {
  uint64_t size = 0;
  uint64_t xxh3 = 0;
};
FileDigest digest_file(const std::filesystem::path& path);
uint64_t xxh3_64(const void* data, size_t n);
// 16 lowercase hex digits.
std::string hex64(uint64_t v);

}  // namespace covar
