// What every process of a run needs to compute its share of a step: the job config (the parts
// of the run config that decide a shard's gradient) and the JobRunner that computes shard
// gradients and refinement-stage sampling jobs. Workers and the in-process coordinator run the
// same code, so a shard's result does not depend on where it was computed.
#pragma once

#include <array>
#include <cstdint>
#include <memory>
#include <span>
#include <string>
#include <vector>

#include <toml++/toml.h>

#include "comm/comm.h"
#include "data/clip.h"
#include "data/dataset.h"
#include "data/embeddings.h"
#include "model/covar.h"
#include "model/flow.h"
#include "model/gemm.h"
#include "model/refine.h"
#include "model/text.h"

namespace covar {

enum class StageKind : uint32_t { kVideoPretrain = 0, kCotrain = 1, kRefine = 2 };
inline constexpr std::array<const char*, 3> kStageKindNames{"video_pretrain", "cotrain", "refine"};
const char* stage_name(StageKind k);

// The keys of a run config that decide a shard's gradient, read once (read_job_config): the
// coordinator's RunConfig (trainer/run_config.h) is a JobConfig with the rest of the run added,
// and a worker reads just this part of the resolved config it is sent.
struct JobConfig {
  uint64_t seed = 1;
  ModelConfig model;  // the co-generation model; video_pretrain trains it with with_action = false
  FlowConfig flow;
  SampleConfig sample;
  RefineConfig refine;
  data::ClipConfig clip;        // [data.clip]: frames, action steps and resolution follow the model
  std::string data_path;        // [data] path: "" = the embedded simulator's demos (trainer/run_config.h)
  std::string text_embeddings;  // [data] text_embeddings: safetensors keyed by instruction
  int global_batch = 8;         // [train] global_batch: samples per optimizer step
  int shards = 4;               // [train] shards: micro-shards per step (fixed by config, never by the worker count)
  int refine_clips = 16;        // [train] refine_clips: (coarse, ground truth) pairs the refine stage trains on
  std::vector<StageKind> stage_kinds;  // [[stages]] name, in order
  // Fault injection for the tests (train.inject_nonfinite_steps, docs/training.md): the shard
  // train.inject_nonfinite_shard of these global steps (as metrics.jsonl numbers them: the
  // update that makes step S) returns a NaN loss and a NaN gradient.
  std::vector<int64_t> inject_nonfinite_steps;
  int inject_nonfinite_shard = 0;
  // train.inject_overflow_steps: that shard's gradient has a finite element of 3e38 instead, so an
  // unclipped update overflows (a weight's second moment is +Inf) and the step is skipped.
  std::vector<int64_t> inject_overflow_steps;
  // train.precision: of the float products (model/gemm.h: bfloat16 operands, float accumulation;
  // AVX512-BF16 CPUs); set process-wide by the JobRunner. Weights, gradients, optimizer and loss stay float.
  GemmPrecision precision = GemmPrecision::kFp32;

  ModelConfig model_for(StageKind k) const;
};

// Reads and validates the job's keys: seed, [model], [flow], [sample], [refine], [data] path,
// text_embeddings and clip, [train] global_batch, shards, refine_clips, precision and inject_*,
// and each stage's name. `data`, `train` and `stages` are root's nodes of those sections, the ones
// the caller then reads the rest of (so that their check_unknown sees these keys as read).
void read_job_config(const ConfigNode& root, const ConfigNode& data, const ConfigNode& train,
                     const std::vector<ConfigNode>& stages, JobConfig& j);
// A worker's: the job part of the coordinator's resolved config (the rest is not checked here).
JobConfig read_job_config(const toml::table& root, const std::string& source);
void read_clip_config(const ConfigNode& data_node, const ModelConfig& model, data::ClipConfig& clip);

// An instruction's precomputed embedding rows (Lt = t.tokens, t.precomputed_width(); zero
// padded, more rows cut) and its mask (Lt). Fails naming `file` and the instruction when the
// embedding is absent or of the wrong shape.
std::vector<float> precomputed_text(const data::TextEmbeddings& emb, const std::string& file, const TextConfig& t,
                                    const std::string& text, uint8_t* mask);

// What the workers are asked for: the training shards of a global step, or the refinement
// stage's coarse-action sampling job that precedes one. The kind and the step travel in the
// assignment (comm::Assignment::job, job_step); nothing decodes them from the link's step id.
enum class JobKind : uint32_t { kTrain = 0, kCoarse = 1 };
struct Job {
  JobKind kind = JobKind::kTrain;
  int64_t step = 0;  // the global step
  bool coarse() const { return kind == JobKind::kCoarse; }
  // The link's step id, which must strictly increase over a run: 2s for the coarse job before
  // global step s, 2s + 1 for step s's training.
  uint64_t link_step() const { return 2 * uint64_t(step) + (coarse() ? 0 : 1); }
  // table: the version of the stage table the job needs (comm::CoordinatorLink::publish_table).
  comm::JobTag tag(uint64_t table = 0) const { return {uint32_t(kind), uint64_t(step), table}; }
  static Job of(const comm::Assignment& a) { return {JobKind(a.job), int64_t(a.job_step)}; }
};

class JobRunner {
 public:
  JobRunner(JobConfig cfg, const data::Dataset& ds);
  ~JobRunner();

