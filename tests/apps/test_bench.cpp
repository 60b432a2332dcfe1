// covar bench (issue 9): the figures it prints are the figures it measured, consistent with each
// other and with `covar plan`'s FLOP count; --workers adds a real distributed run's split;
// bad input is one clear line and a non-zero exit. Speed itself is not asserted here.
#include <cstdio>
#include <filesystem>
#include <map>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "model/plan.h"
#include "testing/process.h"
#include "trainer/run_config.h"

namespace {

namespace fs = std::filesystem;
using covar::testing::read_file;
using nlohmann::json;

const std::string kCovar = COVAR_BINARY;
const std::string kTiny = std::string(COVAR_SOURCE_DIR) + "/configs/tiny.toml";

std::string read(const fs::path& p) {
  return read_file(p);
}

// Runs covar with args (stdout and stderr to out) and waits for it by PID.
int covar(const std::vector<std::string>& args, const fs::path& out) {
  const pid_t pid = covar::testing::spawn_process(kCovar, args, out);
  return pid < 0 ? -1 : covar::testing::wait_process(pid, 300, "covar bench");
}

class Bench : public ::testing::Test {
 protected:
  void SetUp() override {
    covar::testing::become_subreaper();  // the bench's `covar train` workers would come here
    dir_ = fs::temp_directory_path() / ("covar-test-bench-" + std::to_string(::getpid()) + "-" +
                                        ::testing::UnitTest::GetInstance()->current_test_info()->name());
    fs::remove_all(dir_);
    fs::create_directories(dir_);
  }
  void TearDown() override {
    covar::testing::reap_children();  // expects none left
    fs::remove_all(dir_);
  }
  fs::path dir_;
};

void expect_stats(const json& s, int n) {
  ASSERT_TRUE(s.is_object()) << s;
  EXPECT_EQ(s["n"].get<int>(), n);
  EXPECT_GT(s["min"].get<double>(), 0.0);
  EXPECT_LE(s["min"].get<double>(), s["median"].get<double>());
  EXPECT_LE(s["median"].get<double>(), s["max"].get<double>());
}

TEST_F(Bench, TinyFiguresAreConsistentWithEachOtherAndWithThePlan) {
  const fs::path out = dir_ / "bench.json";
  ASSERT_EQ(covar({"bench", kTiny, "--batch", "4", "--steps", "10", "--sample-steps", "3", "--sample-runs", "2",
                   "--gemm-size", "256", "--json", out.string()},
                  dir_ / "log.txt"),
            0)
      << read(dir_ / "log.txt");
  const std::string log = read(dir_ / "log.txt");
  for (const char* line :
       {"GEMM peak 256³", "train step (10 steps)", "sampling 3 steps, B=1 (2 runs)", "peak resident memory"})
    EXPECT_NE(log.find(line), std::string::npos) << line << "\n" << log;
  const json j = json::parse(read(out));
  EXPECT_EQ(j["batch"].get<int>(), 4);
  EXPECT_EQ(j["threads"].get<int>(), 1);
  expect_stats(j["gemm_peak_gflops"], 7);
  expect_stats(j["train_step_s"], 10);
  expect_stats(j["sample_s"], 2);
  // The FLOP count is the plan's, per sample times the batch.
  const covar::RunConfig rc = covar::load_run_config(kTiny, {}, false);
  const covar::ModelPlan plan = covar::plan_model(rc.model, nullptr);
  EXPECT_DOUBLE_EQ(j["train_flops_per_step"].get<double>(), plan.train_flops_per_sample * 4);
  EXPECT_EQ(j["params"].get<int64_t>(), plan.total_params);
  const double median = j["train_step_s"]["median"].get<double>();
  EXPECT_NEAR(j["samples_per_s"].get<double>(), 4 / median, 1e-9 * (4 / median));
  const double gflops = j["gflops"].get<double>();
  EXPECT_NEAR(gflops, plan.train_flops_per_sample * 4 / median / 1e9, 1e-9 * gflops);
  EXPECT_NEAR(j["peak_share"].get<double>(), gflops / j["gemm_peak_gflops"]["median"].get<double>(), 1e-12);
  // The three limits and the step's share of each (issue 17 item 3).
  expect_stats(j["fma_peak_gflops"], 21);
  // The FMA peak is the fastest run (a disturbed run is only slower).
  const double fma = j["fma_peak_gflops"]["max"].get<double>();
  EXPECT_NEAR(j["shares"]["fma"].get<double>(), gflops / fma, 1e-12);
  EXPECT_NEAR(j["shares"]["gemm"].get<double>(), j["peak_share"].get<double>(), 1e-12);
  // No product runs faster than the FMA units: covar's GEMM and the step stay below it (10%
  // for the noise of separate measurements).
  EXPECT_LT(j["gemm_peak_gflops"]["median"].get<double>(), 1.1 * fma);
  EXPECT_LT(gflops, fma);
  const std::string isa = j["fma_isa"].get<std::string>();
  EXPECT_TRUE(isa == "AVX-512" || isa == "AVX2+FMA" || isa == "scalar") << isa;
  if (j["library_sgemm_gflops"].is_null()) {
    EXPECT_TRUE(j["shares"]["library_sgemm"].is_null());
    EXPECT_FALSE(j["library_sgemm_note"].get<std::string>().empty());
  } else {
    expect_stats(j["library_sgemm_gflops"], 7);
    const double lib = j["library_sgemm_gflops"]["median"].get<double>();
    EXPECT_NEAR(j["shares"]["library_sgemm"].get<double>(), gflops / lib, 1e-12);
    EXPECT_LT(lib, 1.1 * fma);
    EXPECT_TRUE(fs::exists(j["library_sgemm"].get<std::string>()));
    EXPECT_NE(log.find("library SGEMM 256³"), std::string::npos) << log;
  }
  EXPECT_NE(log.find("FMA peak ("), std::string::npos) << log;
  EXPECT_GT(j["peak_rss_mib"].get<double>(), 1.0);
  // The timed steps reuse their buffers: a handful of allocations in 10 steps at most (counted
  // by covar-bench's operator new, which `covar bench` runs).
  EXPECT_GE(j["allocations_per_step"].get<double>(), 0.0);
  EXPECT_LT(j["allocations_per_step"].get<double>(), 2.0);
  EXPECT_GE(j["page_faults_per_step"].get<double>(), 0.0);
  EXPECT_FALSE(j.contains("distributed"));
}

TEST_F(Bench, WorkersAddTheSplitOfARealDistributedRun) {
  const fs::path out = dir_ / "bench.json", tmp = dir_ / "tmp";
  fs::create_directories(tmp);
  ::setenv("TMPDIR", tmp.c_str(), 1);  // where the bench puts its temporary run
  ASSERT_EQ(covar({"bench", kTiny, "--batch", "4", "--steps", "10", "--skip-sample", "--gemm-size", "128", "--workers",
                   "2", "--json", out.string()},
                  dir_ / "log.txt"),
            0)
      << read(dir_ / "log.txt");
  const json j = json::parse(read(out));
  EXPECT_FALSE(j.contains("sample_s"));
  ASSERT_TRUE(j.contains("distributed")) << j;
  const json& d = j["distributed"];
  EXPECT_EQ(d["workers"].get<int>(), 2);
  const int steps = d["steps"].get<int>();
  EXPECT_EQ(steps, 8);  // tiny: 10 logged steps, the first 2 left out
  expect_stats(d["step_s"], steps);
  for (const char* k : {"compute_s", "transfer_s", "aggregate_s", "optimizer_s"}) {
    ASSERT_TRUE(d.contains(k)) << k;
    EXPECT_EQ(d[k]["n"].get<int>(), steps) << k;
    EXPECT_GE(d[k]["min"].get<double>(), 0.0) << k;
    EXPECT_LE(d[k]["median"].get<double>(), d["step_s"]["max"].get<double>()) << k;
  }
  EXPECT_GT(d["compute_s"]["median"].get<double>(), 0.0);
  EXPECT_NEAR(d["samples_per_s"].get<double>(), 4 / d["step_s"]["median"].get<double>(),
              1e-9 * d["samples_per_s"].get<double>());
  // The temporary run directory is gone.
  ::unsetenv("TMPDIR");
  EXPECT_TRUE(fs::is_empty(tmp));
}

TEST_F(Bench, BadInputIsOneClearLineAndNonZero) {
  const fs::path missing = dir_ / "nope.toml";
  EXPECT_NE(covar({"bench", missing.string(), "--json", (dir_ / "x.json").string()}, dir_ / "a.txt"), 0);
  const std::string a = read(dir_ / "a.txt");
  EXPECT_NE(a.find("nope.toml"), std::string::npos) << a;
  EXPECT_FALSE(fs::exists(dir_ / "x.json"));
  EXPECT_NE(covar({"bench", kTiny, "--steps", "5"}, dir_ / "b.txt"), 0);  // fewer than 10 timed steps
  EXPECT_NE(read(dir_ / "b.txt").find("--steps"), std::string::npos) << read(dir_ / "b.txt");
  EXPECT_NE(covar({"bench", kTiny, "--steps", "10", "--skip-sample", "model.depht=2"}, dir_ / "c.txt"), 0);
  EXPECT_NE(read(dir_ / "c.txt").find("depht"), std::string::npos) << read(dir_ / "c.txt");
}

}  // namespace

