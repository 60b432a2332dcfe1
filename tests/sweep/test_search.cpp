// Search strategies on their own: grid enumeration, seeded random sampling, the log/int
// transforms, each NLopt algorithm on analytic functions; sweep-file validation and config keys.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <set>

#include "core/error.h"
#include "sweep/search.h"
#include "sweep/sweep.h"

namespace covar::sweep {
namespace {
namespace fs = std::filesystem;

Param choice(std::string key, std::vector<nlohmann::json> v) {
  Param p;
  p.key = std::move(key);
  p.type = ParamType::kChoice;
  p.values = std::move(v);
  return p;
}
Param range(std::string key, ParamType t, double lo, double hi, int grid = 0) {
  Param p;
  p.key = std::move(key);
  p.type = t;
  p.low = lo;
  p.high = hi;
  p.grid_points = grid;
  return p;
}

TEST(Grid, EnumeratesEveryCombinationFirstParamSlowest) {
  const auto pts = grid_points({choice("model.kind", {"a", "b"}), range("train.shards", ParamType::kInt, 1, 3)});
  ASSERT_EQ(pts.size(), 6u);
  EXPECT_EQ(pts[0].dump(), R"({"model.kind":"a","train.shards":1})");
  EXPECT_EQ(pts[2].dump(), R"({"model.kind":"a","train.shards":3})");
  EXPECT_EQ(pts[3].dump(), R"({"model.kind":"b","train.shards":1})");
  EXPECT_EQ(pts[5].dump(), R"({"model.kind":"b","train.shards":3})");
}

TEST(Grid, ContinuousRangesUseGridPointsLinearOrGeometric) {
  const auto lin = grid_points({range("x", ParamType::kUniform, 0.0, 1.0, 5)});
  ASSERT_EQ(lin.size(), 5u);
  EXPECT_DOUBLE_EQ(lin[1]["x"].get<double>(), 0.25);
  const auto geo = grid_points({range("lr", ParamType::kLogUniform, 1e-4, 1e-2, 3)});
  ASSERT_EQ(geo.size(), 3u);
  EXPECT_EQ(geo[0]["lr"].get<double>(), 1e-4);  // exact ends
  EXPECT_NEAR(geo[1]["lr"].get<double>(), 1e-3, 1e-15);
  EXPECT_EQ(geo[2]["lr"].get<double>(), 1e-2);
  Param explicit_values = range("lr", ParamType::kLogUniform, 1e-4, 1e-2);
  explicit_values.values = {1e-4, 5e-3};
  EXPECT_EQ(grid_points({explicit_values}).size(), 2u);
}

TEST(Random, SameSeedSameTrialsWithinBounds) {
  const std::vector<Param> ps = {range("lr", ParamType::kLogUniform, 1e-5, 1e-1),
                                 range("w", ParamType::kUniform, -1.0, 2.0), range("n", ParamType::kInt, 2, 5),
                                 choice("c", {"x", "y", "z"})};
  std::set<int64_t> ints;
  std::set<std::string> choices;
  int below_1e3 = 0;
  const int n = 4000;
  for (int t = 0; t < n; ++t) {
    const Point a = random_point(ps, 7, t), b = random_point(ps, 7, t);
    EXPECT_EQ(a.dump(), b.dump());
    const double lr = a["lr"].get<double>(), w = a["w"].get<double>();
    EXPECT_GE(lr, 1e-5);
    EXPECT_LE(lr, 1e-1);
    EXPECT_GE(w, -1.0);
    EXPECT_LE(w, 2.0);
    ASSERT_TRUE(a["n"].is_number_integer());
    ints.insert(a["n"].get<int64_t>());
    choices.insert(a["c"].get<std::string>());
    below_1e3 += lr < 1e-3;
  }
  EXPECT_EQ(ints, (std::set<int64_t>{2, 3, 4, 5}));
  EXPECT_EQ(choices.size(), 3u);
  // log-uniform: half of the log range [1e-5, 1e-1] lies below 1e-3 (uniform would give 1%).
  EXPECT_NEAR(below_1e3 / double(n), 0.5, 0.03);
  EXPECT_NE(random_point(ps, 7, 0).dump(), random_point(ps, 8, 0).dump());
  EXPECT_NE(random_point(ps, 7, 0).dump(), random_point(ps, 7, 1).dump());
}

TEST(Transforms, LogSpaceAndIntRounding) {
  const Param lr = range("lr", ParamType::kLogUniform, 1e-4, 1e-2);
  EXPECT_DOUBLE_EQ(to_search(lr, 1e-3), std::log(1e-3));
  EXPECT_NEAR(from_search(lr, std::log(3e-3)), 3e-3, 1e-15);
  EXPECT_EQ(from_search(lr, std::log(1.0)), 1e-2);  // clamped
  const Param n = range("n", ParamType::kInt, 1, 4);
  EXPECT_EQ(from_search(n, 2.49), 2);
  EXPECT_EQ(from_search(n, 2.51), 3);
  EXPECT_EQ(from_search(n, 9.0), 4);
  const Space s({lr, n});
  EXPECT_EQ(s.lower()[0], std::log(1e-4));
  EXPECT_LT(s.lower()[1], 1.0);  // every integer owns a cell of width 1
  EXPECT_GT(s.upper()[1], 4.0);
  const Point p = s.to_point({std::log(2e-3), 3.3});
  EXPECT_NEAR(p["lr"].get<double>(), 2e-3, 1e-15);
  ASSERT_TRUE(p["n"].is_number_integer());
  EXPECT_EQ(p["n"].get<int64_t>(), 3);
  EXPECT_NEAR(s.to_x(p)[0], std::log(2e-3), 1e-12);
  EXPECT_THROW(Space({choice("c", {1, 2})}), Error);
}

struct Case {
  std::string algorithm;
  int budget;
  double tol;
};

void PrintTo(const Case& c, std::ostream* os) {
  *os << c.algorithm;
}

class NloptFinds : public ::testing::TestWithParam<Case> {};

TEST_P(NloptFinds, ShiftedQuadraticMinimumWithinBudget) {
  const Case c = GetParam();
  int calls = 0;
  const auto r = nlopt_minimize(c.algorithm, {-2, -2}, {2, 2}, c.budget, 1, [&](const std::vector<double>& x) {
    ++calls;
    return (x[0] - 0.37) * (x[0] - 0.37) + 4 * (x[1] + 0.81) * (x[1] + 0.81) + 1.5;
  });
  EXPECT_LE(calls, c.budget);
  EXPECT_NEAR(r.x[0], 0.37, c.tol) << c.algorithm;
  EXPECT_NEAR(r.x[1], -0.81, c.tol) << c.algorithm;
  EXPECT_NEAR(r.f, 1.5, c.tol * c.tol * 5) << c.algorithm;
}

TEST_P(NloptFinds, RosenbrockMinimumWithinBudget) {
  const Case c = GetParam();
  int calls = 0;
  const auto r =
      nlopt_minimize(c.algorithm, {-1.5, -0.5}, {1.5, 2.0}, 10 * c.budget, 1, [&](const std::vector<double>& x) {
        ++calls;
        const double a = 1 - x[0], b = x[1] - x[0] * x[0];
        return a * a + 100 * b * b;
      });
  EXPECT_LE(calls, 10 * c.budget);
  EXPECT_NEAR(r.x[0], 1.0, 10 * c.tol) << c.algorithm;
  EXPECT_NEAR(r.x[1], 1.0, 20 * c.tol) << c.algorithm;
}

INSTANTIATE_TEST_SUITE_P(Algorithms, NloptFinds,
                         ::testing::Values(Case{"LN_SBPLX", 150, 1e-3}, Case{"LN_BOBYQA", 60, 1e-3},
                                           Case{"GN_DIRECT_L", 300, 1e-2}, Case{"LN_NELDERMEAD", 200, 1e-3}),
                         [](const auto& info) { return info.param.algorithm; });

TEST(Nlopt, StopSearchEndsEarlyAndUnknownAlgorithmFails) {
  int calls = 0;
  const auto r = nlopt_minimize("LN_SBPLX", {0}, {1}, 100, 1, [&](const std::vector<double>& x) -> double {
    if (++calls == 3) throw StopSearch{};
    return x[0];
  });
  EXPECT_EQ(calls, 3);
  EXPECT_EQ(r.status, "forced_stop");
  EXPECT_THROW(nlopt_minimize("LN_NOPE", {0}, {1}, 5, 1, [](const std::vector<double>&) { return 0.0; }), Error);
}

TEST(ConfigKey, StagesByNameIndexOrAll) {
  toml::table t = toml::parse(R"(
[train]
shards = 4
[[stages]]
name = "video_pretrain"
[[stages]]
name = "cotrain"
[stages.optim]
lr = 1e-3
)");
  set_config_key(t, "stages.cotrain.optim.lr", 3e-3);
  EXPECT_EQ(t["stages"][1]["optim"]["lr"].value<double>(), 3e-3);
  set_config_key(t, "stages.0.schedule.warmup_steps", 5);
  EXPECT_EQ(t["stages"][0]["schedule"]["warmup_steps"].value<int64_t>(), 5);
  set_config_key(t, "stages.*.optim.weight_decay", 0.1);
  EXPECT_EQ(t["stages"][0]["optim"]["weight_decay"].value<double>(), 0.1);
  EXPECT_EQ(t["stages"][1]["optim"]["weight_decay"].value<double>(), 0.1);
  set_config_key(t, "train.shards", 2);
  EXPECT_EQ(t["train"]["shards"].value<int64_t>(), 2);
  set_config_key(t, "model.kind", "x");
  EXPECT_EQ(t["model"]["kind"].value<std::string>(), "x");
  EXPECT_THROW(set_config_key(t, "stages.refine.optim.lr", 1.0), Error);
  EXPECT_THROW(set_config_key(t, "train.shards.x", 1.0), Error);
}

TEST(TrialName, IndexAndShortHashOfParams) {
  Point p = Point::object();
  p["lr"] = 1e-3;
  const std::string a = trial_name(7, p);
  EXPECT_EQ(a.rfind("trial-007-", 0), 0u);
  EXPECT_EQ(a.size(), std::string("trial-007-").size() + 8);
  p["lr"] = 2e-3;
  EXPECT_NE(trial_name(7, p).substr(10), a.substr(10));
}

// Bad sweep files: each fails with one line naming the file, line and key.
TEST(SweepFile, BadFilesFailWithOneLine) {
  const fs::path dir = fs::temp_directory_path() / ("covar-sweep-bad-" + std::to_string(::getpid()));
  fs::create_directories(dir);
  { std::ofstream(dir / "base.toml") << "name = \"b\"\n"; }
  const std::string head = "base_config = \"base.toml\"\nobjective = \"eval:psnr\"\n";
  const std::string lr = "[[params]]\nkey = \"optim.lr\"\ntype = \"log_uniform\"\nlow = 1e-4\nhigh = 1e-2\n";
  const std::vector<std::pair<std::string, std::string>> cases = {
      {head + "method = \"grid\"\n" + lr, "grid_points"},
      {head + "method = \"random\"\n" + lr, "needs trials"},
      {head + "method = \"rnd\"\ntrials = 2\n" + lr, "method"},
      {head + "method = \"nlopt\"\nalgorithm = \"LN_FOO\"\ntrials = 3\n" + lr, "unknown NLopt algorithm"},
      {head + "method = \"nlopt\"\nalgorithm = \"LN_BOBYQA\"\ntrials = 3\n" + lr, "at least 2"},
      {head + "method = \"nlopt\"\ntrials = 3\n[[params]]\nkey = \"a\"\ntype = \"choice\"\nvalues = [1, 2]\n",
       "not choice"},
      {head +
           "method = \"random\"\ntrials = 2\n[[params]]\nkey = \"a\"\ntype = \"log_uniform\"\nlow = 0.0\nhigh = 1.0\n",
       "low > 0"},
      {head + "method = \"random\"\ntrials = 2\n[[params]]\nkey = \"a\"\ntype = \"uniform\"\nlow = 2.0\nhigh = 1.0\n",
       "below low"},
      {head + "method = \"random\"\ntrials = 2\n[[params]]\nkey = \"a\"\ntype = \"int\"\nlow = 1\nhigh = 3\nvalues = "
              "[7]\n",
       "outside"},
      {head + "method = \"random\"\ntrials = 2\ntrails = 3\n" + lr, "did you mean 'trials'"},
      {head + "method = \"random\"\ntrials = 2\n[[params]]\nkey = \"a\"\ntype = \"uniform\"\nlow = 0.0\nhigh = "
              "1.0\nhihg = 2.0\n",
       "unknown key"},
      {"base_config = \"nope.toml\"\nobjective = \"eval:psnr\"\n" + lr, "does not exist"},
      {"base_config = \"base.toml\"\nobjective = \"psnr\"\n" + lr, "expected eval:FIELD"},
      {head + "eval = false\nmethod = \"random\"\ntrials = 2\n" + lr, "needs the evaluation"},
      {head + "method = \"random\"\ntrials = 2\n" + lr + "[prune]\nat_steps = [3]\n", "pruning compares"},
      {head + "method = \"random\"\ntrials = 2\n", "at least one [[params]]"},
      // Issue 16: the sweep's directory is runs/NAME: one safe path component.
      {head + "name = \"../../tmp/x\"\nmethod = \"random\"\ntrials = 2\n" + lr,
       "key 'name': '../../tmp/x' must be one path component"},
      {head + "name = \"..\"\nmethod = \"random\"\ntrials = 2\n" + lr, "key 'name': '..' is not a directory name"},
      {head + "name = \"a b\"\nmethod = \"random\"\ntrials = 2\n" + lr, "key 'name': 'a b' must be one path component"},
  };
  for (const auto& [text, expect] : cases) {
    const fs::path f = dir / "s.toml";
    { std::ofstream(f) << text; }
    try {
      load_sweep_config(f.string());
      ADD_FAILURE() << "accepted:\n" << text;
    } catch (const Error& e) {
      const std::string m = e.what();
      EXPECT_NE(m.find(expect), std::string::npos) << m;
      EXPECT_NE(m.find(f.string()), std::string::npos) << m;
      EXPECT_EQ(m.find('\n'), std::string::npos) << m;
    }
  }
  fs::remove_all(dir);
}

}  // namespace
}  // namespace covar::sweep
