// `covar sweep` end to end on tiny runs: the 3-trial sweep of configs/sweeps/tiny.toml; the same
// sweep SIGKILLed in the middle of a trial (a fault hook in the driver) and resumed ends with the
// same summary.csv; a multi-process trial (workers = 1) whose orphaned coordinator is stopped,
// then resumed from its checkpoint; NLopt resumed by replaying its recorded trials; median
// pruning. Every process is reaped by its PID; orphans come to this process (child subreaper).
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>
#include <nlohmann/json.hpp>

#include <algorithm>
#include <chrono>
#include <filesystem>
#include <fstream>
#include <map>
#include <sstream>
#include <thread>

#include "core/dir_lock.h"
#include "testing/process.h"

namespace {
namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

const std::string kCovar = COVAR_BINARY;
const std::string kSource = COVAR_SOURCE_DIR;
const std::string kTinySweep = kSource + "/configs/sweeps/tiny.toml";

std::string read(const fs::path& p) {
  return covar::testing::read_file(p);
}

pid_t spawn(const std::vector<std::string>& args, const fs::path& out, const std::vector<std::string>& env_add = {}) {
  return covar::testing::spawn_process(kCovar, args, out, env_add);
}

// Waits for pid (a child or an adopted orphan); kills it after the timeout. Exit code or 128+signal.
int wait_pid(pid_t pid, double timeout_s = 150) {
  return covar::testing::wait_process(pid, timeout_s);
}

int run(const std::vector<std::string>& args, const fs::path& out, const std::vector<std::string>& env = {}) {
  return wait_pid(spawn(args, out, env));
}

std::vector<nlohmann::json> jsonl(const fs::path& p) {
  std::vector<nlohmann::json> out;
  std::ifstream in(p);
  std::string line;
  while (std::getline(in, line))
    if (!line.empty()) out.push_back(nlohmann::json::parse(line));
  return out;
}

// The PID of the trial the fault hook left running (SWEEP/trial-*.pid).
pid_t orphan_pid(const fs::path& sweep_dir) {
  for (const auto& e : fs::directory_iterator(sweep_dir))
    if (e.path().extension() == ".pid") return std::stoi(read(e.path()));
  return -1;
}

class Sweep : public ::testing::Test {
 protected:
  static void SetUpTestSuite() { covar::testing::become_subreaper(); }
  void SetUp() override {
    dir_ = fs::temp_directory_path() /
           ("covar-test-sweep-" + std::string(::testing::UnitTest::GetInstance()->current_test_info()->name()) + "-" +
            std::to_string(::getpid()));
    fs::remove_all(dir_);
    fs::create_directories(dir_);
  }
  void TearDown() override {
    // Orphaned workers of a stopped coordinator exit when its lease expires; reap them by PID.
    covar::testing::reap_children();
    if (!HasFailure()) fs::remove_all(dir_);
  }
  // A sweep file in the test dir whose base is configs/tiny.toml.
  std::string sweep_file(const std::string& name, const std::string& body) {
    const fs::path p = dir_ / (name + ".toml");
    std::ofstream(p) << "base_config = \"" << kSource << "/configs/tiny.toml\"\n" << body;
    return p.string();
  }
  fs::path dir_;
};

TEST_F(Sweep, TinyKilledInTheMiddleOfATrialAndResumedEndsWithTheSameSummary) {
  const fs::path a = dir_ / "a", b = dir_ / "b";
  const auto t0 = Clock::now();
  ASSERT_EQ(run({"sweep", kTinySweep, "--run-dir", a.string()}, dir_ / "a.txt"), 0) << read(dir_ / "a.txt");
  const double seconds = std::chrono::duration<double>(Clock::now() - t0).count();
  std::printf("3-trial tiny sweep: %.1f s\n", seconds);
  const auto trials = jsonl(a / "trials.jsonl");
  ASSERT_EQ(trials.size(), 3u);
  for (const auto& t : trials) {
    EXPECT_EQ(t["status"], "done") << t.dump();
    EXPECT_TRUE(t["objective"].is_number()) << t.dump();
    EXPECT_TRUE(fs::exists(a / t["run_dir"].get<std::string>() / "eval" / "latest.json"));
    EXPECT_EQ(t["run_dir"].get<std::string>().rfind("trial-00" + std::to_string(t["trial"].get<int>()) + "-", 0), 0u);
  }
  EXPECT_EQ(trials[0]["params"]["stages.cotrain.optim.lr"], 3e-4);
  EXPECT_EQ(trials[2]["params"]["stages.cotrain.optim.lr"], 3e-3);
  const std::string summary = read(a / "summary.csv");
  std::printf("%s", summary.c_str());
  EXPECT_EQ(std::count(summary.begin(), summary.end(), '\n'), 4) << summary;
  EXPECT_EQ(summary.rfind("rank,trial,status,objective,stages.cotrain.optim.lr,run_dir\n1,", 0), 0u) << summary;
  // best.toml is a config `covar train` accepts, with the best trial's learning rate.
  ASSERT_TRUE(fs::exists(a / "best.toml"));
  ASSERT_EQ(run({"config", "show", (a / "best.toml").string()}, dir_ / "show.txt"), 0) << read(dir_ / "show.txt");
  // Re-running a finished sweep launches nothing and rewrites the same summary.
  ASSERT_EQ(run({"sweep", kTinySweep, "--run-dir", a.string()}, dir_ / "a2.txt"), 0) << read(dir_ / "a2.txt");
  EXPECT_NE(read(dir_ / "a2.txt").find("3 of 3 trials already recorded"), std::string::npos) << read(dir_ / "a2.txt");
  EXPECT_EQ(read(a / "summary.csv"), summary);

  // SIGKILL the sweep right after it launches trial 1; the trial carries on as an orphan of
  // this process and runs to its end, unrecorded.
  EXPECT_EQ(
      run({"sweep", kTinySweep, "--run-dir", b.string()}, dir_ / "b1.txt", {"COVAR_SWEEP_FAULT_KILL_AFTER_TRIALS=1"}),
      128 + SIGKILL)
      << read(dir_ / "b1.txt");
  EXPECT_EQ(jsonl(b / "trials.jsonl").size(), 1u);
  const pid_t orphan = orphan_pid(b);
  ASSERT_GT(orphan, 0);
  EXPECT_EQ(wait_pid(orphan), 0);
  ASSERT_EQ(run({"sweep", kTinySweep, "--run-dir", b.string(), "--resume"}, dir_ / "b2.txt"), 0)
      << read(dir_ / "b2.txt");
  EXPECT_NE(read(dir_ / "b2.txt").find("1 of 3 trials already recorded"), std::string::npos);
  EXPECT_EQ(read(b / "summary.csv"), summary);
  EXPECT_EQ(read(b / "best.toml"), read(a / "best.toml"));
}

TEST_F(Sweep, MultiProcessTrialStoppedMidRunResumesFromItsCheckpoint) {
  // Two trials of one worker process each; the sweep is SIGKILLed during trial 1 and its
  // orphaned coordinator gets SIGTERM (it checkpoints, stops its worker, exits 130). The resumed
  // sweep continues trial 1 from that checkpoint. Results match a sweep run at workers = 0:
  // the weights are bitwise the same for any worker count.
  const std::string head =
      "method = \"random\"\ntrials = 2\nseed = 5\nobjective = \"metric:loss\"\nmetric_window = 2\neval = false\n";
  const std::string params =
      "[[params]]\nkey = \"stages.*.optim.lr\"\ntype = \"log_uniform\"\nlow = 3e-4\nhigh = 3e-3\n";
  const std::string s0 = sweep_file("w0", head + "workers = 0\n" + params),
                    s1 = sweep_file("w1", head + "workers = 1\n" + params);
  ASSERT_EQ(run({"sweep", s0, "--run-dir", (dir_ / "w0").string()}, dir_ / "w0.txt"), 0) << read(dir_ / "w0.txt");
  EXPECT_EQ(run({"sweep", s1, "--run-dir", (dir_ / "w1").string()}, dir_ / "w1a.txt",
                {"COVAR_SWEEP_FAULT_KILL_AFTER_TRIALS=1"}),
            128 + SIGKILL)
      << read(dir_ / "w1a.txt");
  const pid_t orphan = orphan_pid(dir_ / "w1");
  ASSERT_GT(orphan, 0);
  // Let it reach a checkpoint (every 3 steps) so the resume has one to continue from.
  const auto deadline = Clock::now() + std::chrono::seconds(60);
  auto has_step = [&] {
    std::error_code ec;
    for (const auto& t : fs::directory_iterator(dir_ / "w1", ec))
      if (t.is_directory() && t.path().filename().string().rfind("trial-001-", 0) == 0)
        for (const auto& e : fs::directory_iterator(t.path() / "checkpoints", ec))
          if (e.path().filename().string().rfind("step-", 0) == 0) return true;
    return false;
  };
  while (!has_step() && Clock::now() < deadline) {
    int status;
    if (::waitpid(orphan, &status, WNOHANG) == orphan) FAIL() << "the trial ended before its first checkpoint";
    std::this_thread::sleep_for(std::chrono::milliseconds(20));  // polling for a file the child writes
  }
  ::kill(orphan, SIGTERM);
  const int rc = wait_pid(orphan);
  EXPECT_TRUE(rc == 130 || rc == 0) << rc;
  ASSERT_EQ(run({"sweep", s1, "--run-dir", (dir_ / "w1").string()}, dir_ / "w1b.txt"), 0) << read(dir_ / "w1b.txt");
  const auto t0 = jsonl(dir_ / "w0" / "trials.jsonl"), t1 = jsonl(dir_ / "w1" / "trials.jsonl");
  ASSERT_EQ(t0.size(), 2u);
  ASSERT_EQ(t1.size(), 2u);
  for (size_t i = 0; i < 2; ++i) {
    EXPECT_EQ(t1[i]["status"], "done");
    EXPECT_EQ(t1[i]["params"], t0[i]["params"]);
    EXPECT_EQ(t1[i]["objective"], t0[i]["objective"]) << "trial " << i;
  }
  EXPECT_EQ(read(dir_ / "w1" / "summary.csv"), read(dir_ / "w0" / "summary.csv"));
  EXPECT_TRUE(fs::exists(dir_ / "w1" / t1[1]["run_dir"].get<std::string>() / "logs" / "worker-0.log"));
}

TEST_F(Sweep, NloptKilledAndResumedReplaysItsRecordedTrials) {
  const std::string s =
      sweep_file("nl",
                 "method = \"nlopt\"\nalgorithm = \"LN_SBPLX\"\ntrials = 4\nobjective = \"metric:loss\"\neval = false\n"
                 "workers = 0\n"
                 "[[params]]\nkey = \"stages.cotrain.optim.lr\"\ntype = \"log_uniform\"\nlow = 1e-4\nhigh = 1e-2\n"
                 "[[params]]\nkey = \"stages.cotrain.schedule.warmup_steps\"\ntype = \"int\"\nlow = 0\nhigh = 2\n");
  ASSERT_EQ(run({"sweep", s, "--run-dir", (dir_ / "a").string()}, dir_ / "a.txt"), 0) << read(dir_ / "a.txt");
  EXPECT_EQ(
      run({"sweep", s, "--run-dir", (dir_ / "b").string()}, dir_ / "b1.txt", {"COVAR_SWEEP_FAULT_KILL_AFTER_TRIALS=2"}),
      128 + SIGKILL)
      << read(dir_ / "b1.txt");
  const pid_t orphan = orphan_pid(dir_ / "b");
  ASSERT_GT(orphan, 0);
  ::kill(orphan, SIGKILL);  // the harshest case: the trial dies with the sweep
  EXPECT_EQ(wait_pid(orphan), 128 + SIGKILL);
  ASSERT_EQ(run({"sweep", s, "--run-dir", (dir_ / "b").string(), "--resume"}, dir_ / "b2.txt"), 0)
      << read(dir_ / "b2.txt");
  const auto ta = jsonl(dir_ / "a" / "trials.jsonl"), tb = jsonl(dir_ / "b" / "trials.jsonl");
  ASSERT_EQ(ta.size(), tb.size());
  ASSERT_GE(ta.size(), 3u);
  for (size_t i = 0; i < ta.size(); ++i) {
    EXPECT_EQ(ta[i]["params"], tb[i]["params"]) << i;
    EXPECT_EQ(ta[i]["objective"], tb[i]["objective"]) << i;
    const double lr = ta[i]["params"]["stages.cotrain.optim.lr"].get<double>();
    EXPECT_GE(lr, 1e-4);
    EXPECT_LE(lr, 1e-2);
    EXPECT_TRUE(ta[i]["params"]["stages.cotrain.schedule.warmup_steps"].is_number_integer());
  }
  EXPECT_EQ(read(dir_ / "a" / "summary.csv"), read(dir_ / "b" / "summary.csv"));
  // The first point is the centre of the search box: lr = 1e-3 (the log-space centre), warmup 1.
  EXPECT_NEAR(ta[0]["params"]["stages.cotrain.optim.lr"].get<double>(), 1e-3, 1e-12);
  EXPECT_EQ(ta[0]["params"]["stages.cotrain.schedule.warmup_steps"], 1);
}

TEST_F(Sweep, MedianPruningStopsTrialsWorseThanTheMedianAndFailuresAreRecorded) {
  // Four learning rates, pruned at step 4 against the median of the finished trials.
  const std::string s =
      sweep_file("pr",
                 "method = \"grid\"\nobjective = \"metric:loss\"\neval = false\nworkers = 0\n"
                 "[[params]]\nkey = \"stages.*.optim.lr\"\ntype = \"choice\"\nvalues = [1e-3, 3e-3, 1e-5, 1e-6]\n"
                 "[prune]\nat_steps = [4]\nmin_trials = 2\n");
  ASSERT_EQ(run({"sweep", s, "--run-dir", (dir_ / "p").string()}, dir_ / "p.txt"), 0) << read(dir_ / "p.txt");
  const auto t = jsonl(dir_ / "p" / "trials.jsonl");
  ASSERT_EQ(t.size(), 4u) << read(dir_ / "p.txt");
  EXPECT_EQ(t[0]["status"], "done");
  EXPECT_EQ(t[1]["status"], "done");
  std::vector<double> done_at4;  // of the trials finished before each one (run one by one)
  for (size_t i = 0; i < 4; ++i) {
    const double v = t[i]["intermediate"]["4"].get<double>();
    std::vector<double> d = done_at4;
    std::sort(d.begin(), d.end());
    const bool prune =
        d.size() >= 2 && v > (d.size() % 2 ? d[d.size() / 2] : 0.5 * (d[d.size() / 2 - 1] + d[d.size() / 2]));
    EXPECT_EQ(t[i]["status"], prune ? "pruned" : "done") << t[i].dump();
    if (prune) {
      EXPECT_TRUE(t[i]["objective"].is_null());
    } else {
      done_at4.push_back(v);
    }
  }
  const std::string summary = read(dir_ / "p" / "summary.csv");
  EXPECT_NE(summary.find(",pruned,"), std::string::npos) << summary;
}

TEST_F(Sweep, BadSweepFileAndBadTrialConfigFailWithOneLine) {
  const std::string bad = sweep_file("bad",
                                     "method = \"random\"\ntrials = 2\nobjective = \"metric:loss\"\n"
                                     "[[params]]\nkey = \"train.global_bach\"\ntype = \"int\"\nlow = 2\nhigh = 4\n");
  EXPECT_EQ(run({"sweep", bad, "--run-dir", (dir_ / "bad").string()}, dir_ / "bad.txt"), 1);
  const std::string out = read(dir_ / "bad.txt");
  const size_t at = out.find("covar: ");
  ASSERT_NE(at, std::string::npos) << out;
  const std::string error = out.substr(at, out.find('\n', at) - at);                     // the one-line error
  EXPECT_NE(error.find("did you mean 'train.global_batch'"), std::string::npos) << out;  // the run config check
  EXPECT_EQ(out.find_first_not_of('\n', out.find('\n', at)), std::string::npos) << out;
  EXPECT_EQ(run({"sweep", kTinySweep, "--resume", "--run-dir", (dir_ / "none").string()}, dir_ / "none.txt"), 1);
  EXPECT_NE(read(dir_ / "none.txt").find("no sweep to resume"), std::string::npos) << read(dir_ / "none.txt");
  // A trial that fails at run time (its dataset does not exist) is recorded with its error.
  const std::string f = sweep_file("fail",
                                   "method = \"grid\"\nobjective = \"metric:loss\"\neval = false\n"
                                   "[[params]]\nkey = \"data.path\"\ntype = \"choice\"\n"
                                   "values = [\"/nonexistent/covar-data\"]\n");
  EXPECT_EQ(run({"sweep", f, "--run-dir", (dir_ / "fail").string()}, dir_ / "fail.txt"), 1) << read(dir_ / "fail.txt");
  const auto t = jsonl(dir_ / "fail" / "trials.jsonl");
  ASSERT_EQ(t.size(), 1u) << read(dir_ / "fail.txt");
  EXPECT_EQ(t[0]["status"], "failed");
  EXPECT_TRUE(t[0]["objective"].is_null());
  EXPECT_NE(t[0]["error"].get<std::string>().find("nonexistent"), std::string::npos) << t[0].dump();
  EXPECT_NE(read(dir_ / "fail.txt").find("no trial finished"), std::string::npos) << read(dir_ / "fail.txt");
}

// One sweep per directory: while another process holds SWEEP/lock (here this test, standing in
// for a running sweep), `covar sweep` on it exits 1 naming the holder and writes nothing.
TEST_F(Sweep, ASweepDirectoryInUseIsRefused) {
  const fs::path d = dir_ / "held";
  covar::DirLock held = covar::DirLock::acquire(d, "sweep directory");
  EXPECT_EQ(run({"sweep", kTinySweep, "--run-dir", d.string()}, dir_ / "held.txt"), 1) << read(dir_ / "held.txt");
  const std::string out = read(dir_ / "held.txt");
  EXPECT_NE(out.find("covar: sweep directory " + d.string() + " is in use by another covar process (pid " +
                     std::to_string(::getpid()) + " on host "),
            std::string::npos)
      << out;
  EXPECT_FALSE(fs::exists(d / "sweep.toml"));
  EXPECT_FALSE(fs::exists(d / "trials.jsonl"));
}

TEST_F(Sweep, VariantsTimesSeedsGiveMeanAndSdPerVariant) {
  // 2 variants x 2 seeds of tiny, two at a time; variants.json must hold, per variant, the mean
  // and sample sd over its two seeds of every success rate in the trials' eval/latest.json.
  const std::string s =
      sweep_file("vs",
                 "method = \"grid\"\nobjective = \"eval:success.train.all.rate\"\nmode = \"maximize\"\nworkers = 0\n"
                 "replicate_key = \"seed\"\n"
                 "[[variants]]\nname = \"bridge\"\nset = { model.coupling = \"bridge\" }\n"
                 "[[variants]]\nname = \"cross\"\n[variants.set]\n\"model.coupling\" = \"cross\"\n"
                 "[[params]]\nkey = \"seed\"\ntype = \"choice\"\nvalues = [1, 2]\n");
  const fs::path sd = dir_ / "vs";
  ASSERT_EQ(run({"sweep", s, "--run-dir", sd.string(), "--parallel", "2"}, dir_ / "vs.txt"), 0)
      << read(dir_ / "vs.txt");
  const auto trials = jsonl(sd / "trials.jsonl");
  ASSERT_EQ(trials.size(), 4u);
  std::map<int, nlohmann::json> by_trial;
  for (const auto& t : trials) by_trial[t["trial"].get<int>()] = t;
  const std::vector<std::pair<std::string, int>> expect = {{"bridge", 1}, {"bridge", 2}, {"cross", 1}, {"cross", 2}};
  for (int i = 0; i < 4; ++i) {
    const auto& t = by_trial.at(i);
    EXPECT_EQ(t["status"], "done") << t.dump();
    EXPECT_EQ(t["params"]["variant"], expect[size_t(i)].first);
    EXPECT_EQ(t["params"]["seed"], expect[size_t(i)].second);
    // The trial's config has the variant's key and the seed.
    const std::string cfg = read(sd / "configs" / (t["run_dir"].get<std::string>() + ".toml"));
    EXPECT_NE(cfg.find("coupling = \"" + expect[size_t(i)].first + "\""), std::string::npos) << cfg;
    EXPECT_NE(cfg.find("\nseed = " + std::to_string(expect[size_t(i)].second) + "\n"), std::string::npos) << cfg;
  }
  EXPECT_TRUE(fs::exists(sd / "variants.md"));
  // Tiny runs barely succeed, so give each trial's eval/latest.json distinct rates (a function
  // of trial and cell) and re-run the finished sweep, which launches nothing and summarises the
  // files again: the numbers below are then checked on rates that differ between seeds.
  for (int i = 0; i < 4; ++i) {
    const fs::path p = sd / by_trial.at(i)["run_dir"].get<std::string>() / "eval" / "latest.json";
    auto ev = nlohmann::json::parse(read(p));
    int k = 0;
    for (const char* kind : {"success", "success_refined"})
      for (auto& [set, table] : ev[kind].items())
        for (auto& [g, c] : table.items()) c["rate"] = double((i * 5 + k++) % 7) / 6.0;
    std::ofstream(p) << ev.dump(2);
  }
  ASSERT_EQ(run({"sweep", s, "--run-dir", sd.string()}, dir_ / "vs2.txt"), 0) << read(dir_ / "vs2.txt");
  EXPECT_NE(read(dir_ / "vs2.txt").find("4 of 4 trials already recorded"), std::string::npos) << read(dir_ / "vs2.txt");
  int spread = 0;  // cells whose two seeds differ
  const auto vs = nlohmann::json::parse(read(sd / "variants.json"));
  EXPECT_EQ(vs["replicate_key"], "seed");
  ASSERT_EQ(vs["variants"].size(), 2u);
  const std::vector<std::string> columns = {"success.train", "success.held_out", "success_refined.train",
                                            "success_refined.held_out"};
  EXPECT_EQ(vs["columns"], columns);
  EXPECT_EQ(vs["groups"], (std::vector<std::string>{"cabinet", "drawer", "light", "pick", "push", "all"}));
  for (int v = 0; v < 2; ++v) {
    const auto& row = vs["variants"][size_t(v)];
    EXPECT_EQ(row["label"], v == 0 ? "bridge" : "cross");
    EXPECT_EQ(row["trials"], (std::vector<int>{2 * v, 2 * v + 1}));
    EXPECT_EQ(row["replicates"], (std::vector<int>{1, 2}));
    std::vector<nlohmann::json> evals;
    for (int k = 0; k < 2; ++k)
      evals.push_back(nlohmann::json::parse(
          read(sd / by_trial.at(2 * v + k)["run_dir"].get<std::string>() / "eval" / "latest.json")));
    for (const auto& col : columns) {
      const std::string kind = col.substr(0, col.find('.')), set = col.substr(col.find('.') + 1);
      for (const auto& g : vs["groups"]) {
        const double a = evals[0][kind][set][g.get<std::string>()]["rate"].get<double>(),
                     b = evals[1][kind][set][g.get<std::string>()]["rate"].get<double>();
        const auto& st = row["success"][col][g.get<std::string>()];
        ASSERT_TRUE(st.is_object()) << col << " " << g;
        EXPECT_EQ(st["n"], 2);
        EXPECT_EQ(st["values"], (std::vector<double>{a, b})) << col << " " << g;
        EXPECT_DOUBLE_EQ(st["mean"].get<double>(), (a + b) / 2) << col << " " << g;
        EXPECT_NEAR(st["sd"].get<double>(), std::abs(a - b) / std::sqrt(2.0), 1e-12)
            << col << " " << g;  // sample sd of two
        spread += a != b;
      }
    }
    EXPECT_DOUBLE_EQ(
        row["objective"]["mean"].get<double>(),
        (by_trial.at(2 * v)["objective"].get<double>() + by_trial.at(2 * v + 1)["objective"].get<double>()) / 2);
  }
  EXPECT_GT(spread, 20);
  const std::string md = read(sd / "variants.md");
  EXPECT_NE(md.find("# Success by variant: mean ± sd over `seed`"), std::string::npos) << md;
  EXPECT_NE(md.find("| bridge | 1, 2 | 2 | "), std::string::npos) << md;
  EXPECT_NE(md.find("| cross | 1, 2 | 2 | "), std::string::npos) << md;
  EXPECT_NE(md.find("## held-out phrasings, by task group (%)"), std::string::npos) << md;
  // The sweep page shows the same table.
  ASSERT_EQ(run({"report", sd.string()}, dir_ / "report.txt"), 0) << read(dir_ / "report.txt");
  const std::string html = read(sd / "report.html");
  for (const char* v : {"bridge", "cross"})
    EXPECT_NE(html.find(std::string("<tr class=\"variant\" data-variant=\"") + v + "\">"), std::string::npos) << v;
  EXPECT_NE(html.find("id=\"variants-table\""), std::string::npos);
}

TEST_F(Sweep, AblationsSweepListsFifteenTrialsOnADryRun) {
  const fs::path out = dir_ / "abl.txt", rd = dir_ / "abl";
  ASSERT_EQ(run({"sweep", kSource + "/configs/sweeps/ablations.toml", "--dry-run", "--run-dir", rd.string()}, out), 0)
      << read(out);
  const std::string text = read(out);
  std::vector<std::string> trials;
  std::istringstream in(text);
  for (std::string line; std::getline(in, line);)
    if (line.rfind("trial-", 0) == 0) trials.push_back(line.substr(line.find("  ") + 2));
  ASSERT_EQ(trials.size(), 15u) << text;
  int k = 0;
  for (const char* v : {"bridge", "self", "cross", "none", "resnet"})
    for (int seed : {1, 2, 3}) {
      EXPECT_EQ(trials[size_t(k)], nlohmann::ordered_json({{"variant", v}, {"seed", seed}}).dump()) << k;
      ++k;
    }
  EXPECT_NE(text.find("15 trials (5 variants), configs checked"), std::string::npos) << text;
  EXPECT_FALSE(fs::exists(rd));  // a dry run writes nothing
  // Misuse of variants and of the replicate key: one line naming file and key.
  const std::string bad = sweep_file("badv",
                                     "method = \"random\"\ntrials = 2\nobjective = \"metric:loss\"\n"
                                     "[[variants]]\nname = \"a\"\nset = { model.coupling = \"self\" }\n"
                                     "[[params]]\nkey = \"seed\"\ntype = \"int\"\nlow = 1\nhigh = 3\n");
  EXPECT_EQ(run({"sweep", bad, "--dry-run"}, dir_ / "badv.txt"), 1);
  EXPECT_NE(read(dir_ / "badv.txt").find("[[variants]] need method = \"grid\""), std::string::npos)
      << read(dir_ / "badv.txt");
  const std::string rep = sweep_file("badr",
                                     "method = \"grid\"\nobjective = \"metric:loss\"\nreplicate_key = \"sed\"\n"
                                     "[[params]]\nkey = \"seed\"\ntype = \"choice\"\nvalues = [1, 2]\n");
  EXPECT_EQ(run({"sweep", rep, "--dry-run"}, dir_ / "badr.txt"), 1);
  EXPECT_NE(read(dir_ / "badr.txt").find("replicate_key"), std::string::npos) << read(dir_ / "badr.txt");
  const std::string key = sweep_file("badk",
                                     "method = \"grid\"\nobjective = \"metric:loss\"\n"
                                     "[[variants]]\nname = \"a\"\nset = { model.coupling = \"sideways\" }\n");
  EXPECT_EQ(run({"sweep", key, "--dry-run"}, dir_ / "badk.txt"), 1);
  EXPECT_NE(read(dir_ / "badk.txt").find("coupling"), std::string::npos) << read(dir_ / "badk.txt");
}

}  // namespace
