// Evaluation and samples (DESIGN §7, the paper's tables):
//  - video: PSNR and SSIM of generated frames 1..F-1 against ground truth on validation clips;
//  - actions: MSE and L1 of generated actions (rows 1..T-1) on the same clips, normalised and raw;
//  - success: fresh simulator scenes per task, each scored twice, once with a training phrasing
//    of its instruction and once with a held-out paraphrase ([eval] phrasings); generated plans
//    are executed open or closed loop ([eval] replan_every, data/rollout.h) and scored by the
//    task's predicate, with and without the refinement model. The oracle scores the expert's own
//    actions through exactly the same path (clip rows, normalisation and back, execution).
// Results go to RUN/eval/step-XXXXXXXX.json and .md (and eval/latest.*); samples — generated
// frames beside ground truth with the action trajectory drawn over them, generated blue, ground
// truth red — to RUN/samples/step-XXXXXXXX-<episode>.png and .mp4.
#pragma once

#include <map>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "data/rollout.h"
#include "trainer/run_config.h"
#include "trainer/run_dir.h"
#include "worker/job.h"

#include <memory>

namespace covar {

struct SuccessCount {
  int successes = 0, trials = 0;
  double rate() const { return trials ? double(successes) / trials : 0.0; }
};

// Success by task group ("drawer", ...), counts over the scenes of one phrasing set.
using SuccessTable = std::map<std::string, SuccessCount>;
SuccessCount total(const SuccessTable& t);

// The phrasing sets success is reported for, in report order.
inline constexpr const char* kPhrasingTrain = "train";
inline constexpr const char* kPhrasingHeldOut = "held_out";

// Error of generated rows 1..T-1 against the clip's, normalised and raw (means over values).
struct ActionError {
  double mse = 0, l1 = 0, mse_raw = 0, l1_raw = 0;
};

struct EvalResult {
  int64_t step = 0;
  std::string stage;
  int video_clips = 0;
  double psnr = 0, ssim = 0;
  double action_mse = 0, action_l1 = 0, action_mse_raw = 0, action_l1_raw = 0;
  std::optional<ActionError> refined_error;  // the same on the same clips, refined actions
  // Does the policy read its image? Mean |a(v0) − a(v0')| over the generated rows when each
  // clip's condition frame is swapped for the next clip's (same seed, state and text), divided
  // by the mean |a_true − a_true'| between those clips: ~0 ignores the image, ~1 reacts as much
  // as the demonstrations differ. Absent with fewer than 2 clips.
  std::optional<double> image_sensitivity;
  // The same with the instruction of the next clip whose instruction differs (frame, state and
  // seed kept): 0 = the policy ignores what it is told (docs/training.md, "Evaluation").
  std::optional<double> instruction_sensitivity;
  std::string mode;     // "open loop" | "closed loop, replanning every K frames"
  bool oracle = false;  // the expert's actions, not a model's
  // By phrasing set ("train", "held_out"): generated actions, and with the refinement model.
  std::map<std::string, SuccessTable> success, success_refined;
  // One record per scored rollout (RUN/eval/step-XXXXXXXX-episodes.jsonl, docs/training.md):
  // {"set", "refined", "task", "group", "instruction", "success", "success_frame", "frames",
  //  "plans", "init_state", "final_state", "controls"} (states as SimState::to_vector(), controls
  // (frames + 1, L) the executed commands, row 0 = a0).
  std::vector<nlohmann::json> episodes;
  nlohmann::json to_json() const;
  std::string markdown() const;
  // The metrics.jsonl line of this evaluation (docs/training.md, "Success in metrics.jsonl"):
  // {"step", "stage", "eval": true, "success_train", "success_held_out",
  //  "success_refined_train", ..., "success_train/<group>", ...}, rates in [0, 1].
  nlohmann::json metrics_line() const;
};

struct EvalSettings {
  int clips = 4;              // validation clips for video and action metrics
  int episodes_per_task = 2;  // simulator scenes per task for success
  uint64_t seed = 1;
  EvalConfig eval;  // phrasings and execution
};

// Evaluates the co-generation model (weights already in `model`), and the refinement model
// when given (its coarse actions are the co-generation model's).
EvalResult evaluate(JobRunner& runner, CovarModel<float>& model, RefineModel<float>* refine,
                    const EvalSettings& settings);

// The action path's ceiling: the scripted expert's actions from each evaluation scene (closed
// loop: from each state a plan starts at) taken as a clip takes them — rows at action_stride,
// normalised with `norm` and back — and executed exactly as generated plans are.
EvalResult evaluate_oracle(const RunConfig& rc, const data::ActionNormalizer& norm, const data::Dataset& ds,
                           const EvalSettings& settings);

// What sampling needs besides the weights: the job's model, flow and sample settings (and clip
// strides), the tokenizer, the action normaliser and, with model.text.encoder = "precomputed",
// the text embeddings. A run's come from its JobRunner (built over the dataset); a policy
// bundle's from its own files (trainer/bundle.h), so sampling needs no dataset.
struct SamplingContext {
  const JobConfig& job;
  const Tokenizer& tokenizer;
  const data::ActionNormalizer& norm;
  const data::TextEmbeddings* text_embeddings = nullptr;
  std::string text_embeddings_file;  // for messages