// The allocation counter replaces the global operator new; it is linked into covar-bench only,
// so a training or worker process (the covar binary) allocates through the C++ runtime's own.
TEST(BenchBinary, OnlyCovarBenchCarriesTheAllocationCounter) {
  auto defines_counter = [](const std::string& binary) {
    const std::string cmd = "nm --defined-only -C '" + binary + "' 2>&1";
    FILE* p = ::popen(cmd.c_str(), "r");
    EXPECT_NE(p, nullptr);
    std::string out;
    char buf[4096];
    while (size_t n = std::fread(buf, 1, sizeof buf, p)) out.append(buf, n);
    EXPECT_EQ(::pclose(p), 0) << out.substr(0, 200);
    EXPECT_GT(out.size(), 1000u);  // a real symbol table
    return out.find("covar::cxx_allocations()") != std::string::npos;
  };
  const std::string covar_bin = COVAR_BINARY;
  const std::string bench_bin = covar_bin.substr(0, covar_bin.rfind('/') + 1) + "covar-bench";
  EXPECT_FALSE(defines_counter(covar_bin));
  EXPECT_TRUE(defines_counter(bench_bin));
}

namespace {
// "    coordinator: 36.7 MB out, 18.4 MB in" of `covar plan`'s block for one reduction.
std::string coordinator_in(const std::string& out, const std::string& mode) {
  const size_t at = out.find("train.reduce = \"" + mode + "\"");
  if (at == std::string::npos) return {};
  const size_t c = out.find("coordinator: ", at), in = out.find(" in\n", c);
  const size_t comma = out.rfind(", ", in);
  return out.substr(comma + 2, in - comma - 2);
}

// issue 18 item 6: `covar plan --workers N` gives bytes per node for both reductions; with the
// workers' chain the coordinator takes one gradient whatever N, otherwise one per shard.
TEST_F(Bench, PlanTrafficPerNodeForBothReductions) {
  std::map<int, std::pair<std::string, std::string>> in;
  for (int n : {1, 2, 3}) {
    const fs::path out = dir_ / ("plan" + std::to_string(n) + ".txt");
    ASSERT_EQ(covar({"plan", kTiny, "--workers", std::to_string(n)}, out), 0) << read(out);
    const std::string text = read(out);
    in[n] = {coordinator_in(text, "workers"), coordinator_in(text, "coordinator")};
    EXPECT_FALSE(in[n].first.empty()) << text;
    EXPECT_FALSE(in[n].second.empty()) << text;
    EXPECT_NE(text.find("\"workers\" (this config)"), std::string::npos) << text;  // the default
  }
  EXPECT_EQ(in[1].first, in[3].first);    // one gradient, whatever the worker count
  EXPECT_EQ(in[1].second, in[3].second);  // one per shard, whatever the worker count
  EXPECT_NE(in[1].first, in[1].second);   // tiny.toml has 4 shards
}

}  // namespace

