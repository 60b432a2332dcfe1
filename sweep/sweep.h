// The sweep driver: `covar sweep SWEEP.toml [--parallel P] [--resume] [--run-dir DIR]`.
// Each trial is a full `covar train` subprocess in SWEEP_DIR/trial-IDX-HASH/; the driver records
// trials.jsonl, summary.csv and best.toml (format and layout: docs/sweeps.md).
#pragma once

#include <toml++/toml.h>
#include <nlohmann/json.hpp>

#include <cstdint>
#include <filesystem>
#include <optional>
#include <string>
#include <vector>

#include "sweep/search.h"

namespace covar::sweep {

struct PruneConfig {
  bool enabled = false;
  std::vector<int64_t> at_steps;  // global steps at which a trial is compared with the median
  int min_trials = 2;             // done trials needed at a step before anything is pruned
};

// [[variants]]: a named set of config keys, e.g. name = "resnet",
// set = { model.coupling = "bridge", model.action_head = "resnet" }. The variants are one more
// grid dimension, the slowest, recorded in each trial's params as "variant" = NAME.
struct Variant {
  std::string name;
  std::vector<std::pair<std::string, nlohmann::json>> set;  // dotted key -> value, in file order
};
inline constexpr const char* kVariantKey = "variant";

struct SweepConfig {
  std::string file;                    // the sweep file as given
  std::string name;                    // default: the file's stem
  std::string base_config;             // resolved against the sweep file's folder
  std::vector<std::string> overrides;  // fixed key=value for every trial
  std::vector<Param> params;
  std::vector<Variant> variants;  // grid only
  // Trials that differ only in this swept key are replicates of one variant: variants.md and
  // the sweep page show mean ± sd over them (docs/sweeps.md, "Variants and replicates").
  std::string replicate_key = "seed";
  std::string method = "grid";  // grid | random | nlopt
  std::string algorithm = "LN_SBPLX";
  int trials = 0;                 // budget; 0 with grid = every combination
  std::string objective;          // eval:FIELD.PATH | metric:FIELD
  std::string mode = "minimize";  // minimize | maximize
  int metric_window = 1;          // metric: the mean of the last this many logged values
  std::string metric_stage;       // metric: only lines of this stage ("" = any)
  int workers = 0;                // `covar train --workers`
  int threads = 1;                // `covar train --threads`
  bool eval = true;               // false passes --no-eval (objective must be a metric:)
  uint64_t seed = 1;
  std::optional<double> failure_penalty;  // nlopt: the value a failed trial reports
  PruneConfig prune;
};

// Parses and validates a sweep file; throws covar::Error with one line (FILE:LINE:COL: key ...).
SweepConfig load_sweep_config(const std::string& path);

// Sets a dotted key in a run config table. `stages.NAME.k` / `stages.INDEX.k` address one entry
// of [[stages]] by its name or index, `stages.*.k` every entry.
void set_config_key(toml::table& root, const std::string& key, const nlohmann::json& value);

struct TrialRecord {
  int trial = 0;
  Point params = Point::object();
  std::optional<double> objective;
  std::string status;  // done | failed | pruned
  std::string error;
  std::string run_dir;  // relative to the sweep directory
  double seconds = 0;
  nlohmann::ordered_json intermediate = nlohmann::ordered_json::object();  // "step": value
  nlohmann::ordered_json to_json() const;
  // Ordered: params keep the sweep's key order (the recorded params are compared as text).
  static TrialRecord from_json(const nlohmann::ordered_json& j);
};

struct SweepOptions {
  std::string sweep_file;
  std::string run_dir;  // "" = runs/NAME
  int parallel = 1;
  bool resume = false;
  bool dry_run = false;      // list the trials (configs checked), run nothing, write nothing
  std::string covar_binary;  // the binary that runs `covar train` (this one)
};

// Runs (or continues) a sweep. Returns the exit code: 0 finished, 130 interrupted.
int run_sweep(const SweepOptions& options);

// The grid and random trials' params in trial order (empty for nlopt, whose points come from
// the search): the variants (slowest) times the grid, capped at `trials`.
std::vector<Point> listed_points(const SweepConfig& c);

// "trial-007-1a2b3c4d"
std::string trial_name(int trial, const Point& params);

}  // namespace covar::sweep
