// Search strategies for sweeps: the parameter space, grid enumeration, seeded random sampling
// and NLopt minimisation. Nothing here knows about runs, files or processes, so each strategy is
// tested on its own (tests/sweep/test_search.cpp). They live beside the driver rather than in
// optim/ because optim/ is the training optimiser library that model code links; search needs
// NLopt, which training never does (docs/sweeps.md).
#pragma once

#include <nlohmann/json.hpp>

#include <cstdint>
#include <functional>
#include <string>
#include <vector>

namespace covar::sweep {

enum class ParamType { kChoice, kUniform, kLogUniform, kInt };

struct Param {
  std::string key;  // dotted config key: optim.lr, stages.cotrain.optim.lr, stages.*.optim.lr
  ParamType type = ParamType::kUniform;
  std::vector<nlohmann::json> values;  // choice values; for grid also the explicit points
  double low = 0, high = 0;            // uniform, log_uniform, int (inclusive)
  int grid_points = 0;                 // grid over a continuous range: this many points
};

// One trial's parameter values, in sweep order: [{key, value}, ...] as an ordered JSON object.
using Point = nlohmann::ordered_json;

// Every combination, the first parameter varying slowest. A continuous parameter needs `values`
// or grid_points (linear for uniform, geometric for log_uniform); an int without values runs
// over low..high.
std::vector<Point> grid_points(const std::vector<Param>& params);

// Trial `trial` of a random search: a pure function of (seed, trial, parameter index).
Point random_point(const std::vector<Param>& params, uint64_t seed, uint64_t trial);

// The continuous space NLopt searches: log_uniform in log space, int rounded to the nearest
// integer. choice parameters are rejected (NLopt needs an ordered space).
struct Space {
  std::vector<Param> params;
  explicit Space(std::vector<Param> p);
  size_t dims() const { return params.size(); }
  std::vector<double> lower() const;
  std::vector<double> upper() const;
  std::vector<double> center() const;
  // Search coordinates -> parameter values (log undone, ints rounded and clamped).
  Point to_point(const std::vector<double>& x) const;
  // Parameter values -> search coordinates.
  std::vector<double> to_x(const Point& p) const;
};

double to_search(const Param& p, double value);
double from_search(const Param& p, double x);

// The NLopt algorithms a sweep may name (LN_SBPLX, LN_BOBYQA, LN_COBYLA, LN_NELDERMEAD,
// GN_DIRECT_L, GN_DIRECT, GN_CRS2_LM, GN_ISRES). Returns false for an unknown name.
bool nlopt_algorithm_known(const std::string& name);
std::vector<std::string> nlopt_algorithm_names();

struct MinimizeResult {
  std::vector<double> x;
  double f = 0;
  int evaluations = 0;
  std::string status;  // NLopt's result code, or "forced_stop"
};

// Minimises f over [lower, upper] with maxeval evaluations as the stop; starts at the centre.
// f may throw StopSearch to end early. Stochastic algorithms are seeded with seed.
struct StopSearch {};
MinimizeResult nlopt_minimize(const std::string& algorithm, const std::vector<double>& lower,
                              const std::vector<double>& upper, int maxeval, uint64_t seed,
                              const std::function<double(const std::vector<double>&)>& f);

}  // namespace covar::sweep
