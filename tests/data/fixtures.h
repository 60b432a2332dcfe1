// Shared helpers for the data tests: fresh temporary directories and a small generated dataset.
#pragma once

#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <string>

#include "data/generate.h"

namespace covar::data::testing_util {

// A fresh directory under the gtest temp dir, removed by the destructor.
class TempDir {
 public:
  explicit TempDir(const std::string& name) {
    path_ = std::filesystem::path(::testing::TempDir()) /
            ("covar_data_" + name + "_" + std::to_string(::getpid()));
    std::filesystem::remove_all(path_);
    std::filesystem::create_directories(path_);
  }
  ~TempDir() { std::filesystem::remove_all(path_); }
  std::string str() const { return path_.string(); }
  std::string operator/(const std::string& rel) const { return (path_ / rel).string(); }

 private:
  std::filesystem::path path_;
};

inline GenerateOptions small_options(const std::string& out) {
  GenerateOptions o;
  o.out = out;
  o.episodes = 3;
  o.seed = 11;
  o.tasks = {"open_drawer", "turn_on_light", "push_red_block_left"};
  o.height = o.width = 40;
  return o;
}

}  // namespace covar::data::testing_util
