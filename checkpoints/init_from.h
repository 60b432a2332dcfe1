// init.from: load weights only (no optimizer, no step) from another run's checkpoint or any
// safetensors file, through a name map, strict by default.
//
//   [init]
//   from = "runs/pretrain"      # a .safetensors file, a step dir, a checkpoints dir or a run dir
//   weights = "model"           # model | ema: which file of a checkpoint to take
//   strict = true               # missing tensor or wrong shape -> error (unless allow-listed)
//   allow_missing = ["action.*", "bridge.*"]   # globs: new tensors, left as initialised
//   [[init.rename]]             # source-name prefix rewrites, first match wins, applied to
//   from = "blocks."            # every source name; unmatched names stay as they are
//   to = "video.blocks."
//
// Freezing what was loaded is the optimizer's job: [[optim.groups]] pattern = "video.*"
// frozen = true (or frozen_until_step = N, or lr_mult).
#pragma once

#include <filesystem>
#include <string>
#include <vector>

#include "model/arena.h"

namespace covar {

class ConfigNode;

struct RenameRule {
  std::string from, to;
};

struct InitFromConfig {
  std::string from;  // empty: no init.from
  std::string weights = "model";
  bool strict = true;
  std::vector<std::string> allow_missing;
  std::vector<RenameRule> rename;
};

void read_config(const ConfigNode& n, InitFromConfig& c);

// Source name -> target name by the first rule whose `from` is a prefix.
std::string apply_rename(const std::vector<RenameRule>& rules, const std::string& name);

struct InitReport {
  std::string source;                   // the file read
  size_t loaded = 0;                    // tensors copied
  std::vector<std::string> kept;        // target tensors left as initialised (allow-listed)
  std::vector<std::string> unexpected;  // source tensors (mapped names) the model does not have
};

// An init.from config (strict, no renames) for the weights a consumer of a trained model takes
// from `from` (a step, checkpoints or run directory): its EMA (ema.safetensors) when `prefer_ema`
// and the resolved checkpoint has one, else model.safetensors. `from` names that file (the
// checkpoint is verified here) and `weights` says which it is.
InitFromConfig inference_weights(const std::filesystem::path& from, bool prefer_ema);

// Loads into model.params(). Errors name the tensor with expected and actual shape. Unexpected
// source tensors are listed in one warning line.
InitReport init_from(const InitFromConfig& c, ParamArena<float>& model);

}  // namespace covar
