// Shared helpers for the data tests: fresh temporary directories and a small generated dataset.
#pragma once

#include <gtest/gtest.h>
#include <hdf5.h>
#include <unistd.h>

#include <filesystem>
#include <string>

#include "data/dataset.h"
#include "data/generate.h"
#include "testing/libero_fixtures.h"

namespace covar::data::testing_util {

// One 3-frame CALVIN-shaped episode of 4×4 images (7 action dims), for hand-made CALVIN splits.
inline Episode tiny_calvin_episode() {
  Episode ep;
  ep.frames = 3;
  ep.height = ep.width = 4;
  ep.action_dim = 7;
  ep.rgb.assign(3 * 4 * 4 * 3, 7);
  ep.actions.assign(21, 0.5f);
  ep.instruction = "open the drawer";
  ep.task = "open_drawer";
  return ep;
}

using data::write_problem_info;  // testing/libero_fixtures.h

// A fresh directory under the gtest temp dir, removed by the destructor.
class TempDir {
 public:
  explicit TempDir(const std::string& name) {
    path_ = std::filesystem::path(::testing::TempDir()) / ("covar_data_" + name + "_" + std::to_string(::getpid()));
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
