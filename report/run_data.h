// What a run page shows, read from a run directory (DESIGN §7, trainer/run_dir.h). Reading is
// safe while the run is still writing: a last metrics line without its newline is a line being
// written and is left for the next refresh; any other bad line is an error naming file and line.
#pragma once

#include <nlohmann/json.hpp>

#include <cstdint>
#include <filesystem>
#include <map>
#include <string>
#include <vector>

namespace covar::report {

struct MetricsRow {
  int64_t step = 0;
  nlohmann::json record;  // the whole line
};

struct Resume {
  int64_t step = 0;  // the checkpoint's step the run continued from
  std::string line;  // the coordinator log line
};

struct Sample {
  std::filesystem::path png, mp4;
  std::string instruction;
  std::string mp4_codec;  // the clip's codec (mp4_codec below): "avc1" is H.264, which browsers play
};

struct RunData {
  std::filesystem::path root;
  std::string name;                                     // config `name`, else the directory name
  std::string config_text;                              // config.toml as written (empty if absent)
  int64_t planned_steps = 0;                            // sum of [[stages]] steps (0 if unknown)
  std::vector<std::pair<std::string, int64_t>> stages;  // planned: name, steps
  std::vector<MetricsRow> metrics;                      // sorted by step, one row per step (training steps)
  std::vector<MetricsRow> eval_lines;                   // metrics.jsonl lines with "eval": true (success), by step
  std::vector<Resume> resumes;
  std::vector<nlohmann::json> evals;  // eval/step-*.json sorted by step
  int64_t samples_step = -1;          // the latest step with sample pictures
  std::vector<Sample> samples;        // its samples, by episode
  bool finished = false;              // every planned stage has its stages/<name>/
  // RUN/build-mismatches.jsonl: workers admitted with another build (--accept-build-mismatch),
  // one line each ("worker 2 (host): commit a vs b"); the bitwise guarantee is void.
  std::vector<std::string> build_mismatches;
};

// Throws covar::Error: missing directory, no metrics.jsonl, a malformed line (file:line).
RunData load_run(const std::filesystem::path& run_dir);

// "resumed from .../step-00000005 (step 5)" or "resumed ... at step 5" lines of a coordinator log.
std::vector<Resume> parse_resumes(const std::string& log_text);

std::string read_text(const std::filesystem::path& p);

// The codec of an MP4 file's first sample description (the fourcc in its `stsd` box: "avc1" for
// H.264, "mp4v" for MPEG-4 part 2), or "" when it has none (not an MP4, or still being written).
std::string mp4_codec(const std::string& bytes);

}  // namespace covar::report