  // Text ids and mask (Lt each); with precomputed embeddings their rows (else empty), the mask
  // then theirs.
  std::vector<float> encode(const std::string& text, int32_t* ids, uint8_t* mask) const;
};
SamplingContext sampling_context(const JobRunner& runner);

// One generated clip from a first frame and joint state with any instruction.
struct SampledClip {
  std::vector<float> video;                 // (F, 3, H, W) in [-1, 1]
  std::vector<float> actions, raw_actions;  // (T, L) normalised / raw
  std::vector<float> refined, refined_raw;  // with the refinement model (when given)
  std::string instruction;
};
// first_frame (3, H, W) in [-1, 1] at the model's resolution; a0 (L) the joint state,
// normalised. The sampling seed of request 0 of round 0 of `seed`, as every sample takes.
SampledClip sample_actions(const SamplingContext& ctx, CovarModel<float>& model, RefineModel<float>* refine,
                           const std::vector<float>& first_frame, const std::vector<float>& a0,
                           const std::string& instruction, uint64_t seed);
// From a clip's first frame and its (normalised) row 0.
SampledClip sample_clip(const SamplingContext& ctx, CovarModel<float>& model, RefineModel<float>* refine,
                        const data::Clip& start, const std::string& instruction, uint64_t seed);
// base.png (ground truth over generated frames, trajectories drawn: generated blue, ground
// truth red), base.mp4 (generated frames), base.csv (raw actions), base.txt (instruction).
// `gt` may be a start without ground truth (one frame, no raw actions: a scene or an image):
// the top row then shows that frame alone. `layout` draws the paths (data/preview.h: the
// dataset, or a bundle's metadata-only one).
void write_sampled_clip(const std::filesystem::path& base, const ModelConfig& m, const data::Dataset& layout,
                        const data::Clip& gt, const SampledClip& s);

// The simulator a success evaluation rolls out in: its config, the resolution observations are
// rendered at before being brought to the model's (the dataset's own), and the tasks scored.
struct SimSetup {
  data::SimConfig sim;
  int render_height = 0, render_width = 0;
  std::vector<std::string> tasks;  // expanded task names (clip.tasks, or every task)
};
// Of simulator data (ds.sim_joints > 0).
SimSetup sim_setup(const data::Dataset& ds, const data::ClipConfig& clip);

// Evaluation scenes: per task `per_task` fresh scenes, the same scenes once per phrasing set
// ("both": the training phrasings first, then the held-out ones).
struct EvalScenes {
  std::vector<data::EvalEpisode> episodes;
  std::vector<std::string> set;  // (episodes) its phrasing set
};
EvalScenes eval_scenes(const data::Sim& sim, const std::vector<std::string>& tasks, uint64_t seed, int per_task,
                       const std::string& phrasings);

// The success part of evaluate() (mode, success tables, episode records) from a sampling
// context: what a bundle is evaluated with, with no dataset.
void evaluate_rollouts(const SamplingContext& ctx, CovarModel<float>& model, RefineModel<float>* refine,
                       const SimSetup& setup, const EvalSettings& settings, EvalResult& r);

// Sample strips of `episodes` validation clips (PNG and MP4).
void write_samples(const RunDir& dir, JobRunner& runner, CovarModel<float>& model, int64_t step, int episodes);

class Ema;

// The weights an evaluation used, written into eval/step-*.json beside its metrics: "weights"
// ("ema" | "model": which of the stage's weights) and "weights_hash" (hex,
// checkpoints/weights_hash.h) of the co-generation weights evaluated; "refine_weights" and
// "refine_weights_hash" of the refinement model's when there is one. The hash equals what
// `covar ckpt inspect` prints for the file they came from (weights_hash for model.safetensors,
// ema_weights_hash for ema.safetensors).
struct EvaluatedWeights {
  std::string weights = "model";
  uint64_t hash = 0;
  std::string refine_weights;  // empty: no refinement model
  uint64_t refine_hash = 0;
  nlohmann::json to_json() const;
};
// write_eval with the evaluated weights in the JSON and a line in the Markdown: RUN/eval/step-N.*
// and latest.*, the run's own record (what the report draws).
void write_eval(const RunDir& dir, const EvalResult& r, const EvaluatedWeights& w);
// An evaluation made afterwards (`covar eval RUN`, perhaps with other settings): RUN/eval/manual/
// <UTC time>-step-N.{json,md}, so the run's own evaluations are never overwritten. Returns the
// JSON file's path.
std::filesystem::path write_manual_eval(const RunDir& dir, const EvalResult& r, const EvaluatedWeights& w);

// What the trainer calls. cotrain/refine stages only; the co-generation weights of a refine
// stage come from RUN/stages/cotrain (or init.from). `ema` is the stage's EMA (null when
// disabled): with ema.use_for_inference (default) the evaluation and the samples take its
// weights instead of the raw ones (optim/ema.h). They return the evaluation they wrote (nothing
// when there was none); the trainer logs it in metrics.jsonl, then refreshes report.html.
struct EvalHooks {
  static std::optional<EvalResult> during_training(const RunConfig& rc, const RunDir& dir, JobRunner& runner,
                                                   CovarModel<float>* model, RefineModel<float>* refine, const Ema* ema,
                                                   const std::vector<float>& coarse, int64_t step,
                                                   const std::string& stage);
  static std::optional<EvalResult> after_stage(const RunConfig& rc, const RunDir& dir, JobRunner& runner,
                                               CovarModel<float>* model, RefineModel<float>* refine, const Ema* ema,
                                               const std::vector<float>& coarse, int64_t step,
                                               const std::string& stage);
};

// Loads RUN/stages/cotrain (its ema.safetensors when ema.for_inference() and the checkpoint has
// one), or else init.from (the file init.weights names), into the runner's co-generation model.
// `weights` (optional) receives which file was loaded: "ema" | "model".
CovarModel<float>& load_cotrain_weights(const RunConfig& rc, const RunDir& dir, JobRunner& runner,
                                        std::string* weights = nullptr);

}  // namespace covar

namespace covar {

// A finished (or running) run opened for evaluation or sampling: RUN_DIR, or a checkpoint
// directory inside RUN_DIR/checkpoints (its weights are used for the stage it belongs to). With
// ema.use_for_inference (default) and EMA enabled, a checkpoint's ema.safetensors is loaded
// instead of its model.safetensors when it has one (both models).
struct OpenedRun {
  RunConfig config;
  RunDir dir;
  std::unique_ptr<data::Dataset> dataset;
  std::unique_ptr<JobRunner> runner;
  CovarModel<float>* cotrain = nullptr;        // the co-generation weights (runner's model)
  std::unique_ptr<RefineModel<float>> refine;  // when the run has a refinement stage done
  int64_t step = 0;
  std::string stage;
  EvaluatedWeights weights;  // what was loaded, for write_eval
};
OpenedRun open_run(const std::string& run_or_checkpoint);

}  // namespace covar