namespace {
// The chain's "projected step: ... = 0.340 s" of `covar plan`.
double projected_chain_step(const std::string& out) {
  const size_t at = out.find("projected step:", out.find("train.reduce = \"workers\""));
  const size_t eq = out.find("= ", out.find(" s at ", at));
  return at == std::string::npos || eq == std::string::npos ? -1.0 : std::stod(out.substr(eq + 2));
}

// issue 18 item 7: `covar plan --link GBIT/S,MS` projects the step from a link's rate and delay.
TEST_F(Bench, PlanLinkProjectsFromRateAndDelay) {
  std::map<std::string, double> step;
  for (const char* link : {"10,0", "1,0", "1,5"}) {
    const fs::path out = dir_ / "plan.txt";
    ASSERT_EQ(covar({"plan", kTiny, "--workers", "2", "--link", link}, out), 0) << read(out);
    step[link] = projected_chain_step(read(out));
    EXPECT_GT(step[link], 0.0) << read(out);
  }
  EXPECT_LT(step["10,0"], step["1,0"]);                 // a slower link
  EXPECT_NEAR(step["1,5"] - step["1,0"], 0.015, 1e-3);  // 3 delays of 5 ms: out, one hop, back
  const fs::path bad = dir_ / "bad.txt";
  EXPECT_NE(covar({"plan", kTiny, "--workers", "2", "--link", "1x"}, bad), 0);
  const std::string err = read(bad);
  EXPECT_NE(err.find("--link '1x' must be GBIT/S,MS"), std::string::npos) << err;
  EXPECT_EQ(std::count(err.begin(), err.end(), '\n'), 1) << err;
}
}  // namespace
