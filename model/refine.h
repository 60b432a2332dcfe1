// The action refinement model (paper §3.4): coarse actions (sampled from the co-trained model)
// and the initial image are embedded as tokens, concatenated, passed through self-attention,
// then cross-attention to the instruction, and a decoder maps the action tokens to refined
// actions (predicted as a correction added to the coarse ones). Trained with MSE to the ground
// truth; row 0 (a0, given) is excluded.
#pragma once

#include <string>
#include <vector>

#include "core/config.h"
#include "model/covar.h"

namespace covar {

struct RefineConfig {
  int hidden = 64;
  int depth = 2;
  int heads = 4;
  double mlp_ratio = 4.0;
};
void read_config(const ConfigNode& node, RefineConfig& cfg);

template <class T>
class RefineModel {
 public:
  // The model's action, image and text shapes come from the CoVAR model config.
  RefineModel(const RefineConfig& cfg, const ModelConfig& model);
  ~RefineModel();
  RefineModel(const RefineModel&) = delete;
  RefineModel& operator=(const RefineModel&) = delete;

  ParamArena<T>& arena() { return arena_; }
  const ParamArena<T>& arena() const { return arena_; }
  const RefineConfig& config() const { return cfg_; }
  const ModelConfig& model_config() const { return mcfg_; }
  void init_parameters(uint64_t seed);

  // coarse (B, T, L); first_frame (B, S, P) patchified v0; text ids/mask (B, Lt).
  void forward(int B, const T* coarse, const T* first_frame, const int32_t* text_ids, const uint8_t* text_mask);
  const Buf<T>& refined() const { return refined_; }  // (B, T, L)
  void backward(const T* drefined);

  struct Impl;

 private:
  RefineConfig cfg_;
  ModelConfig mcfg_;
  ParamArena<T> arena_;
  std::unique_ptr<Impl> impl_;
  Buf<T> refined_;
};

extern template class RefineModel<float>;
extern template class RefineModel<double>;

struct RefineSample {
  const float* coarse = nullptr;       // (T, L)
  const float* target = nullptr;       // (T, L) ground truth, normalised
  const float* first_frame = nullptr;  // (S, P)
  const int32_t* text_ids = nullptr;
  const uint8_t* text_mask = nullptr;
};
// Forward + backward of a shard; gradients accumulate scaled by B / global_batch. Returns the
// sum over samples of each sample's MSE (rows 1..T-1).
double refine_train_shard(RefineModel<float>& model, const std::vector<RefineSample>& samples, int global_batch,
                          bool backward = true);
double refine_train_shard(RefineModel<double>& model, const std::vector<RefineSample>& samples, int global_batch,
                          bool backward = true);

}  // namespace covar
