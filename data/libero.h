// LIBERO-style HDF5 (docs/datasets.md): one file per task,
//   data                       attrs: problem_info (JSON, "language_instruction"), env_args, total
//   data/demo_N                attrs: num_samples, language_instruction (covar: the paraphrase)
//   data/demo_N/actions        (N, L) float64
//   data/demo_N/obs/agentview_rgb   (N, H, W, 3) uint8, stored upside down
//   data/demo_N/obs/joint_states    (N, J) float64
//   data/demo_N/obs/gripper_states  (N, 1) float64
//   data/demo_N/states         (N, D) float64 (covar simulator state; optional on read)
//   data/demo_N/rewards, dones (N) uint8
#pragma once

#include <cstdint>
#include <memory>
#include <span>
#include <string>
#include <vector>

#include "data/dataset.h"

namespace covar::data {

// Silences HDF5's own error-stack printing (our errors are one line each). Idempotent.
void silence_hdf5_errors();

struct LiberoTaskInfo {
  std::string problem_name;  // task name (written to problem_info; read back from the file name)
  std::string instruction;   // problem_info.language_instruction
  std::string task_group;
  int joints = 0;  // env_args: arm joints (0 = not the simulator)
};

class LiberoWriter {
 public:
  LiberoWriter(const std::string& path, const LiberoTaskInfo& info);
  ~LiberoWriter();
  LiberoWriter(const LiberoWriter&) = delete;
  LiberoWriter& operator=(const LiberoWriter&) = delete;

  // Writes data/demo_<k> for k = 0, 1, ... in call order. ep.rgb is upright; it is flipped.
  void add_demo(const Episode& ep, int joints);
  // Writes data.attrs["total"] and closes; the destructor closes without it.
  void close();

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// Reads every demo of one file (demos ordered by N). Images are flipped back upright.
std::vector<Episode> read_libero_file(const std::string& path, bool load_images, LiberoTaskInfo* info = nullptr);
// The same on a file image in memory (HDF5's core driver); `name` stands for the path.
std::vector<Episode> read_libero_image(std::span<const uint8_t> image, const std::string& name, bool load_images,
                                       LiberoTaskInfo* info = nullptr);

}  // namespace covar::data
