// Parsing and validating sweep files (docs/sweeps.md).
#include <toml++/toml.h>

#include <cmath>
#include <filesystem>

#include "core/config.h"
#include "core/error.h"
#include "sweep/search.h"
#include "sweep/sweep.h"

namespace covar::sweep {
namespace {
namespace fs = std::filesystem;

nlohmann::json scalar_to_json(const ConfigNode& n, const std::string& key, const toml::node& v) {
  if (auto i = v.value_exact<int64_t>()) return *i;
  if (auto d = v.value_exact<double>()) return *d;
  if (auto s = v.value_exact<std::string>()) return *s;
  if (auto b = v.value_exact<bool>()) return *b;
  n.fail(key, "expected numbers, strings or booleans");
}

std::vector<nlohmann::json> read_values(const ConfigNode& n) {
  std::vector<nlohmann::json> out;
  n.allow("values");
  const toml::node* v = n.table()->get("values");
  if (!v) return out;
  const toml::array* a = v->as_array();
  if (!a) n.fail("values", "expected an array, e.g. values = [1e-3, 3e-3]");
  if (a->empty()) n.fail("values", "expected at least one value");
  for (const auto& e : *a) out.push_back(scalar_to_json(n, "values", e));
  return out;
}

Param read_param(const ConfigNode& n, const std::string& method) {
  Param p;
  n.require("key", p.key);
  if (p.key.empty() || p.key.front() == '.' || p.key.back() == '.' || p.key.find("..") != std::string::npos)
    n.fail("key", fmt::format("'{}' is not a dotted config key (e.g. stages.cotrain.optim.lr)", p.key));
  std::string type;
  if (!n.has("type")) n.fail("type", "missing; one of choice, uniform, log_uniform, int");
  n.read_choice("type", type, {"choice", "uniform", "log_uniform", "int"});
  p.type = type == "choice"        ? ParamType::kChoice
           : type == "uniform"     ? ParamType::kUniform
           : type == "log_uniform" ? ParamType::kLogUniform
                                   : ParamType::kInt;
  p.values = read_values(n);
  const bool has_low = n.has("low"), has_high = n.has("high");
  n.read("low", p.low);
  n.read("high", p.high);
  n.read_in_range("grid_points", p.grid_points, 1, 1000);
  if (p.type == ParamType::kChoice) {
    if (p.values.empty()) n.fail("values", "a choice param needs values = [...]");
    if (has_low || has_high) n.fail(has_low ? "low" : "high", "a choice param takes values, not low/high");
  } else {
    if (!has_low || !has_high) n.fail(has_low ? "high" : "low", fmt::format("a {} param needs low and high", type));
    if (!(p.low <= p.high)) n.fail("high", fmt::format("high ({}) is below low ({})", p.high, p.low));
    if (p.type == ParamType::kLogUniform && !(p.low > 0))
      n.fail("low", fmt::format("a log_uniform param needs low > 0, got {}", p.low));
    if (p.type == ParamType::kInt && (p.low != std::floor(p.low) || p.high != std::floor(p.high)))
      n.fail("low", "an int param needs integer low and high");
    for (const auto& v : p.values) {
      if (!v.is_number()) n.fail("values", fmt::format("a {} param's values must be numbers", type));
      const double d = v.get<double>();
      if (d < p.low || d > p.high) n.fail("values", fmt::format("value {} is outside [{}, {}]", d, p.low, p.high));
      if (p.type == ParamType::kInt && !v.is_number_integer())
        n.fail("values", "an int param's values must be integers");
    }
    if (method == "grid" && p.values.empty() && p.type != ParamType::kInt && p.grid_points == 0)
      n.fail("grid_points",
             fmt::format("method 'grid' needs values = [...] or grid_points = N for the {} param '{}'", type, p.key));
  }
  n.check_unknown();
  return p;
}

// A variant's `set` table, flattened to dotted keys: { model.coupling = "x" } and
// { "model.coupling" = "x" } are the same key.
void flatten_set(const ConfigNode& n, const toml::table& t, const std::string& prefix,
                 std::vector<std::pair<std::string, nlohmann::json>>& out) {
  for (const auto& [k, v] : t) {
    const std::string key = prefix.empty() ? std::string(k.str()) : prefix + "." + std::string(k.str());
    if (const toml::table* sub = v.as_table()) {
      flatten_set(n, *sub, key, out);
      continue;
    }
    out.emplace_back(key, scalar_to_json(n, "set", v));
  }
}

Variant read_variant(const ConfigNode& n) {
  Variant v;
  n.require("name", v.name);
  if (v.name.empty()) n.fail("name", "expected a non-empty variant name");
  const ConfigNode set = n.child("set");
  if (!set.present() || set.table()->empty())
    n.fail("set", "a variant needs set = { key = value, ... } (e.g. set = { model.coupling = \"self\" })");
  flatten_set(n, *set.table(), "", v.set);
  for (const auto& [k, val] : v.set)
    if (k.front() == '.' || k.back() == '.' || k.find("..") != std::string::npos)
      n.fail("set", fmt::format("'{}' is not a dotted config key", k));
  n.check_unknown();
  return v;
}

}  // namespace

SweepConfig load_sweep_config(const std::string& path) {
  toml::table t;
  try {
    t = toml::parse_file(path);
  } catch (const toml::parse_error& e) {
    fail("{}:{}:{}: {}", path, e.source().begin.line, e.source().begin.column, e.description());
  } catch (const std::exception& e) {
    fail("{}: cannot read the sweep file ({})", path, e.what());
  }
  const ConfigNode n(&t, "", path);
  SweepConfig c;
  c.file = path;
  c.name = fs::path(path).stem().string();
  n.read_path_component("name", c.name);  // runs/NAME
  if (const std::string why = path_component_problem(c.name); !why.empty())
    n.fail("name", fmt::format("{} (the sweep is named after its file when name is not set)", why));
  n.require("base_config", c.base_config);
  const fs::path base = fs::path(path).parent_path() / c.base_config;
  if (!fs::exists(base)) n.fail("base_config", fmt::format("'{}' does not exist", base.string()));
  c.base_config = base.lexically_normal().string();
  n.read("overrides", c.overrides);
  for (const auto& o : c.overrides)
    if (o.find('=') == std::string::npos || o.front() == '=')
      n.fail("overrides", fmt::format("'{}' is not key=value", o));
  n.read_choice("method", c.method, {"grid", "random", "nlopt"});
  n.read("algorithm", c.algorithm);
  if (n.has("algorithm") && c.method != "nlopt") n.fail("algorithm", "only method = \"nlopt\" takes an algorithm");
  if (!nlopt_algorithm_known(c.algorithm)) {
    std::string names;
    for (const auto& a : nlopt_algorithm_names()) names += (names.empty() ? "" : ", ") + a;
    n.fail("algorithm", fmt::format("unknown NLopt algorithm '{}' (one of {})", c.algorithm, names));
  }
  n.read_in_range("trials", c.trials, 0, 100000);
  if (c.method != "grid" && c.trials == 0)
    n.fail("trials", fmt::format("method '{}' needs trials = N (the budget)", c.method));
  n.require("objective", c.objective);
  const bool is_eval = c.objective.rfind("eval:", 0) == 0, is_metric = c.objective.rfind("metric:", 0) == 0;
  if ((!is_eval && !is_metric) || c.objective.find(':') + 1 == c.objective.size())
    n.fail("objective", fmt::format("'{}': expected eval:FIELD (e.g. eval:success.train.all.rate) or metric:FIELD "
                                    "(e.g. metric:loss)",
                                    c.objective));
  n.read_choice("mode", c.mode, {"minimize", "maximize"});
  n.read_in_range("metric_window", c.metric_window, 1, 1000000);
  n.read_choice("metric_stage", c.metric_stage, {"", "video_pretrain", "cotrain", "refine"});
  n.read_in_range("workers", c.workers, 0, 256);
  n.read_in_range("threads", c.threads, 1, 1024);
  n.read("eval", c.eval);
  if (!c.eval && is_eval)
    n.fail("eval", fmt::format("eval = false, but the objective '{}' needs the evaluation", c.objective));
  n.read("seed", c.seed);
  double penalty = 0;
  if (n.read("failure_penalty", penalty)) {
    if (!std::isfinite(penalty)) n.fail("failure_penalty", "expected a finite number");
    c.failure_penalty = penalty;
  }
  const auto ps = n.children("params");
  for (const auto& p : ps) {
    c.params.push_back(read_param(p, c.method));
    if (c.method == "nlopt" && c.params.back().type == ParamType::kChoice)
      p.fail("type", "method 'nlopt' searches uniform, log_uniform and int params, not choice");
    for (size_t i = 0; i + 1 < c.params.size(); ++i)
      if (c.params[i].key == c.params.back().key)
        p.fail("key", fmt::format("'{}' is swept twice", c.params.back().key));
  }
  for (const auto& v : n.children("variants")) {
    if (c.method != "grid") v.fail("name", fmt::format("[[variants]] need method = \"grid\" (got '{}')", c.method));
    c.variants.push_back(read_variant(v));
    for (size_t i = 0; i + 1 < c.variants.size(); ++i)
      if (c.variants[i].name == c.variants.back().name)
        v.fail("name", fmt::format("variant '{}' is given twice", c.variants.back().name));
  }
  if (c.params.empty() && c.variants.empty())
    n.fail("params", "a sweep needs at least one [[params]] table (or [[variants]])");
  if (!c.variants.empty())
    for (size_t i = 0; i < c.params.size(); ++i)
      if (c.params[i].key == kVariantKey)
        ps[i].fail("key", fmt::format("'{}' names the [[variants]] of this sweep; it cannot be a [[params]] key",
                                      kVariantKey));
  if (n.read("replicate_key", c.replicate_key)) {
    bool swept = false;
    for (const auto& p : c.params) swept |= p.key == c.replicate_key;
    if (!swept) n.fail("replicate_key", fmt::format("'{}' is not a [[params]] key of this sweep", c.replicate_key));
  }
  if (c.method == "nlopt" && c.algorithm == "LN_BOBYQA" && c.params.size() < 2)
    n.fail("algorithm", "LN_BOBYQA needs at least 2 params; use LN_SBPLX for one");
  const ConfigNode pr = n.child("prune");
  if (pr.present()) {
    c.prune.enabled = true;
    pr.read("enabled", c.prune.enabled);
    pr.read("at_steps", c.prune.at_steps);
    pr.read_in_range("min_trials", c.prune.min_trials, 1, 100000);
    pr.check_unknown();
    if (c.prune.enabled) {
      if (c.prune.at_steps.empty()) pr.fail("at_steps", "pruning needs at_steps = [N, ...] (global steps)");
      for (size_t i = 0; i < c.prune.at_steps.size(); ++i)
        if (c.prune.at_steps[i] <= 0 || (i > 0 && c.prune.at_steps[i] <= c.prune.at_steps[i - 1]))
          pr.fail("at_steps", "expected increasing positive steps");
      if (!is_metric)
        pr.fail("enabled", "pruning compares a metric: objective at its steps; eval: runs only at the end");
    }
  }
  n.check_unknown();
  return c;
}

}  // namespace covar::sweep
