// A file system for tests (core/file_io.h) that records its calls in order and fails on demand:
// writes after `budget` bytes (a partial write, then "No space left on device", as a full disk
// does), or a rename of a temporary.
#pragma once

#include <cstdint>
#include <filesystem>
#include <memory>
#include <string>
#include <vector>

#include "core/error.h"
#include "core/file_io.h"

namespace covar::testing {

class FaultyFileSystem : public FileSystem {
 public:
  size_t budget = SIZE_MAX;
  bool fail_rename = false;  // of any file whose name starts with ".tmp-" or contains ".tmp-"
  std::vector<std::string> log;

  std::unique_ptr<FileSink> create(const std::filesystem::path& p, OpenMode mode = {}) override {
    log.push_back("create " + p.filename().string());
    return std::make_unique<Sink>(FileSystem::create(p, mode), this, p.string());
  }
  void sync_dir(const std::filesystem::path& p) override {
    log.push_back("sync_dir " + p.filename().string());
    FileSystem::sync_dir(p);
  }
  void rename(const std::filesystem::path& a, const std::filesystem::path& b) override {
    log.push_back("rename " + a.filename().string() + " " + b.filename().string());
    if (fail_rename && a.filename().string().find(".tmp-") != std::string::npos)
      fail("cannot rename {}: injected fault", a.string());
    FileSystem::rename(a, b);
  }
  void remove(const std::filesystem::path& p) noexcept override {
    log.push_back("remove " + p.filename().string());
    FileSystem::remove(p);
  }

 private:
  struct Sink : FileSink {
    Sink(std::unique_ptr<FileSink> in, FaultyFileSystem* fs, std::string path)
        : in(std::move(in)), fs(fs), path(std::move(path)) {}
    void write(const void* d, size_t n) override {
      if (n > fs->budget) {
        in->write(d, fs->budget);  // a partial write, then the device is full
        fs->budget = 0;
        fail("{}: write failed: No space left on device (injected)", path);
      }
      fs->budget -= n;
      in->write(d, n);
    }
    void sync() override {
      fs->log.push_back("fsync " + std::filesystem::path(path).filename().string());
      in->sync();
    }
    void close() override { in->close(); }
    std::unique_ptr<FileSink> in;
    FaultyFileSystem* fs;
    std::string path;
  };
};

}  // namespace covar::testing
