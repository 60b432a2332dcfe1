// File writes behind an interface, so tests can make a write fail after N bytes (fault
// injection) and the checkpoint writer never touches the OS directly.
#pragma once

#include <cstdint>
#include <filesystem>
#include <memory>
#include <string>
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

class FileSystem {
 public:
  virtual ~FileSystem() = default;
  // Creates (or truncates) a file for writing.
  virtual std::unique_ptr<FileSink> create(const std::filesystem::path& path);
  virtual void make_dir(const std::filesystem::path& path);
  virtual void sync_dir(const std::filesystem::path& path);
  // rename(2): atomic within one file system; `to` must not be a non-empty directory.
  virtual void rename(const std::filesystem::path& from, const std::filesystem::path& to);
};

// The real (POSIX) file system.
FileSystem& default_file_system();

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
