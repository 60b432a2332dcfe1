// Checkpoint directories (DESIGN §5, docs/checkpoints.md):
//
//   RUN/checkpoints/step-00001000/
//     model.safetensors      the weights, arena names (F32)
//     ema.safetensors        EMA weights, same names (when EMA is on)
//     optimizer.safetensors  exp_avg.NAME, exp_avg_sq.NAME (F32), step.NAME (I64 scalar)
//     tables.safetensors     float tables that are not weights (refine: coarse_actions), if any
//     state.json             step, stage, data cursor, seed/RNG, schedule, skipped steps,
//                            config hash, metrics, extra, and size + XXH3-64 of every file above
//     DONE                   written last; size + XXH3-64 of state.json
//   RUN/checkpoints/latest -> step-00001000   (convenience symlink; never trusted on read)
//
// Written under .tmp-step-XXXXXXXX.PID in the same directory, every file fsynced, the directory
// fsynced and renamed into place, the parent fsynced. "Latest" is the highest step whose DONE,
// state.json and file checksums all verify.
#pragma once

#include <cstdint>
#include <filesystem>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include <nlohmann/json.hpp>

#include "model/arena.h"

namespace covar {

class AdamW;
class Ema;
class ConfigNode;
class FileSystem;

//   [checkpoint]
//   every = 1000          # steps between saves (the trainer's loop reads it); 0 = only at the end
//   keep_last = 3         # keep the newest K complete checkpoints; 0 = keep all
//   keep_every = 0        # also keep every step that is a multiple of M; 0 = off
//   best_metric = ""      # also keep the best by this state.json metric ("" = off)
//   best_mode = "min"     # min | max
//   on_failure = "stop"   # a failed save: stop the run, or log it and continue
struct CheckpointConfig {
  int64_t every = 1000;
  int64_t keep_last = 3;
  int64_t keep_every = 0;
  std::string best_metric;
  std::string best_mode = "min";
  std::string on_failure = "stop";
};

void read_config(const ConfigNode& n, CheckpointConfig& c);

// Everything in state.json that is not a file checksum. The trainer fills what it owns; the
// JSON members are opaque here (data cursor, RNG counters, schedule, action stats, ...).
struct TrainState {
  int64_t step = 0;  // optimizer steps taken
  std::string stage;
  int64_t stage_step = 0;  // steps taken in this stage
  uint64_t seed = 0;
  nlohmann::json rng = nlohmann::json::object();  // RNG counters beyond the seed
  nlohmann::json data_cursor = nlohmann::json::object();
  nlohmann::json schedule = nlohmann::json::object();
  int64_t skipped_steps = 0;  // non-finite steps; save() takes it from the AdamW when given one
  std::string config_hash;
  nlohmann::json metrics = nlohmann::json::object();  // name -> number
  nlohmann::json extra = nlohmann::json::object();    // e.g. action normalisation stats
  // Float tables of the run that are not weights (the refine stage's coarse actions, clips ×
  // action_steps × action_dim), saved in tables.safetensors; load_checkpoint fills them.
  struct Table {
    std::string name;
    std::vector<int64_t> shape;
    std::vector<float> data;
  };
  std::vector<Table> tables;
  const Table* table(std::string_view name) const;
};

nlohmann::json state_to_json(const TrainState& s);
// Fails naming `where` on a missing or mistyped field.
TrainState state_from_json(const nlohmann::json& j, const std::string& where);

std::string step_dir_name(int64_t step);  // step-00001000
// step-XXXXXXXX -> step; nullopt for anything else.
std::optional<int64_t> parse_step_dir_name(const std::string& name);

struct CheckpointStatus {
  std::filesystem::path dir;
  int64_t step = 0;
  bool complete = false;  // DONE present
  bool valid = false;     // complete and every checksum verified (only when verified)
  std::string problem;    // why not valid: one line
};

// Full verification of one step directory: DONE, state.json against DONE, every file against
// state.json. Never throws for a bad checkpoint; problem says what is wrong.
CheckpointStatus verify_checkpoint(const std::filesystem::path& dir);

// What to restore into; any pointer may be null (that part is skipped).
struct LoadTargets {
  ParamArena<float>* model = nullptr;
  Ema* ema = nullptr;
  AdamW* optimizer = nullptr;
};

class CheckpointManager {
 public:
  // checkpoints_dir: RUN/checkpoints (created on the first save). fs: null = the real one.
  explicit CheckpointManager(std::filesystem::path checkpoints_dir, CheckpointConfig config = {},
                             FileSystem* fs = nullptr);

  // Writes step-<state.step>/ atomically, updates `latest`, applies retention. Throws
  // covar::Error on failure; the previous checkpoints are untouched and no partial directory
  // stays behind under a step-* name.
  std::filesystem::path save(const ParamArena<float>& model, const Ema* ema, const AdamW* optimizer,
                             const TrainState& state);
  // save(), honouring config.on_failure: "continue" logs one line and returns nullopt, "stop"
  // rethrows.
  std::optional<std::filesystem::path> save_or_report(const ParamArena<float>& model, const Ema* ema,
                                                      const AdamW* optimizer, const TrainState& state);

  // Every step-* directory, ascending by step. verify = full checksum check of each.
  std::vector<CheckpointStatus> scan(bool verify) const;
  // Highest step that verifies; each newer broken one is reported with one warning line.
  std::optional<std::filesystem::path> find_latest_valid() const;
  // Deletes complete checkpoints outside keep_last / keep_every / best; never the latest valid
  // one (`protect`, or found by full verification when not given) or the best.
  void apply_retention(std::optional<int64_t> protect = std::nullopt);
  // Timelines: makes `step` the head after a resume to an older checkpoint. Every step-*
  // directory above it (the abandoned timeline) is moved, never deleted, into
  // abandoned-<UTC time>/ here, which scan() and retention do not see. Returns that directory,
  // or nullopt when there was nothing later.
  std::optional<std::filesystem::path> abandon_after(int64_t step);

  const std::filesystem::path& dir() const { return dir_; }
  const CheckpointConfig& config() const { return config_; }

 private:
  std::filesystem::path dir_;
  CheckpointConfig config_;
  FileSystem* fs_;
};

// Restores a verified checkpoint (model strict both ways: every tensor present with the same
// shape, no extra ones) and returns its state. Fails with one line naming file and tensor.
TrainState load_checkpoint(const std::filesystem::path& step_dir, const LoadTargets& targets);
// Reads state.json of a step directory (after verifying the directory).
TrainState read_checkpoint_state(const std::filesystem::path& step_dir);

// A step dir is returned as is (must verify); a checkpoints dir or a run dir (with
// checkpoints/) resolves to its latest valid step dir. Fails when there is none.
std::filesystem::path resolve_checkpoint(const std::filesystem::path& path);
// For the trainer's fresh start: fails, naming --resume, when RUN/checkpoints has checkpoints.
void ensure_fresh_start(const std::filesystem::path& run_dir);

}  // namespace covar
