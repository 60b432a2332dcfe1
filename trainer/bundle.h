// Policy bundles (docs/export.md): what inference needs from a run, and nothing else, in one
// directory that needs no dataset.
//
//   export_bundle("runs/tiny", "policies/tiny");          // `covar export RUN|CKPT --out DIR`
//   auto p = Policy::open("policies/tiny");               // a bundle, a run or a checkpoint
//   SampledClip s = sample_actions(p->context(), p->model(), p->refine(), frame, a0, text, seed);
//
//   DIR/
//     manifest.json       format "covar-bundle", version, run name, step, stage, the weights
//                         taken (ema | model) with their weights_hash, and {size, xxh3} per file
//     config.toml         the run config's sections inference reads: seed, [model], [flow],
//                         [sample], [refine], [eval], [data.clip], train.eval_episodes
//     model.safetensors   the co-generation weights sampling uses (EMA when ema.use_for_inference)
//     refine.safetensors  the refinement model's (when the run has one)
//     policy.json         tokenizer vocabulary, action normaliser and statistics, image and action
//                         layout, the simulator and its evaluation scenes (simulator data only)
//     text_embeddings.safetensors   with model.text.encoder = "precomputed"
#pragma once

#include <filesystem>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include "core/file_io.h"
#include "trainer/evaluate.h"

namespace covar {

inline constexpr const char* kBundleFormat = "covar-bundle";
inline constexpr int kBundleVersion = 1;

// Whether `path` is a bundle directory (its manifest.json says format "covar-bundle").
bool is_bundle(const std::filesystem::path& path);

// Writes the bundle of a run or checkpoint (the weights open_run() loads) to `out`, which must
// not exist: everything is written into a temporary sibling directory that is renamed to `out`
// last, so a failure leaves nothing behind. Returns what was written, for the command's summary.
struct ExportSummary {
  std::vector<std::pair<std::string, uint64_t>> files;  // name, bytes
  int64_t step = 0;
  std::string stage;
  EvaluatedWeights weights;
};
ExportSummary export_bundle(const std::string& run_or_checkpoint, const std::filesystem::path& out,
                            FileSystem& fs = default_file_system());

// A run, checkpoint or bundle opened for inference: the weights, what sampling needs besides
// them, the layout drawings use (the run's dataset, or a bundle's metadata-only one) and, for
// simulator-trained policies, the simulator with its evaluation scenes.
class Policy {
 public:
  static std::unique_ptr<Policy> open(const std::string& path);
  ~Policy();

  bool is_bundle() const { return !run_; }
  OpenedRun* run() { return run_.get(); }  // null for a bundle
  const std::filesystem::path& path() const { return path_; }
  const RunConfig& config() const { return config_; }
  SamplingContext context() const;
  CovarModel<float>& model() { return *cotrain_; }
  RefineModel<float>* refine() { return refine_; }
  const data::ActionNormalizer& normalizer() const { return *norm_; }
  const data::Dataset& layout() const { return *layout_; }
  const std::optional<SimSetup>& sim() const { return sim_; }
  int64_t step() const { return step_; }
  const std::string& stage() const { return stage_; }
  const EvaluatedWeights& weights() const { return weights_; }

  // Evaluation scene k: the scenes `covar eval` scores (train.eval_episodes per task, both
  // phrasing sets, eval_scenes()). Fails naming the range, or when there is no simulator.
  data::EvalEpisode scene(int k) const;
  int scene_count() const;
  // The normalised a0 (L) of a raw joint state; fails naming the expected length.
  std::vector<float> normalised_state(const std::vector<float>& raw) const;

  // Sampling writes the models' caches: callers on several threads hold this around a call.
  std::mutex& mutex() { return mutex_; }

 private:
  Policy() = default;
  static std::unique_ptr<Policy> open_bundle(const std::filesystem::path& dir);

  std::filesystem::path path_;
  RunConfig config_;
  std::unique_ptr<OpenedRun> run_;
  // A bundle's own (a run's live in its OpenedRun).
  Tokenizer tokenizer_;
  data::ActionNormalizer bundle_norm_;
  std::unique_ptr<data::TextEmbeddings> text_;
  data::Dataset bundle_layout_;
  std::unique_ptr<CovarModel<float>> bundle_cotrain_;
  std::unique_ptr<RefineModel<float>> bundle_refine_;

  const data::ActionNormalizer* norm_ = nullptr;
  const data::Dataset* layout_ = nullptr;
  CovarModel<float>* cotrain_ = nullptr;
  RefineModel<float>* refine_ = nullptr;
  std::optional<SimSetup> sim_;
  int64_t step_ = 0;
  std::string stage_;
  EvaluatedWeights weights_;
  std::mutex mutex_;
};

}  // namespace covar
