// The run config: one TOML file (with `base` inheritance and key=value overrides) composing each
// component's own config. Strict: an unknown key anywhere is an error naming file, line and the
// nearest valid key.
//
//   name = "demo"          seed = 1
//   [model]   …  (model/covar.h)      [flow] …   (model/flow.h)   [sample] … (model/flow.h)
//   [refine]  …  (model/refine.h)     [data] …   (below)          [train] …  (below)
//   [ema]     …  (optim/ema.h)       [eval] …   (below)
//   [[stages]]  name = "video_pretrain" | "cotrain" | "refine", steps = N,
//               [stages.optim] (optim/adamw.h), [stages.schedule] (optim/schedule.h)
#pragma once

#include <array>
#include <cstdint>
#include <string>
#include <vector>

#include <toml++/toml.h>

#include "core/config.h"
#include "model/gemm.h"

#include "checkpoints/checkpoint.h"
#include "checkpoints/init_from.h"
#include "data/generate.h"
#include "model/covar.h"
#include "model/flow.h"
#include "model/refine.h"
#include "optim/adamw.h"
#include "optim/ema.h"
#include "optim/schedule.h"
#include "worker/job.h"

namespace covar {

// [data]: path = a dataset (generated dir, LIBERO .hdf5 dir, CALVIN split); "" = the embedded
// simulator's demos, generated into RUN/data on first use from [data.generate]. path,
// text_embeddings (with model.text.encoder = "precomputed", data/embeddings.h) and [data.clip]
// (data/clip.h's ClipConfig; its shape follows [model]) are the job's (JobConfig::data_path,
// text_embeddings, clip); this is the rest.
struct DataConfig {
  // [data.generate] (data/generate.h; `out` is set where it is generated): 10 episodes per task,
  // seed 1, every task, 64×64, joint actions, per-task scenes unless the config says otherwise.
  data::GenerateOptions generate{.out = "", .episodes = 10, .seed = 1};
};
void read_config(const ConfigNode& n, DataConfig& c);

// Who adds the shards' gradients up (docs/training.md, "Reduction"): the workers, along a chain in
// shard order, so the coordinator receives one gradient per step whatever the shard and worker
// counts; or the coordinator, which receives every shard's gradient. Bitwise the same result.
enum class ReduceKind { kWorkers, kCoordinator };
inline constexpr std::array<const char*, 2> kReduceKindNames = {"workers", "coordinator"};

// [train], beside the job's keys (JobConfig: global_batch, shards, refine_clips, precision,
// inject_nonfinite_steps, inject_nonfinite_shard).
struct TrainConfig {
  int min_workers = 1;  // the coordinator waits for this many before step 0
  int log_every = 1;
  int eval_every = 0;     // 0 = at the end only
  int eval_episodes = 4;  // per task group
  int sample_episodes = 2;
  double lease_seconds = 1.0;  // worker liveliness lease
  // A shard not returned within this many seconds of its assignment marks its worker stalled
  // (alive to DDS, not computing): its shards are redone elsewhere and it gets no more work; a
  // local one is killed and restarted. 0 = automatic: max(30 s, 20 × the median shard time).
  double shard_deadline_seconds = 0.0;
  bool checkpoint_on_interrupt = true;
  // This many consecutive steps skipped as non-finite (loss, gradient or updated weights) stop
  // the run with a checkpoint of the last good step and a non-zero exit.
  int max_nonfinite_steps = 10;
  ReduceKind reduce = ReduceKind::kWorkers;
  // A worker after the first of a chain keeps its shards' gradients until the sum of the shards
  // before them arrives: (shards per worker) × (gradient bytes). A step that would need more than
  // this per worker is reduced by the coordinator instead.
  int reduce_buffer_mib = 2048;
};
void read_config(const ConfigNode& n, TrainConfig& c);

// [eval]: how rollout success is measured (docs/training.md, "Evaluation").
struct EvalConfig {
  std::string phrasings = "both";  // both | train | held_out: which instruction sets are scored
  int replan_every = 0;            // closed loop: control frames executed per plan; 0 = open loop
  int max_frames = 160;            // closed loop: control frames per episode
  int hold_frames = -1;            // open loop: frames the last row is held (-1: 4 rows' worth)
  bool binary_gripper = true;      // the gripper as a 0/1 command (data/rollout.h)
};
void read_config(const ConfigNode& n, EvalConfig& c);

struct StageConfig {
  std::string name;  // video_pretrain | cotrain | refine
  int64_t steps = 0;
  OptimConfig optim;
  ScheduleConfig schedule;
};

// One resolved config: the job's keys (JobConfig, what workers read too: seed, model, flow,
// sample, refine, the data path and clip, the batch, shards and precision, the stage kinds) and
// the coordinator's own.
struct RunConfig : JobConfig {
  std::string name = "run";
  DataConfig data;
  TrainConfig train;
  EvalConfig eval;
  EmaConfig ema;
  CheckpointConfig checkpoint;
  InitFromConfig init;
  comm::CommConfig dds;             // [dds]: DDS XML, lease, chunk size (run id and token are the trainer's)
  std::vector<StageConfig> stages;  // stages[i].name is stage_kinds[i]'s
  // What workers need: the same object, seen as the job's part.
  const JobConfig& job() const { return *this; }
  JobConfig& job() { return *this; }
  // The merged table with every default filled in (fill_defaults): written to
  // runs/NAME/config.toml and sent to the workers, so it means the same under another build.
  toml::table resolved;
  ConfigLog keys;  // every key read: type, range, value, where it came from (config show --defaults)

  int64_t total_steps() const;
  // Global step at which stage i starts.
  int64_t stage_start(size_t i) const;
};

// Loads, merges and validates. Throws covar::Error with a one-line message.
// require_stages = false accepts a model-only file (for `covar plan configs/model/paper.toml`).
RunConfig load_run_config(const std::string& path, const std::vector<std::string>& overrides = {},
                          bool require_stages = true);
// From an already merged table (a worker receives the coordinator's resolved config).
RunConfig parse_run_config(const toml::table& t, const std::string& source, bool require_stages = true);

}  // namespace covar
