#include "report/variants.h"

#include <fmt/format.h>

#include <algorithm>
#include <cmath>
#include <fstream>
#include <sstream>

namespace covar::report {

namespace fs = std::filesystem;
using nlohmann::json;
using nlohmann::ordered_json;

namespace {

// Report order of the success columns: each phrasing set, then each again refined.
constexpr const char* kColumns[] = {"success.train", "success.held_out", "success_refined.train",
                                    "success_refined.held_out"};

std::string value_text(const ordered_json& v) {
  return v.is_string() ? v.get<std::string>() : v.dump();
}

// eval/latest.json of a run, or null when it is missing or unreadable.
json read_eval(const fs::path& run_dir) {
  std::ifstream in(run_dir / "eval" / "latest.json");
  if (!in) return nullptr;
  std::stringstream s;
  s << in.rdbuf();
  json j = json::parse(s.str(), nullptr, false);
  return j.is_discarded() || !j.is_object() ? json(nullptr) : j;
}

ordered_json stat_json(const MeanSd& s) {
  auto num = [](double v) { return std::isfinite(v) ? ordered_json(v) : ordered_json(nullptr); };
  return ordered_json{{"n", s.n}, {"mean", num(s.mean)}, {"sd", num(s.sd)}, {"values", s.values}};
}

// "62.5 ± 4.1" (percent); "62.5 ± –" for one trial; "–" for none.
std::string percent_cell(const MeanSd& s) {
  if (s.n == 0) return "–";
  return std::isfinite(s.sd) ? fmt::format("{:.1f} ± {:.1f}", 100 * s.mean, 100 * s.sd)
                             : fmt::format("{:.1f} ± –", 100 * s.mean);
}

}  // namespace

bool ranks_before(const TrialRank& a, const TrialRank& b, bool maximize) {
  auto group = [](const TrialRank& t) { return t.status == "done" && t.objective ? 0 : t.status == "pruned" ? 1 : 2; };
  if (group(a) != group(b)) return group(a) < group(b);
  if (group(a) == 0 && *a.objective != *b.objective)
    return maximize ? *a.objective > *b.objective : *a.objective < *b.objective;
  return a.index < b.index;
}

MeanSd mean_sd(const std::vector<double>& values) {
  MeanSd s;
  s.values = values;
  s.n = int(values.size());
  if (s.n == 0) return s;
  double sum = 0;
  for (double v : values) sum += v;
  s.mean = sum / s.n;
  if (s.n >= 2) {
    double ss = 0;
    for (double v : values) ss += (v - s.mean) * (v - s.mean);
    s.sd = std::sqrt(ss / (s.n - 1));
  }
  return s;
}

std::string column_label(const std::string& column) {
  const size_t dot = column.find('.');
  const std::string kind = column.substr(0, dot), set = dot == std::string::npos ? "" : column.substr(dot + 1);
  const std::string phrasings = set == "train" ? "training phrasings" : set == "held_out" ? "held-out phrasings" : set;
  return kind == "success_refined" ? "refined, " + phrasings : phrasings;
}

VariantSummary summarize_variants(const std::vector<TrialRef>& trials_in, const std::string& replicate_key,
                                  const std::string& objective) {
  VariantSummary out;
  out.replicate_key = replicate_key;
  out.objective = objective;
  std::vector<const TrialRef*> trials;
  for (const auto& t : trials_in)
    if (t.status == "done") trials.push_back(&t);
  std::stable_sort(trials.begin(), trials.end(),
                   [](const TrialRef* a, const TrialRef* b) { return a->trial < b->trial; });

  struct Acc {
    std::vector<double> objective;
    std::map<std::string, std::map<std::string, std::vector<double>>> success;
  };
  std::vector<Acc> acc;
  std::map<std::string, size_t> index;  // the group's params (dumped) -> variant
  std::vector<std::string> groups;
  bool column_seen[std::size(kColumns)] = {};
  for (const TrialRef* t : trials) {
    ordered_json key = ordered_json::object();
    for (const auto& [k, v] : t->params.items())
      if (k != replicate_key) key[k] = v;
    const std::string id = key.dump();
    auto [it, fresh] = index.emplace(id, out.variants.size());
    if (fresh) {
      VariantStats v;
      v.params = key;
      if (key.size() == 1) {
        v.label = value_text(key.begin().value());
      } else if (key.empty()) {
        v.label = "all trials";
      } else {
        for (const auto& [k, x] : key.items()) v.label += (v.label.empty() ? "" : ", ") + k + "=" + value_text(x);
      }
      out.variants.push_back(std::move(v));
      acc.emplace_back();
    }
    VariantStats& v = out.variants[it->second];
    Acc& a = acc[it->second];
    v.trials.push_back(t->trial);
    v.replicates.push_back(t->params.contains(replicate_key) ? t->params[replicate_key] : ordered_json("–"));
    if (t->objective) a.objective.push_back(*t->objective);
    const json e = read_eval(t->run_dir);
    if (e.is_null()) {
      ++v.without_eval;
      continue;
    }
    for (size_t c = 0; c < std::size(kColumns); ++c) {
      const std::string col = kColumns[c];
      const std::string kind = col.substr(0, col.find('.')), set = col.substr(col.find('.') + 1);
      if (!e.contains(kind) || !e[kind].is_object() || !e[kind].contains(set) || !e[kind][set].is_object()) continue;
      for (const auto& [g, cell] : e[kind][set].items()) {
        if (!cell.is_object() || !cell.contains("rate") || !cell["rate"].is_number()) continue;
        a.success[col][g].push_back(cell["rate"].get<double>());
        column_seen[c] = true;
        if (g != "all" && std::find(groups.begin(), groups.end(), g) == groups.end()) groups.push_back(g);
      }
    }
  }
  for (size_t c = 0; c < std::size(kColumns); ++c)
    if (column_seen[c]) out.columns.push_back(kColumns[c]);
  std::sort(groups.begin(), groups.end());
  groups.push_back("all");
  out.groups = out.columns.empty() ? std::vector<std::string>{} : groups;
  for (size_t i = 0; i < out.variants.size(); ++i) {
    out.variants[i].objective = mean_sd(acc[i].objective);
    for (const auto& [col, by_group] : acc[i].success)
      for (const auto& [g, values] : by_group) out.variants[i].success[col][g] = mean_sd(values);
  }
  return out;
}

ordered_json VariantSummary::to_json() const {
  ordered_json j = {{"replicate_key", replicate_key},
                    {"objective", objective},
                    {"columns", columns},
                    {"groups", groups},
                    {"variants", ordered_json::array()}};
  for (const auto& v : variants) {
    ordered_json x = {{"label", v.label},
                      {"params", v.params},
                      {"trials", v.trials},
                      {"replicates", v.replicates},
                      {"without_eval", v.without_eval},
                      {"objective", stat_json(v.objective)}};
    ordered_json s = ordered_json::object();
    for (const auto& col : columns) {
      ordered_json c = ordered_json::object();
      if (v.success.count(col))
        for (const auto& g : groups)
          if (v.success.at(col).count(g)) c[g] = stat_json(v.success.at(col).at(g));
      s[col] = c;
    }
    x["success"] = s;
    j["variants"].push_back(x);
  }
  return j;
}

std::string VariantSummary::markdown() const {
  std::string o = fmt::format("# Success by variant: mean ± sd over `{}`\n\n", replicate_key);
  o += fmt::format(
      "Trials grouped by every swept key except `{}`. Each cell: the mean ± sample standard deviation (n − 1) of the "
      "success rate, in percent, over the group's finished trials (their final `eval/latest.json`); `–` where not "
      "measured, or the sd of a single trial.\n\n",
      replicate_key);
  auto stat = [](const VariantStats& v, const std::string& col, const std::string& g) {
    const auto c = v.success.find(col);
    if (c == v.success.end()) return MeanSd{};
    const auto s = c->second.find(g);
    return s == c->second.end() ? MeanSd{} : s->second;
  };
  o += fmt::format("| variant | {} | n | {} |", replicate_key, objective);
  for (const auto& col : columns) o += fmt::format(" {} |", column_label(col));
  o += "\n|---|---|---|---|";
  for (size_t i = 0; i < columns.size(); ++i) o += "---|";
  o += "\n";
  for (const auto& v : variants) {
    std::string reps;
    for (const auto& r : v.replicates) reps += (reps.empty() ? "" : ", ") + value_text(r);
    const int n = int(v.trials.size()) - v.without_eval;
    o += fmt::format("| {} | {} | {}{} | ", v.label, reps, n,
                     v.without_eval ? fmt::format(" (+{} without eval)", v.without_eval) : "");
    const MeanSd& ob = v.objective;
    o += ob.n == 0              ? "–"
         : std::isfinite(ob.sd) ? fmt::format("{:.4g} ± {:.2g}", ob.mean, ob.sd)
                                : fmt::format("{:.4g} ± –", ob.mean);
    o += " |";
    for (const auto& col : columns) o += fmt::format(" {} |", percent_cell(stat(v, col, "all")));
    o += "\n";
  }
  for (const auto& col : columns) {
    o += fmt::format("\n## {}, by task group (%)\n\n| variant | n |", column_label(col));
    for (const auto& g : groups) o += fmt::format(" {} |", g);
    o += "\n|---|---|";
    for (size_t i = 0; i < groups.size(); ++i) o += "---|";
    o += "\n";
    for (const auto& v : variants) {
      o += fmt::format("| {} | {} |", v.label, stat(v, col, "all").n);
      for (const auto& g : groups) o += fmt::format(" {} |", percent_cell(stat(v, col, g)));
      o += "\n";
    }
  }
  return o;
}

}  // namespace covar::report
