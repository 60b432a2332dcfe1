// Multi-modal rectified flow (paper §3.1): x_t = t·x1 + (1−t)·x0 with x1 ~ N(0, I), the model
// predicts the velocity x1 − x0, the loss is a weighted sum of per-modality masked MSEs (the
// condition frame and a0 are excluded). Every random draw — timestep, noise, text dropout — is
// a CounterRng keyed by (seed, stage, step, global sample index), so a sample's contribution does
// not depend on which worker computed it or how the batch was sharded.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "core/config.h"
#include "core/loss.h"
#include "model/covar.h"

namespace covar {

enum class TimestepSampling { kUniform, kLogitNormal };
inline constexpr std::array<const char*, 2> kTimestepSamplingNames{"uniform", "logit_normal"};
enum class ActionTimestep { kShared, kIndependent };
inline constexpr std::array<const char*, 2> kActionTimestepNames{"shared", "independent"};
enum class ActionTimestepSampling { kVideo, kUniform, kBeta };
inline constexpr std::array<const char*, 3> kActionTimestepSamplingNames{"video", "uniform", "beta"};

struct FlowConfig {
  TimestepSampling timestep_sampling = TimestepSampling::kLogitNormal;
  double logit_mean = 0.0, logit_std = 1.0;
  // Open-Sora's resolution/length shift t' = r·t / (1 + (r−1)·t), with
  // r = sqrt(S / shift_base_tokens) · sqrt(F / shift_base_frames) · shift_scale computed from the
  // real token grid S and frame count F (Open-Sora 1.2's own formula, F // 17 · 5, sends every
  // t to 0 below 17 frames).
  bool shift = true;
  double shift_base_tokens = 1024;  // 512² pixels through an 8× VAE and 2×2 patches
  double shift_base_frames = 1;
  double shift_scale = 1.0;
  double video_weight = 1.0, action_weight = 1.0;
  double text_dropout = 0.1;  // probability of the null text (CFG training)
  // "shared": video and actions are noised to the same t (one rectified flow over both);
  // "independent": the actions get their own t, drawn the same way (docs/training.md), so the
  // action stream also learns from samples whose video is noisier than its actions and cannot
  // read the future from the noised frames. Sampling runs both on one schedule either way.
  ActionTimestep action_timestep = ActionTimestep::kShared;
  // With "independent": how the action time is drawn. "video": as the video's (timestep_sampling,
  // shift); "uniform": U(0, 1); "beta": π0's, t ~ Beta(1.5, 1) (density ∝ √t), weighted towards
  // noise, unshifted. A policy learns what it conditions on at high noise; the video's shifted
  // logit-normal almost never draws t > 0.9 at small token grids (docs/training.md).
  ActionTimestepSampling action_timestep_sampling = ActionTimestepSampling::kVideo;
};

void read_config(const ConfigNode& node, FlowConfig& cfg);

double shift_ratio(const FlowConfig& f, const ModelConfig& m);
double shift_timestep(double t, double ratio);
// The training timestep of one sample.
// draw 0 is the sample's (video) time; draw 1 its action time with action_timestep = "independent".
double sample_timestep(const FlowConfig& f, const ModelConfig& m, uint64_t seed, uint32_t stage, uint64_t step,
                       uint64_t sample, int draw = 0);

// One clean training sample, already tokenised.
struct FlowSample {
  const float* video = nullptr;             // (F, S, P) patchified, in [-1, 1]
  const float* actions = nullptr;           // (T, L) normalised; null for a video-only model
  const int32_t* text_ids = nullptr;        // (Lt)
  const uint8_t* text_mask = nullptr;       // (Lt)
  const float* text_precomputed = nullptr;  // (Lt, Ct) when the encoder is precomputed
  uint64_t index = 0;                       // global sample index within the step (the RNG key)
};

// Forward and backward for a shard of samples of one step. Gradients ACCUMULATE into the
// model's arena, scaled so that summing the shards of a step gives the gradient of the global
// mean loss (divide by global_batch). Returns the shard's loss sums: kVideo, kTotal, and kAction
// for a model with actions, each over the shard's samples.
ShardLoss flow_train_shard(CovarModel<float>& model, const FlowConfig& flow, const std::vector<FlowSample>& samples,
                           int global_batch, uint64_t seed, uint32_t stage, uint64_t step, bool backward = true);

// The same in double for gradient checks.
ShardLoss flow_train_shard(CovarModel<double>& model, const FlowConfig& flow, const std::vector<FlowSample>& samples,
                           int global_batch, uint64_t seed, uint32_t stage, uint64_t step, bool backward = true);

// Euler sampling from t = 1 to 0 over `steps` with CFG per modality.
struct SampleConfig {
  int steps = 30;
  double cfg_video = 1.0, cfg_action = 1.0;  // 1 = conditional only (no unconditional pass)
};
void read_config(const ConfigNode& node, SampleConfig& cfg);

struct SampleRequest {
  const float* first_frame = nullptr;  // (S, P): the observation v0, patchified
  const float* a0 = nullptr;           // (L): the initial joint state (normalised)
  const int32_t* text_ids = nullptr;   // (Lt)
  const uint8_t* text_mask = nullptr;  // (Lt)
  const float* text_precomputed = nullptr;
  uint64_t seed = 0;
};
struct SampleResult {
  std::vector<float> video;    // (F, S, P) with frame 0 = v0
  std::vector<float> actions;  // (T, L) with row 0 = a0
};
// Samples a batch of requests at once (one forward per step for the batch).
std::vector<SampleResult> flow_sample(CovarModel<float>& model, const FlowConfig& flow, const SampleConfig& cfg,
                                      const std::vector<SampleRequest>& reqs);

}  // namespace covar