  const JobConfig& config() const { return cfg_; }
  const data::Dataset& dataset() const { return ds_; }
  const Tokenizer& tokenizer() const { return tokenizer_; }
  const data::ClipSampler& train_sampler() const { return *train_; }

  // Floats in the parameter vector of a stage's model; the largest a run publishes (the refine
  // stage's sampling job publishes the co-trained model).
  size_t model_param_count(StageKind k) const;
  size_t max_param_count() const;
  // The refine stage's table of coarse actions it trains on (refine_clips × T × L), sent to the
  // workers once per stage (comm::CoordinatorLink::publish_table), not with every step's parameters.
  size_t coarse_table_floats() const;
  // What one job of a step moves, so that traffic follows the stage (docs/protocol.md, "Vector
  // sizes"): the floats published to the workers, and the floats each shard returns. A training
  // step of stage k: model_param_count(k) out and back. The refine stage's sampling job (prep):
  // the co-trained model out, the largest shard's coarse actions back.
  size_t published_floats(StageKind k, bool prep) const;
  size_t result_floats(StageKind k, bool prep) const;

  // The gradient of one shard of a training step at `params`, written to grad
  // (model_param_count). The refine stage trains on `table` (coarse_table_floats); the others
  // take an empty one. *grad_nonfinite (when given): whether the gradient holds a NaN or Inf.
  // accumulate: grad += the gradient (a running sum of shards, in their order) instead. Without
  // it the bits written are those of 0 + the gradient, so a running sum may start with its first
  // shard written instead of a zeroed buffer.
  ShardLoss train_shard(StageKind k, int64_t step, uint32_t shard, std::span<const float> params,
                        std::span<const float> table, std::span<float> grad, bool* grad_nonfinite = nullptr,
                        bool accumulate = false);
  // The refinement stage's sampling job: coarse actions (T × L each, normalised) of the refine
  // episodes in chunk `shard` of `shards`, sampled from the co-trained model at cotrain_params.
  // Written to out[0 .. n·T·L). Returns the number of episodes.
  int sample_coarse(uint32_t shard, std::span<const float> cotrain_params, std::span<float> out);
  // Chunk of the refine episodes a prep shard covers.
  std::pair<int, int> coarse_chunk(uint32_t shard) const;
  size_t refine_pairs() const { return refine_clips_.size(); }

  // Model instances (built on first use), e.g. for evaluation with the coordinator's weights.
  // The caller may change their weights: the next shard loads its parameters again.
  CovarModel<float>& model(StageKind k);
  RefineModel<float>& refine_model();

  // Text ids and mask (Lt each) of an instruction.
  void encode(const std::string& text, int32_t* ids, uint8_t* mask) const;
  // With model.text.encoder = "precomputed": the instruction's embedding rows (Lt, input width
  // or width; zero padded) and its mask. Empty when the encoder is learned.
  std::vector<float> precomputed_text(const std::string& text, uint8_t* mask) const;
  const data::TextEmbeddings* text_embeddings() const { return text_emb_.get(); }
  // Frame 0 of a clip as patch tokens (S, P).
  std::vector<float> first_frame_tokens(const data::Clip& c) const;
  std::vector<float> clip_tokens(const data::Clip& c) const;  // (F, S, P)

 private:
  JobConfig cfg_;
  const data::Dataset& ds_;
  Tokenizer tokenizer_;
  std::unique_ptr<data::ClipSampler> train_;
  std::unique_ptr<data::TextEmbeddings> text_emb_;
  std::unique_ptr<CovarModel<float>> video_model_, cotrain_model_;
  std::unique_ptr<RefineModel<float>> refine_model_;
  std::vector<data::Clip> refine_clips_;

  ShardLoss compute_shard(StageKind k, int64_t step, uint32_t shard, std::span<const float> params,
                          std::span<const float> table, std::span<float> grad, bool& grad_nonfinite, bool accumulate);
  CovarModel<float>& built_model(StageKind k);
  RefineModel<float>& built_refine_model();
  // Loads params into the arena unless this step's shards already did (load_for_step).
  void load_for_step(ParamArena<float>& a, StageKind k, int64_t step, std::span<const float> params);
  struct Loaded {  // the parameters last loaded by a training shard: stage kind, step, where
    int k = -1;
    int64_t step = -1;
    const float* at = nullptr;
    size_t n = 0;
    bool operator==(const Loaded&) const = default;
  };
  Loaded loaded_;
};

}  // namespace covar
