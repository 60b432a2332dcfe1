// Success by variant over a sweep's replicates (docs/sweeps.md, "Variants and replicates"): the
// trials are grouped by every swept key except the replicate key (default `seed`), and each
// group shows the mean and standard deviation over its trials of the success rates in their
// final eval/latest.json — per phrasing set (training, held-out), with and without refinement,
// per task group and overall. The sweep driver writes it as SWEEP/variants.md and .json; the
// sweep page shows the same numbers.
#pragma once

#include <nlohmann/json.hpp>

#include <cstdint>
#include <filesystem>
#include <limits>
#include <map>
#include <optional>
#include <string>
#include <vector>

namespace covar::report {

struct TrialRef {
  int64_t trial = 0;
  nlohmann::ordered_json params = nlohmann::ordered_json::object();  // swept key -> value, sweep order
  std::string status;                                                // only "done" trials count
  std::optional<double> objective;
  std::filesystem::path run_dir;  // its eval/latest.json is read
};

// The one order of a sweep's trials (summary.csv, best.toml, the sweep page): done trials with
// an objective, best first (`maximize` or not; ties by index), then pruned ones, then the rest
// (failed, running), each group by index. True when a ranks before b.
struct TrialRank {
  const std::string& status;
  const std::optional<double>& objective;
  int64_t index;
};
bool ranks_before(const TrialRank& a, const TrialRank& b, bool maximize);

struct MeanSd {
  int n = 0;
  double mean = std::numeric_limits<double>::quiet_NaN();
  double sd = std::numeric_limits<double>::quiet_NaN();  // sample (n - 1); NaN when n < 2
  std::vector<double> values;                            // in trial order
};
MeanSd mean_sd(const std::vector<double>& values);

struct VariantStats {
  std::string label;  // the swept values without the replicate key: "bridge", "a=1, b=x"
  nlohmann::ordered_json params = nlohmann::ordered_json::object();
  std::vector<int64_t> trials;                     // done trials, in trial order
  std::vector<nlohmann::ordered_json> replicates;  // their replicate key's values ("–" when unswept)
  int without_eval = 0;                            // done trials without a readable eval/latest.json
  MeanSd objective;
  // column ("success.train", "success.held_out", "success_refined.train", ...) -> task group
  // ("drawer", ..., "all") -> rate statistics over the trials that have it
  std::map<std::string, std::map<std::string, MeanSd>> success;
};

struct VariantSummary {
  std::string replicate_key;
  std::string objective;               // the sweep's objective, e.g. eval:success.train.all.rate
  std::vector<std::string> columns;    // the success columns present, in report order
  std::vector<std::string> groups;     // task groups (sorted), then "all"
  std::vector<VariantStats> variants;  // in order of their first trial
  bool has_success() const { return !columns.empty(); }
  nlohmann::ordered_json to_json() const;
  std::string markdown() const;
};

// "success.train" -> "training phrasings", "success_refined.held_out" -> "refined, held-out phrasings".
std::string column_label(const std::string& column);

VariantSummary summarize_variants(const std::vector<TrialRef>& trials, const std::string& replicate_key,
                                  const std::string& objective = "objective");

}  // namespace covar::report
