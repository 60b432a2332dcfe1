// The run directory (DESIGN §7):
//   RUN/config.toml     the fully resolved config
//   RUN/metrics.jsonl   one JSON object per logged step, and one per evaluation ("eval": true,
//                       after its step's line); on resume, lines past the checkpoint's step are
//                       dropped, never duplicated
//   RUN/checkpoints/    step-XXXXXXXX/ … and latest
//   RUN/stages/NAME/    the final weights of each finished stage (a checkpoint directory)
//   RUN/samples/        generated clips with trajectory overlays
//   RUN/eval/           success-rate and video-metric tables
//   RUN/logs/           coordinator and worker logs
//   RUN/data/           the generated simulator dataset (when [data] path is empty)
//   RUN/join.json       run id and join token for `covar worker --join RUN` (mode 0600)
//   RUN/config-changes.jsonl  keys a `--resume --accept-config-change` changed (docs/checkpoints.md §6)
#pragma once

#include <nlohmann/json.hpp>

#include <cstdint>
#include <filesystem>
#include <set>
#include <string>
#include <utility>

#include "core/file_io.h"

namespace covar {

struct RunDir {
  std::filesystem::path root;
  std::filesystem::path config() const { return root / "config.toml"; }
  std::filesystem::path metrics() const { return root / "metrics.jsonl"; }
  std::filesystem::path checkpoints() const { return root / "checkpoints"; }
  std::filesystem::path stages() const { return root / "stages"; }
  std::filesystem::path samples() const { return root / "samples"; }
  std::filesystem::path eval() const { return root / "eval"; }
  std::filesystem::path logs() const { return root / "logs"; }
  std::filesystem::path data() const { return root / "data"; }
  std::filesystem::path join() const { return root / "join.json"; }
  void create() const;  // the sub-directories
};

// Appends one JSON object per line; opening drops every line whose "step" is above keep_step
// (the resumed checkpoint's step), so a resumed run never duplicates steps. Evaluation lines
// ("eval": true) at or below keep_step are kept; the end-of-stage evaluation a resume from that
// stage's last checkpoint runs again (same weights, same numbers) is not appended a second time.
class MetricsLog {
 public:
  MetricsLog(const std::filesystem::path& path, int64_t keep_step);
  void append(const nlohmann::json& record);
  // An evaluation's line; false (nothing written) when that step and stage already have one.
  bool append_eval(const nlohmann::json& record);

 private:
  AppendFile out_;
  std::set<std::pair<int64_t, std::string>> evals_;  // (step, stage) of the evaluation lines
};

}  // namespace covar
