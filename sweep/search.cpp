#include "sweep/search.h"

#include <nlopt.hpp>

#include <algorithm>
#include <cmath>
#include <map>

#include "core/error.h"
#include "core/rng.h"

namespace covar::sweep {
namespace {

// The explicit grid of one parameter.
std::vector<nlohmann::json> axis(const Param& p) {
  if (!p.values.empty()) return p.values;
  std::vector<nlohmann::json> out;
  switch (p.type) {
    case ParamType::kChoice:
      break;
    case ParamType::kInt:
      for (int64_t v = static_cast<int64_t>(p.low); v <= static_cast<int64_t>(p.high); ++v) out.push_back(v);
      break;
    case ParamType::kUniform:
    case ParamType::kLogUniform: {
      const int n = p.grid_points;
      COVAR_ASSERT(n >= 1, "param '{}' has no grid", p.key);
      for (int i = 0; i < n; ++i) {
        const double t = n == 1 ? 0.5 : static_cast<double>(i) / (n - 1);
        if (p.type == ParamType::kUniform) {
          out.push_back(p.low + t * (p.high - p.low));
        } else {
          out.push_back(std::exp(std::log(p.low) + t * (std::log(p.high) - std::log(p.low))));
        }
      }
      // Exact ends, so a grid over [1e-4, 1e-2] names 1e-4 and 1e-2, not exp(log(...)).
      if (n > 1) {
        out.front() = p.low;
        out.back() = p.high;
      }
      break;
    }
  }
  return out;
}

const std::map<std::string, nlopt::algorithm>& algorithms() {
  static const std::map<std::string, nlopt::algorithm> m = {
      {"LN_SBPLX", nlopt::LN_SBPLX},           {"LN_BOBYQA", nlopt::LN_BOBYQA},     {"LN_COBYLA", nlopt::LN_COBYLA},
      {"LN_NELDERMEAD", nlopt::LN_NELDERMEAD}, {"GN_DIRECT_L", nlopt::GN_DIRECT_L}, {"GN_DIRECT", nlopt::GN_DIRECT},
      {"GN_CRS2_LM", nlopt::GN_CRS2_LM},       {"GN_ISRES", nlopt::GN_ISRES},
  };
  return m;
}

}  // namespace

std::vector<Point> grid_points(const std::vector<Param>& params) {
  std::vector<std::vector<nlohmann::json>> axes;
  for (const auto& p : params) axes.push_back(axis(p));
  std::vector<Point> out;
  if (params.empty()) return out;
  std::vector<size_t> idx(params.size(), 0);
  for (;;) {
    Point pt = Point::object();
    for (size_t j = 0; j < params.size(); ++j) pt[params[j].key] = axes[j][idx[j]];
    out.push_back(std::move(pt));
    // Odometer, last parameter fastest.
    size_t j = params.size();
    while (j > 0) {
      --j;
      if (++idx[j] < axes[j].size()) break;
      idx[j] = 0;
      if (j == 0) return out;
    }
  }
}

Point random_point(const std::vector<Param>& params, uint64_t seed, uint64_t trial) {
  // Stage word 0x5eee keeps sweep draws apart from every other kSplit use of the same seed.
  const CounterRng rng(seed, RngStream::kSplit, 0x5eee, trial, 0);
  Point pt = Point::object();
  for (size_t j = 0; j < params.size(); ++j) {
    const Param& p = params[j];
    const double u = rng.uniform(j);
    switch (p.type) {
      case ParamType::kChoice:
        pt[p.key] = p.values[rng.below(j, p.values.size())];
        break;
      case ParamType::kInt: {
        const auto lo = static_cast<int64_t>(p.low), hi = static_cast<int64_t>(p.high);
        pt[p.key] = lo + static_cast<int64_t>(rng.below(j, static_cast<uint64_t>(hi - lo + 1)));
        break;
      }
      case ParamType::kUniform:
        pt[p.key] = p.low + u * (p.high - p.low);
        break;
      case ParamType::kLogUniform:
        pt[p.key] = std::exp(std::log(p.low) + u * (std::log(p.high) - std::log(p.low)));
        break;
    }
  }
  return pt;
}

double to_search(const Param& p, double value) {
  return p.type == ParamType::kLogUniform ? std::log(value) : value;
}

double from_search(const Param& p, double x) {
  switch (p.type) {
    case ParamType::kLogUniform:
      return std::clamp(std::exp(x), p.low, p.high);
    case ParamType::kInt:
      return std::clamp(std::round(x), p.low, p.high);
    default:
      return std::clamp(x, p.low, p.high);
  }
}

Space::Space(std::vector<Param> p) : params(std::move(p)) {
  for (const auto& q : params)
    if (q.type == ParamType::kChoice)
      fail("param '{}': method 'nlopt' searches uniform, log_uniform and int params, not choice", q.key);
}

std::vector<double> Space::lower() const {
  std::vector<double> v;
  for (const auto& p : params) v.push_back(p.type == ParamType::kInt ? p.low - 0.5 : to_search(p, p.low));
  return v;
}

std::vector<double> Space::upper() const {
  std::vector<double> v;
  // An int's cell [k-0.5, k+0.5) gives every integer the same share of the search interval.
  for (const auto& p : params) v.push_back(p.type == ParamType::kInt ? p.high + 0.4999 : to_search(p, p.high));
  return v;
}

std::vector<double> Space::center() const {
  std::vector<double> lo = lower(), hi = upper(), c;
  for (size_t i = 0; i < lo.size(); ++i) c.push_back(0.5 * (lo[i] + hi[i]));
  return c;
}

Point Space::to_point(const std::vector<double>& x) const {
  Point pt = Point::object();
  for (size_t j = 0; j < params.size(); ++j) {
    const double v = from_search(params[j], x[j]);
    if (params[j].type == ParamType::kInt) {
      pt[params[j].key] = static_cast<int64_t>(v);
    } else {
      pt[params[j].key] = v;
    }
  }
  return pt;
}

std::vector<double> Space::to_x(const Point& pt) const {
  std::vector<double> x;
  for (const auto& p : params) x.push_back(to_search(p, pt.at(p.key).get<double>()));
  return x;
}

bool nlopt_algorithm_known(const std::string& name) {
  return algorithms().count(name) > 0;
}

std::vector<std::string> nlopt_algorithm_names() {
  std::vector<std::string> v;
  for (const auto& [k, a] : algorithms()) v.push_back(k);
  return v;
}

MinimizeResult nlopt_minimize(const std::string& algorithm, const std::vector<double>& lower,
                              const std::vector<double>& upper, int maxeval, uint64_t seed,
                              const std::function<double(const std::vector<double>&)>& f) {
  const auto it = algorithms().find(algorithm);
  if (it == algorithms().end()) fail("unknown NLopt algorithm '{}'", algorithm);
  const unsigned n = static_cast<unsigned>(lower.size());
  if (it->second == nlopt::LN_BOBYQA && n < 2) fail("LN_BOBYQA needs at least 2 parameters; use LN_SBPLX");
  nlopt::srand(seed);
  nlopt::opt opt(it->second, n);
  opt.set_lower_bounds(lower);
  opt.set_upper_bounds(upper);
  opt.set_maxeval(maxeval);
  MinimizeResult r;
  struct Ctx {
    const std::function<double(const std::vector<double>&)>* f;
    MinimizeResult* r;
  } ctx{&f, &r};
  opt.set_min_objective(
      [](unsigned, const double* x, double*, void* data) -> double {
        auto* c = static_cast<Ctx*>(data);
        const std::vector<double> v(x, x + c->r->x.size());
        ++c->r->evaluations;
        try {
          return (*c->f)(v);
        } catch (const StopSearch&) {
          throw nlopt::forced_stop();
        }
      },
      &ctx);
  std::vector<double> x(n);
  for (unsigned i = 0; i < n; ++i) x[i] = 0.5 * (lower[i] + upper[i]);
  r.x = x;
  double fx = 0;
  try {
    const nlopt::result res = opt.optimize(x, fx);
    r.status = std::to_string(static_cast<int>(res));
  } catch (const nlopt::forced_stop&) {
    r.status = "forced_stop";
  } catch (const nlopt::roundoff_limited&) {
    r.status = "roundoff_limited";
  }
  r.x = x;
  r.f = fx;
  return r;
}

}  // namespace covar::sweep
