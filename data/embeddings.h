// Precomputed inputs (docs/datasets.md "Precomputed latents and text embeddings"), both plain
// safetensors files of float tensors so Python tools write them directly:
//   text embeddings: one tensor per instruction, named by the instruction text, (N_tok, C);
//   video latents:   one tensor per episode, named by Episode::id, (N, c, h, w) for its N frames.
// F32, F16, BF16 and F64 are read (as float). This is a minimal reader inside data/; the full
// safetensors implementation lives in checkpoints/.
#pragma once

#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "data/clip.h"

namespace covar::data {

struct FloatTensor {
  std::vector<int64_t> shape;
  std::vector<float> data;
  int64_t numel() const;
};

std::map<std::string, FloatTensor> read_safetensors(const std::string& path);
// The same on a file's bytes already in memory; messages name `path`.
std::map<std::string, FloatTensor> parse_safetensors(const std::vector<uint8_t>& bytes, const std::string& path);
void write_safetensors(const std::string& path, const std::map<std::string, FloatTensor>& tensors,
                       const std::map<std::string, std::string>& metadata = {});

class TextEmbeddings {
 public:
  explicit TextEmbeddings(const std::string& path);
  bool contains(const std::string& instruction) const { return t_.count(instruction) > 0; }
  // Fails naming the file and the instruction when absent.
  const FloatTensor& get(const std::string& instruction) const;
  size_t size() const { return t_.size(); }

 private:
  std::string path_;
  std::map<std::string, FloatTensor> t_;
};

class VideoLatents {
 public:
  explicit VideoLatents(const std::string& path);
  // The clip's frames: (F, c, h, w), taken at clip.frame_index.
  FloatTensor for_clip(const Clip& clip) const;

 private:
  std::string path_;
  std::map<std::string, FloatTensor> t_;
};

}  // namespace covar::data
