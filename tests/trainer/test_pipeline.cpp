// End-to-end tests through the `covar` binary on the tiny config: the three-stage pipeline with
// two workers, bitwise invariance of the weights across worker counts, a SIGKILLed worker, a
// killed-and-resumed coordinator, SIGINT on the coordinator (checkpoint, workers stopped, resume),
// injected stale/duplicate/foreign/corrupt messages, concurrent runs, resume in the middle of a
// stage and at a stage boundary, the per-step timing split in metrics.jsonl, and the EMA weights
// being the ones evaluated. Every process started is reaped by its PID; orphans of a killed
// coordinator come to this process (child subreaper; tests/testing/process.h).
#include <gtest/gtest.h>
#include <signal.h>
#include <nlohmann/json.hpp>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <map>
#include <numeric>
#include <optional>
#include <regex>
#include <set>
#include <sstream>
#include <thread>

#include "checkpoints/checkpoint.h"
#include "checkpoints/safetensors.h"
#include "comm/children.h"
#include "data/embeddings.h"
#include "data/sim.h"
#include "model/gemm.h"
#include "testing/process.h"
#include "testing/text_embeddings.h"

namespace {
namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

const std::string kCovar = COVAR_BINARY;
const std::string kTiny = std::string(COVAR_SOURCE_DIR) + "/configs/tiny.toml";

using covar::testing::temp_dir;

struct Proc {
  pid_t pid = -1;
  fs::path out;
};

Proc spawn(const std::vector<std::string>& args, const fs::path& out, const std::vector<std::string>& env_add = {}) {
  return Proc{covar::testing::spawn_process(kCovar, args, out, env_add), out};
}

// Waits for the process by its PID; kills it after the timeout. Returns the exit code, or
// 128 + signal.
int wait_for(const Proc& p, double timeout_s = 180) {
  return covar::testing::wait_process(p.pid, timeout_s, "covar");
}

std::string fmt_step(int64_t step) {  // a checkpoint directory name: step-00000007
  char buf[32];
  std::snprintf(buf, sizeof buf, "step-%08lld", static_cast<long long>(step));
  return buf;
}

std::string read(const fs::path& p) {
  return covar::testing::read_file(p);
}

int run(const std::vector<std::string>& args, const fs::path& out, const std::vector<std::string>& env = {}) {
  return wait_for(spawn(args, out, env));
}

std::string weights_hash(const fs::path& path, const fs::path& scratch) {
  const fs::path out = scratch / "inspect.txt";
  EXPECT_EQ(run({"ckpt", "inspect", path.string()}, out), 0) << read(out);
  std::smatch m;
  const std::string text = read(out);
  const std::regex re("weights_hash: ([0-9a-f]+)");
  return std::regex_search(text, m, re) ? m[1].str() : "";
}

// `covar ckpt inspect` of a checkpoint: {weights_hash, ema_weights_hash} (the latter empty
// without ema.safetensors).
std::pair<std::string, std::string> inspect_hashes(const fs::path& ckpt, const fs::path& scratch) {
  const fs::path out = scratch / "inspect.txt";
  EXPECT_EQ(run({"ckpt", "inspect", ckpt.string()}, out), 0) << read(out);
  const std::string text = read(out);
  std::smatch raw, ema;
  std::regex_search(text, raw, std::regex("\nweights_hash: ([0-9a-f]{16})"));
  std::regex_search(text, ema, std::regex("\nema_weights_hash: ([0-9a-f]{16})"));
  return {raw.empty() ? "" : raw[1].str(), ema.empty() ? "" : ema[1].str()};
}

// The final hashes of a run: the co-trained model and the refinement model.
std::pair<std::string, std::string> final_hashes(const fs::path& run_dir) {
  return {weights_hash(run_dir / "stages" / "cotrain", run_dir), weights_hash(run_dir / "stages" / "refine", run_dir)};
}

// The children of `parent` (default: this process, i.e. every process this test started or
// inherited as subreaper).
std::vector<pid_t> children(pid_t parent = ::getpid()) {
  return covar::testing::child_pids(parent);
}

// The highest step in RUN/metrics.jsonl (0: none yet). A last line without its newline is still
// being written and does not count.
int64_t last_logged_step(const fs::path& run_dir) {
  std::ifstream m(run_dir / "metrics.jsonl");
  int64_t last = 0;
  for (std::string line; std::getline(m, line);) {
    if (m.eof()) break;
    const auto j = nlohmann::json::parse(line, nullptr, false);
    if (!j.is_discarded() && j.contains("step")) last = std::max(last, j["step"].get<int64_t>());
  }
  return last;
}

// Polls RUN/metrics.jsonl until it shows `step` (true); false when the process exited first (it
// stays unreaped for wait_for) or at the deadline.
bool wait_for_logged_step(const Proc& p, const fs::path& run_dir, int64_t step, double timeout_s = 120) {
  const auto deadline = Clock::now() + std::chrono::duration<double>(timeout_s);
  for (;;) {
    if (last_logged_step(run_dir) >= step) return true;
    if (covar::testing::has_exited(p.pid)) return false;
    if (Clock::now() > deadline) return false;
    std::this_thread::sleep_for(std::chrono::milliseconds(5));  // polling a file
  }
}

// Steps of the step-XXXXXXXX directories under RUN/checkpoints.
std::set<int64_t> checkpoint_steps(const fs::path& run_dir) {
  std::set<int64_t> out;
  const std::regex re("step-(\\d{8})");
  std::smatch m;
  if (!fs::exists(run_dir / "checkpoints")) return out;
  for (const auto& e : fs::directory_iterator(run_dir / "checkpoints")) {
    const std::string n = e.path().filename().string();
    if (!e.is_symlink() && std::regex_match(n, m, re)) out.insert(std::stoll(m[1].str()));
  }
  return out;
}

// An evaluation's line in metrics.jsonl ("eval": true), written after its step's line.
bool is_eval_line(const nlohmann::json& j) {
  return j.value("eval", false);
}

// The lines of RUN/metrics.jsonl in file order.
std::vector<nlohmann::json> metrics_lines(const fs::path& run_dir) {
  std::vector<nlohmann::json> out;
  std::ifstream m(run_dir / "metrics.jsonl");
  for (std::string line; std::getline(m, line);)
    if (!line.empty()) out.push_back(nlohmann::json::parse(line));
  return out;
}

// Every logged step of metrics.jsonl splits its wall time into compute, transfer, aggregate and
// optimizer (docs/training.md, "Step timing"): all present, >= 0, adding up to step_seconds.
// In-process runs (no workers) transfer nothing.
void expect_step_timing(const fs::path& run_dir, bool in_process) {
  std::ifstream m(run_dir / "metrics.jsonl");
  int lines = 0;
  for (std::string line; std::getline(m, line);) {
    const auto j = nlohmann::json::parse(line);
    if (is_eval_line(j)) continue;
    ++lines;
    double sum = 0;
    for (const char* f : {"time_compute_s", "time_transfer_s", "time_aggregate_s", "time_optimizer_s"}) {
      ASSERT_TRUE(j.contains(f) && j[f].is_number()) << f << " in " << line;
      EXPECT_GE(j[f].get<double>(), 0.0) << f << " in " << line;
      sum += j[f].get<double>();
    }
    const double wall = j["step_seconds"].get<double>();
    EXPECT_GT(wall, 0.0) << line;
    EXPECT_NEAR(sum, wall, 1e-6 * wall) << line;
    EXPECT_GT(j["time_compute_s"].get<double>(), 0.0) << line;
    if (in_process) {
      EXPECT_EQ(j["time_transfer_s"].get<double>(), 0.0) << line;
    }
  }
  EXPECT_GT(lines, 0);
}

class Pipeline : public ::testing::Test {
 protected:
  static void SetUpTestSuite() { covar::testing::become_subreaper(); }
  // Orphaned workers of a killed coordinator exit when its lease expires; reap them by PID.
  void TearDown() override { covar::testing::reap_children(); }
};

// `covar config show` names where data.path and init.from point, resolved from the current
// directory, and whether anything is there.
TEST(ConfigShow, ResolvesTheDataAndInitPaths) {
  const fs::path dir = temp_dir("config_show");
  fs::create_directories(dir / "ds");
  const fs::path out = dir / "show.txt";
  ASSERT_EQ(run({"config", "show", kTiny, "data.path=" + (dir / "x" / ".." / "ds").string(),
                 "init.from=" + (dir / "nothing").string()},
                out),
            0)
      << read(out);
  const std::string text = read(out);
  EXPECT_NE(text.find("# data.path resolves to " + (dir / "ds").string() + " (a directory)"), std::string::npos)
      << text;
  EXPECT_NE(text.find("# init.from resolves to " + (dir / "nothing").string() + " (missing)"), std::string::npos)
      << text;
  fs::remove_all(dir);
}

TEST_F(Pipeline, TinyThreeStagesTwoWorkersWritesTheRunDirectory) {
  const fs::path dir = temp_dir("e2e");
  const fs::path run_dir = dir / "run";
  const auto t0 = Clock::now();
  ASSERT_EQ(run({"train", kTiny, "--workers", "2", "--run-dir", run_dir.string()}, dir / "out.txt"), 0)
      << read(dir / "out.txt");
  const double seconds = std::chrono::duration<double>(Clock::now() - t0).count();
  EXPECT_LT(seconds, 120.0);
  // A clean run ends without warnings about its workers: they leave when told to.
  const std::string out = read(dir / "out.txt"), clog = read(run_dir / "logs" / "coordinator.log");
  EXPECT_EQ(out.find(") is gone"), std::string::npos) << out;
  EXPECT_EQ(clog.find(") is gone"), std::string::npos) << clog;
  EXPECT_NE(clog.find("left after the shutdown"), std::string::npos) << clog;
  for (const char* p : {"config.toml", "metrics.jsonl", "checkpoints", "samples", "eval/latest.json", "eval/latest.md",
                        "logs/coordinator.log", "logs/worker-0.log", "logs/worker-1.log", "stages/video_pretrain",
                        "stages/cotrain", "stages/refine", "data/manifest.json"})
    EXPECT_TRUE(fs::exists(run_dir / p)) << p;
  // metrics: one line per step 1..10, stages in order, and one per evaluation (the stage ends)
  std::vector<int64_t> steps, eval_steps;
  std::vector<std::string> stages;
  for (const auto& j : metrics_lines(run_dir)) {
    if (is_eval_line(j)) {
      eval_steps.push_back(j["step"]);
      continue;
    }
    steps.push_back(j["step"]);
    if (stages.empty() || stages.back() != j["stage"]) stages.push_back(j["stage"]);
    EXPECT_TRUE(std::isfinite(j["loss"].get<double>()));
  }
  EXPECT_EQ(steps, (std::vector<int64_t>{1, 2, 3, 4, 5, 6, 7, 8, 9, 10}));
  EXPECT_EQ(eval_steps, (std::vector<int64_t>{7, 10}));
  expect_step_timing(run_dir, false);
  EXPECT_EQ(stages, (std::vector<std::string>{"video_pretrain", "cotrain", "refine"}));
  // Traffic follows the stage (issue 18 item 5): a step publishes its stage's parameters and takes
  // back one gradient of its stage's model, never the largest stage's vector; the workers reduce
  // (train.reduce = "workers", issue 18 item 6), so it is one gradient whatever the number of
  // shards (4). The refine stage's coarse-action table goes out once, with its first step.
  std::map<std::string, int64_t> P;  // "stage 1 (cotrain): 4 steps, 190836 parameters"
  const std::regex stage_line(R"(\((\w+)\): \d+ steps, (\d+) parameters)");
  for (std::sregex_iterator it(out.begin(), out.end(), stage_line), end; it != end; ++it)
    P[(*it)[1].str()] = std::stoll((*it)[2].str());
  ASSERT_EQ(P.size(), 3u) << out;
  ASSERT_LT(P["video_pretrain"], P["cotrain"]);
  std::optional<int64_t> table_floats;
  for (const auto& e : fs::directory_iterator(run_dir / "checkpoints"))
    if (fs::exists(e.path() / "tables.safetensors"))
      if (const auto f = covar::SafetensorsFile::read(e.path() / "tables.safetensors"); f.find("coarse_actions"))
        table_floats = int64_t(f.find("coarse_actions")->numel);
  ASSERT_TRUE(table_floats.has_value()) << "no checkpoint of the refine stage holds its coarse-action table";
  std::vector<int64_t> table_out;  // per refine step
  for (const auto& j : metrics_lines(run_dir)) {
    if (is_eval_line(j)) continue;
    const std::string st = j["stage"];
    EXPECT_EQ(j["bytes_grads_in"].get<int64_t>(), 4 * P[st]) << st;
    EXPECT_EQ(j["bytes_params_out"].get<int64_t>(), 4 * P[st]) << st;
    EXPECT_EQ(j.contains("bytes_table_out"), st == "refine") << j.dump();
    if (st == "refine") table_out.push_back(j["bytes_table_out"]);
  }
  ASSERT_GE(table_out.size(), 2u);
  EXPECT_EQ(table_out.front(), 4 * *table_floats);
  EXPECT_EQ(std::accumulate(table_out.begin(), table_out.end(), int64_t{0}), 4 * *table_floats);
  // eval produced numbers: video metrics and a success table over every task group, with refinement
  const auto ev = nlohmann::json::parse(read(run_dir / "eval" / "latest.json"));
  EXPECT_EQ(ev["stage"], "refine");
  EXPECT_TRUE(std::isfinite(ev["psnr"].get<double>()));
  EXPECT_GT(ev["psnr"].get<double>(), 0.0);
  EXPECT_TRUE(std::isfinite(ev["action_mse"].get<double>()));
  for (const char* set : {"train", "held_out"})
    for (const char* g : {"drawer", "cabinet", "light", "pick", "push"}) {
      EXPECT_GT(ev["success"][set][g]["trials"].get<int>(), 0) << set << " " << g;
      EXPECT_GT(ev["success_refined"][set][g]["trials"].get<int>(), 0) << set << " " << g;
    }
  EXPECT_EQ(ev["success"]["train"]["all"]["trials"], ev["success"]["held_out"]["all"]["trials"]);
  // samples: PNG and MP4 of the co-trained model
  int png = 0, mp4 = 0;
  for (const auto& e : fs::directory_iterator(run_dir / "samples")) {
    png += e.path().extension() == ".png";
    mp4 += e.path().extension() == ".mp4" && fs::file_size(e.path()) > 0;
  }
  EXPECT_GE(png, 1);
  EXPECT_GE(mp4, 1);
  // The printed table has the refined columns (trainer/evaluate.cpp, EvalResult::markdown).
  EXPECT_NE(read(dir / "out.txt").find("training phrasings, refined"), std::string::npos) << read(dir / "out.txt");
  fs::remove_all(dir);
}

TEST_F(Pipeline, WeightsBitwiseEqualForZeroOneTwoThreeWorkers) {
  const fs::path dir = temp_dir("invariance");
  std::set<std::pair<std::string, std::string>> hashes;
  for (int w : {0, 1, 2, 3}) {
    const fs::path run_dir = dir / (std::string("w") + char('0' + w));
    ASSERT_EQ(run({"train", kTiny, "--workers", std::to_string(w), "--run-dir", run_dir.string(), "--no-eval"},
                  dir / "out.txt"),
              0)
        << read(dir / "out.txt");
    const auto h = final_hashes(run_dir);
    EXPECT_EQ(h.first.size(), 16u);
    expect_step_timing(run_dir, w == 0);
    hashes.insert(h);
  }
  EXPECT_EQ(hashes.size(), 1u);
  fs::remove_all(dir);
}

// train.reduce (issue 18 item 6): the workers' chain and the coordinator's reduction give the
// in-process weights bit for bit; the coordinator takes one gradient per step from the chain and
// one per shard (4) when it reduces itself. Local workers pass the parameters and the chain's sums
// through shared memory (docs/protocol.md, "Same-host bulk path"); with dds.shared_memory = false
// every byte goes over DDS, and the weights are the same again.
TEST_F(Pipeline, WorkersAndCoordinatorReductionsGiveTheSameWeights) {
  const fs::path dir = temp_dir("reduce");
  std::map<std::string, std::pair<std::string, std::string>> h;
  for (const std::string mode : {"in-process", "workers", "coordinator", "workers-over-dds"}) {
    const bool local = mode == "in-process", over_dds = mode == "workers-over-dds";
    const bool chain = mode != "coordinator";
    const fs::path run_dir = dir / mode;
    std::vector<std::string> args = {"train",          kTiny,      "--workers", local ? "0" : "3", "--run-dir",
                                     run_dir.string(), "--no-eval"};
    if (!local) args.push_back(std::string("train.reduce=") + (chain ? "workers" : "coordinator"));
    if (over_dds) args.push_back("dds.shared_memory=false");
    ASSERT_EQ(run(args, dir / "out.txt"), 0) << read(dir / "out.txt");
    h[mode] = final_hashes(run_dir);
    if (local) continue;
    const std::string out = read(dir / "out.txt");
    EXPECT_EQ(out.find("reduction is given up"), std::string::npos) << out;
    const int64_t shards_in = chain ? 1 : 4;
    for (const auto& j : metrics_lines(run_dir)) {
      if (is_eval_line(j)) continue;
      const int64_t params_out = j["bytes_params_out"].get<int64_t>(), grads_in = j["bytes_grads_in"].get<int64_t>();
      EXPECT_EQ(grads_in, shards_in * params_out) << mode << " " << j.dump();
      // Shard gradients always come over DDS; the parameters and a chain's total are shared.
      const int64_t shared = over_dds ? 0 : chain ? params_out + grads_in : params_out;
      EXPECT_EQ(j["bytes_shared"].get<int64_t>(), shared) << mode << " " << j.dump();
    }
  }
  EXPECT_EQ(h["workers"], h["in-process"]);
  EXPECT_EQ(h["coordinator"], h["in-process"]);
  EXPECT_EQ(h["workers-over-dds"], h["in-process"]);
  fs::remove_all(dir);
}

// The second of two chain workers with six shards adds its predecessor's sum and its six kept
// gradients in two passes (four, then two: worker/worker.cpp ChainReducer::add_all), reading the
// sum where it lies in shared memory or from its DDS chunks: the same bits as in-process.
TEST_F(Pipeline, ChainWorkerWithMoreThanFourShardsAddsThemInOrder) {
  const fs::path dir = temp_dir("reduce-six");
  std::map<std::string, std::pair<std::string, std::string>> h;
  for (const std::string mode : {"in-process", "shared", "over-dds"}) {
    std::vector<std::string> args = {"train",          kTiny,
                                     "--workers",      mode == "in-process" ? "0" : "2",
                                     "--run-dir",      (dir / mode).string(),
                                     "--no-eval",      "train.global_batch=12",
                                     "train.shards=12"};
    if (mode == "over-dds") args.push_back("dds.shared_memory=false");
    ASSERT_EQ(run(args, dir / "out.txt"), 0) << read(dir / "out.txt");
    EXPECT_EQ(read(dir / "out.txt").find("reduction is given up"), std::string::npos) << read(dir / "out.txt");
    h[mode] = final_hashes(dir / mode);
  }
  EXPECT_EQ(h["shared"], h["in-process"]);
  EXPECT_EQ(h["over-dds"], h["in-process"]);
  fs::remove_all(dir);
}

// A chain worker after the first keeps its shards' gradients; past train.reduce_buffer_mib the
// coordinator reduces instead, says so once, and the weights are the same.
TEST_F(Pipeline, ChainOverItsBufferBoundIsReducedByTheCoordinator) {
  const fs::path dir = temp_dir("reduce-bound");
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", (dir / "ref").string(), "--no-eval"}, dir / "o.txt"),
            0);
  ASSERT_EQ(run({"train", kTiny, "--workers", "2", "--run-dir", (dir / "run").string(), "--no-eval",
                 "train.reduce_buffer_mib=0"},
                dir / "out.txt"),
            0)
      << read(dir / "out.txt");
  const std::string out = read(dir / "out.txt");
  const std::string line = "over train.reduce_buffer_mib = 0: the coordinator reduces instead";
  const size_t said = out.find(line);
  EXPECT_NE(said, std::string::npos) << out;
  EXPECT_EQ(out.find(line, said + line.size()), std::string::npos) << out;  // once
  for (const auto& j : metrics_lines(dir / "run")) {
    if (is_eval_line(j)) continue;
    EXPECT_EQ(j["bytes_grads_in"].get<int64_t>(), 4 * j["bytes_params_out"].get<int64_t>()) << j.dump();
  }
  EXPECT_EQ(final_hashes(dir / "ref"), final_hashes(dir / "run"));
  fs::remove_all(dir);
}

// train.precision = "bf16" (model/gemm.h): in-process with 1 thread and 2 workers with 2
// threads give the same weights bit for bit, and they are not fp32's (the products did change).
TEST_F(Pipeline, Bf16WeightsBitwiseEqualForWorkersAndThreads) {
  if (const std::string why = covar::bf16_unavailable(); !why.empty()) GTEST_SKIP() << why;
  const fs::path dir = temp_dir("bf16");
  ASSERT_EQ(run({"train", kTiny, "train.precision=bf16", "--workers", "0", "--threads", "1", "--run-dir",
                 (dir / "w0").string(), "--no-eval"},
                dir / "out.txt"),
            0)
      << read(dir / "out.txt");
  ASSERT_EQ(run({"train", kTiny, "train.precision=bf16", "--workers", "2", "--threads", "2", "--run-dir",
                 (dir / "w2").string(), "--no-eval"},
                dir / "out.txt"),
            0)
      << read(dir / "out.txt");
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", (dir / "fp32").string(), "--no-eval"}, dir / "out.txt"),
            0);
  EXPECT_EQ(final_hashes(dir / "w0"), final_hashes(dir / "w2"));
  EXPECT_NE(final_hashes(dir / "w0").first, final_hashes(dir / "fp32").first);
  fs::remove_all(dir);
}

TEST_F(Pipeline, ThreadsPerWorkerDoNotChangeTheWeights) {
  const fs::path dir = temp_dir("threads");
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--threads", "1", "--run-dir", (dir / "t1").string(), "--no-eval"},
                dir / "out.txt"),
            0);
  ASSERT_EQ(run({"train", kTiny, "--workers", "1", "--threads", "2", "--run-dir", (dir / "t2").string(), "--no-eval"},
                dir / "out.txt"),
            0)
      << read(dir / "out.txt");
  EXPECT_EQ(final_hashes(dir / "t1"), final_hashes(dir / "t2"));
  fs::remove_all(dir);
}

TEST_F(Pipeline, SigkilledWorkerChangesNothing) {
  const fs::path dir = temp_dir("kill-worker");
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", (dir / "ref").string(), "--no-eval"}, dir / "out.txt"),
            0);
  ASSERT_EQ(run({"train", kTiny, "--workers", "2", "--run-dir", (dir / "killed").string(), "--no-eval"},
                dir / "out2.txt", {"COVAR_FAULT_KILL_WORKER=0:5"}),
            0)
      << read(dir / "out2.txt");
  EXPECT_NE(read(dir / "out2.txt").find("worker 0 is gone"), std::string::npos) << read(dir / "out2.txt");
  EXPECT_EQ(final_hashes(dir / "ref"), final_hashes(dir / "killed"));
  fs::remove_all(dir);
}

TEST_F(Pipeline, KilledCoordinatorResumesToTheSameWeights) {
  const fs::path dir = temp_dir("kill-coordinator");
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", (dir / "ref").string(), "--no-eval"}, dir / "out.txt"),
            0);
  const fs::path run_dir = dir / "killed";
  // Killed in the middle of step 8 (after the step-6 checkpoint of `every = 3`... and 7, the stage end).
  EXPECT_EQ(run({"train", kTiny, "--workers", "2", "--run-dir", run_dir.string(), "--no-eval"}, dir / "out2.txt",
                {"COVAR_FAULT_KILL_COORDINATOR=8"}),
            128 + SIGKILL);
  // Its workers (orphans now, reparented to this subreaper) notice that the coordinator is gone
  // without a shutdown, say so and exit 3, each reaped here by PID.
  const std::vector<pid_t> orphans = covar::testing::child_pids();
  EXPECT_EQ(orphans.size(), 2u);
  for (pid_t pid : orphans) EXPECT_EQ(covar::testing::wait_process(pid, 30, "orphaned worker"), 3) << "worker " << pid;
  for (const char* log : {"worker-0.out", "worker-1.out"})
    EXPECT_NE(read(run_dir / "logs" / log).find("the coordinator is gone without a shutdown"), std::string::npos)
        << read(run_dir / "logs" / log);
  ASSERT_EQ(
      run({"train", kTiny, "--workers", "2", "--run-dir", run_dir.string(), "--resume", "--no-eval"}, dir / "out3.txt"),
      0)
      << read(dir / "out3.txt");
  EXPECT_NE(read(dir / "out3.txt").find("resumed"), std::string::npos);
  EXPECT_EQ(final_hashes(dir / "ref"), final_hashes(run_dir));
  // metrics.jsonl has each step once
  std::set<int64_t> seen;
  for (const auto& j : metrics_lines(run_dir)) {
    if (!is_eval_line(j)) {
      EXPECT_TRUE(seen.insert(j["step"].get<int64_t>()).second);
    }
  }
  EXPECT_EQ(seen.size(), 10u);
  fs::remove_all(dir);
}

// Starts tiny with two workers, sends SIGINT to the coordinator (only) once metrics.jsonl shows
// step `at`, and waits for it: exit 130, and each of its worker processes (its children while it
// ran) gone, reaped by the coordinator itself. Returns the step it says it stopped at.
int64_t interrupt_tiny(const fs::path& run_dir, const fs::path& out, int64_t at,
                       const std::vector<std::string>& extra = {}) {
  std::vector<std::string> args = {"train", kTiny, "--workers", "2", "--run-dir", run_dir.string(), "--no-eval"};
  args.insert(args.end(), extra.begin(), extra.end());
  const Proc coord = spawn(args, out);
  const bool seen = wait_for_logged_step(coord, run_dir, at);
  EXPECT_TRUE(seen) << "step " << at << " never logged: " << read(out);
  const std::vector<pid_t> workers = children(coord.pid);
  EXPECT_EQ(workers.size(), 2u);
  if (seen) {
    EXPECT_EQ(::kill(coord.pid, SIGINT), 0);
  }
  EXPECT_EQ(wait_for(coord), 130) << read(out);
  // The coordinator stopped and reaped its workers before it exited: none is left running, none
  // became ours (a zombie or an orphan would still be in /proc).
  for (pid_t w : workers) EXPECT_FALSE(fs::exists(fs::path("/proc") / std::to_string(w))) << "worker " << w;
  std::smatch m;
  const std::string text = read(out);
  if (!std::regex_search(text, m, std::regex("interrupted at step (\\d+)"))) {
    ADD_FAILURE() << "no 'interrupted at step' in: " << text;
    return -1;
  }
  return std::stoll(m[1].str());
}

TEST_F(Pipeline, SigintCheckpointsStopsTheWorkersAndResumesToTheSameWeights) {
  const fs::path dir = temp_dir("sigint");
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", (dir / "ref").string(), "--no-eval"}, dir / "o.txt"),
            0);
  const fs::path run_dir = dir / "run";
  const int64_t at = interrupt_tiny(run_dir, dir / "o1.txt", 2);
  ASSERT_GE(at, 2) << read(dir / "o1.txt");
  ASSERT_LT(at, 10) << "the run ended before the interrupt";
  EXPECT_EQ(last_logged_step(run_dir), at);
  // A complete checkpoint of the step it stopped at, readable by `covar ckpt inspect`.
  const fs::path ckpt = run_dir / "checkpoints" / fmt_step(at);
  EXPECT_TRUE(fs::exists(ckpt / "DONE")) << ckpt;
  const fs::path inspect = dir / "inspect.txt";
  EXPECT_EQ(run({"ckpt", "inspect", ckpt.string()}, inspect), 0) << read(inspect);
  EXPECT_NE(read(inspect).find("step: " + std::to_string(at) + "\n"), std::string::npos) << read(inspect);
  // --resume (new workers) runs to the end with the weights of an uninterrupted run.
  ASSERT_EQ(
      run({"train", kTiny, "--workers", "2", "--run-dir", run_dir.string(), "--resume", "--no-eval"}, dir / "o2.txt"),
      0)
      << read(dir / "o2.txt");
  EXPECT_NE(read(dir / "o2.txt").find("resumed"), std::string::npos);
  EXPECT_EQ(final_hashes(dir / "ref"), final_hashes(run_dir)) << "interrupted at step " << at;
  std::set<int64_t> seen;
  for (const auto& j : metrics_lines(run_dir)) {
    if (!is_eval_line(j)) {
      EXPECT_TRUE(seen.insert(j["step"].get<int64_t>()).second);
    }
  }
  EXPECT_EQ(seen.size(), 10u);
  fs::remove_all(dir);
}

TEST_F(Pipeline, SigintWithoutCheckpointOnInterruptWritesNoCheckpoint) {
  const fs::path dir = temp_dir("sigint-nockpt");
  const fs::path run_dir = dir / "run";
  // Periodic checkpoints off: the only ones are the stage ends (steps 3, 7, 10).
  const int64_t at =
      interrupt_tiny(run_dir, dir / "o.txt", 2, {"train.checkpoint_on_interrupt=false", "checkpoint.every=0"});
  ASSERT_GE(at, 2) << read(dir / "o.txt");
  ASSERT_LT(at, 10) << "the run ended before the interrupt";
  EXPECT_NE(read(dir / "o.txt").find("no checkpoint written"), std::string::npos) << read(dir / "o.txt");
  std::set<int64_t> expected;
  for (int64_t s : {3, 7})
    if (s <= at) expected.insert(s);
  EXPECT_EQ(checkpoint_steps(run_dir), expected) << "interrupted at step " << at;
  fs::remove_all(dir);
}

TEST_F(Pipeline, InjectedStaleDuplicateForeignCorruptMessagesChangeNothing) {
  const fs::path dir = temp_dir("inject");
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", (dir / "ref").string(), "--no-eval"}, dir / "out.txt"),
            0);
  ASSERT_EQ(run({"train", kTiny, "--workers", "2", "--run-dir", (dir / "inj").string(), "--no-eval"}, dir / "out2.txt",
                {"COVAR_FAULT_INJECT=1"}),
            0)
      << read(dir / "out2.txt");
  EXPECT_EQ(final_hashes(dir / "ref"), final_hashes(dir / "inj"));
  // The coordinator dropped and counted them.
  const std::string log = read(dir / "inj" / "logs" / "coordinator.log");
  std::smatch mm;
  ASSERT_TRUE(std::regex_search(
      log, mm, std::regex("foreign_run (\\d+) .* stale (\\d+) .* duplicate (\\d+) .* bad_checksum (\\d+)")))
      << log;
  for (int i = 1; i <= 4; ++i) EXPECT_GT(std::stoi(mm[i].str()), 0) << i;
  fs::remove_all(dir);
}

TEST_F(Pipeline, TwoConcurrentRunsDoNotSeeEachOther) {
  const fs::path dir = temp_dir("concurrent");
  const Proc a =
      spawn({"train", kTiny, "--workers", "2", "--run-dir", (dir / "a").string(), "--no-eval"}, dir / "a.txt");
  const Proc b = spawn({"train", kTiny, "--workers", "2", "--run-dir", (dir / "b").string(), "--no-eval", "seed=2"},
                       dir / "b.txt");
  ASSERT_EQ(wait_for(a), 0) << read(dir / "a.txt");
  ASSERT_EQ(wait_for(b), 0) << read(dir / "b.txt");
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", (dir / "ref").string(), "--no-eval"}, dir / "r.txt"),
            0);
  EXPECT_EQ(final_hashes(dir / "a"), final_hashes(dir / "ref"));
  EXPECT_NE(final_hashes(dir / "b"), final_hashes(dir / "ref"));  // a different seed: a different run
  for (const char* r : {"a", "b"}) {
    const std::string log = read(dir / r / "logs" / "coordinator.log");
    EXPECT_NE(log.find("foreign_run 0 "), std::string::npos) << log;
  }
  fs::remove_all(dir);
}

TEST_F(Pipeline, ResumeInTheMiddleOfAStageAndAtAStageBoundary) {
  const fs::path dir = temp_dir("resume");
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", (dir / "ref").string(), "--no-eval"}, dir / "o.txt"),
            0);
  // 5: inside cotrain; 7: cotrain's last step; 9: inside refine (the coarse-action table comes back
  // from the checkpoint's tables.safetensors)
  for (const char* stop : {"5", "7", "9"}) {
    const fs::path run_dir = dir / (std::string("stop") + stop);
    ASSERT_EQ(
        run({"train", kTiny, "--workers", "0", "--run-dir", run_dir.string(), "--stop-at-step", stop, "--no-eval"},
            dir / "o1.txt"),
        0)
        << read(dir / "o1.txt");
    EXPECT_NE(read(dir / "o1.txt").find("stopped at step"), std::string::npos);
    const fs::path ckpt = run_dir / "checkpoints" / covar::step_dir_name(std::stoll(stop));
    if (std::string(stop) == "9") {
      const auto tables = covar::SafetensorsFile::read(ckpt / "tables.safetensors");
      const auto* t = tables.find("coarse_actions");
      ASSERT_NE(t, nullptr);
      EXPECT_EQ(t->shape.size(), 3u);
      EXPECT_FALSE(nlohmann::json::parse(read(ckpt / "state.json"))["extra"].contains("coarse_actions"));
    } else {
      EXPECT_FALSE(fs::exists(ckpt / "tables.safetensors")) << stop;
    }
    // A fresh start in a run directory with checkpoints is refused, naming --resume.
    EXPECT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", run_dir.string(), "--no-eval"}, dir / "o2.txt"), 1);
    EXPECT_NE(read(dir / "o2.txt").find("--resume"), std::string::npos) << read(dir / "o2.txt");
    ASSERT_EQ(
        run({"train", kTiny, "--workers", "0", "--run-dir", run_dir.string(), "--resume", "--no-eval"}, dir / "o3.txt"),
        0)
        << read(dir / "o3.txt");
    EXPECT_EQ(final_hashes(dir / "ref"), final_hashes(run_dir)) << "stopped at " << stop;
  }
  fs::remove_all(dir);
}

TEST_F(Pipeline, WorkerWithTheWrongTokenIsRefused) {
  const fs::path dir = temp_dir("token");
  // A coordinator that starts one worker and waits for a second one from elsewhere.
  const fs::path run_dir = dir / "run";
  const Proc coord =
      spawn({"train", kTiny, "--workers", "1", "--run-dir", run_dir.string(), "--no-eval", "train.min_workers=2"},
            dir / "c.txt");
  // Wait for its join file, then present a forged token.
  const auto deadline = Clock::now() + std::chrono::seconds(60);
  while (!fs::exists(run_dir / "join.json") && Clock::now() < deadline)
    std::this_thread::sleep_for(std::chrono::milliseconds(20));  // polling for a file
  ASSERT_TRUE(fs::exists(run_dir / "join.json"));
  auto j = nlohmann::json::parse(read(run_dir / "join.json"));
  j["join_token"] = "0123456789abcdef0123456789abcdef";
  const fs::path forged = dir / "forged.json";
  std::ofstream(forged) << j.dump();
  const int rc = run({"worker", "--join", forged.string(), "--join-timeout", "20"}, dir / "w.txt");
  EXPECT_NE(rc, 0);
  EXPECT_NE(read(dir / "w.txt").find("refused"), std::string::npos) << read(dir / "w.txt");
  // The real token is admitted: the second worker joins from "another terminal" and the run ends.
  const Proc worker = spawn({"worker", "--join", run_dir.string()}, dir / "w2.txt");
  EXPECT_EQ(wait_for(coord), 0) << read(dir / "c.txt");
  EXPECT_EQ(wait_for(worker), 0) << read(dir / "w2.txt");
  const std::string log = read(run_dir / "logs" / "coordinator.log");
  EXPECT_EQ(log.find("joins_refused 0"), std::string::npos) << log;
  fs::remove_all(dir);
}

TEST_F(Pipeline, OutsiderOnTheHostChangesNothing) {
  // Issue 16: while a real run trains, a process that knows the run id (so its domain and
  // partition) but not the secret tries to join, reads a parameter chunk, injects a gradient and
  // replays a captured one (tests/comm/comm_peer.cpp, mode hostile), and another stalls as a reader. The weights are
  // the clean run's; the coordinator's counters show the refused join and the two dropped gradients.
  const fs::path dir = temp_dir("outsider");
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", (dir / "ref").string(), "--no-eval"}, dir / "o.txt"),
            0);
  const fs::path run_dir = dir / "run";
  // Two local workers and a third from "another terminal": the run waits for it, so the outsider
  // is in place before the first step.
  const Proc coord =
      spawn({"train", kTiny, "--workers", "2", "--run-dir", run_dir.string(), "--no-eval", "train.min_workers=3"},
            dir / "c.txt");
  const auto deadline = Clock::now() + std::chrono::seconds(60);
  while (!fs::exists(run_dir / "join.json") && Clock::now() < deadline)
    std::this_thread::sleep_for(std::chrono::milliseconds(20));  // polling for a file
  ASSERT_TRUE(fs::exists(run_dir / "join.json"));
  EXPECT_EQ(fs::status(run_dir / "join.json").permissions() & fs::perms::all,
            fs::perms::owner_read | fs::perms::owner_write);
  const auto j = nlohmann::json::parse(read(run_dir / "join.json"));
  covar::testing::Children kids;
  int hfd = -1;
  covar::testing::Child* h =
      kids.spawn(COMM_PEER_EXE,
                 {"hostile", j.at("run_id").get<std::string>(), "0123456789abcdef0123456789abcdef",
                  "lease_ms=" + std::to_string(j.at("lease_ms").get<int>()), "forge=0", "exit=1", "fold=1"},
                 &hfd);
  ASSERT_TRUE(covar::testing::Children::wait_line(hfd, "join: ", std::chrono::seconds(60)));
  // A second outsider whose readers of every coordinator topic never acknowledge: it holds no
  // write up (KEEP_LAST writers), so the run still finishes with the clean weights.
  int sfd = -1;
  covar::testing::Child* stall =
      kids.spawn(COMM_PEER_EXE,
                 {"stall", j.at("run_id").get<std::string>(), "0123456789abcdef0123456789abcdef",
                  "lease_ms=" + std::to_string(j.at("lease_ms").get<int>())},
                 &sfd);
  ASSERT_TRUE(covar::testing::Children::wait_line(sfd, "stalling", std::chrono::seconds(60)));
  const Proc third = spawn({"worker", "--join", run_dir.string()}, dir / "w.txt");
  ASSERT_TRUE(covar::testing::Children::wait_line(hfd, "fold captured 1", std::chrono::seconds(120)));
  ASSERT_TRUE(covar::testing::Children::wait_line(hfd, "grad replayed", std::chrono::seconds(120)));
  EXPECT_EQ(covar::testing::Children::wait(h, std::chrono::seconds(30)), 0);
  ::close(hfd);
  EXPECT_EQ(wait_for(coord), 0) << read(dir / "c.txt");
  EXPECT_EQ(wait_for(third), 0) << read(dir / "w.txt");
  covar::testing::Children::kill_and_reap(stall);
  ::close(sfd);
  EXPECT_EQ(final_hashes(dir / "ref"), final_hashes(run_dir));
  const std::string log = read(run_dir / "logs" / "coordinator.log");
  EXPECT_NE(log.find("unknown_sender 2 stale 0 future 0 duplicate 0 unassigned 0 malformed 0 bad_checksum 0 "
                     "bad_seal 0 replayed 0 joins_refused 1"),
            std::string::npos)
      << log;
  for (const char* f : {"coordinator.log", "worker-0.log", "worker-1.log"})
    EXPECT_EQ(fs::status(run_dir / "logs" / f).permissions() & fs::perms::all,
              fs::perms::owner_read | fs::perms::owner_write)
        << f;
  // The chain's fold chunks it forged and replayed to workers 1 and 2 were dropped as not from
  // their predecessor (issue 18 item 6 under issue 16's outsider): 3 in all, whichever worker took them.
  int64_t fold_drops = 0;
  for (const auto& e : fs::directory_iterator(run_dir / "logs")) {
    const std::string text = read(e.path());
    static const std::regex closed(R"(worker link closed; dropped messages: foreign_run \d+ unknown_sender (\d+))");
    for (std::sregex_iterator it(text.begin(), text.end(), closed), end; it != end; ++it)
      fold_drops += std::stoll((*it)[1].str());
  }
  EXPECT_EQ(fold_drops, 3);
  fs::remove_all(dir);
}

TEST_F(Pipeline, PrecomputedTextEmbeddingsKeyedByInstruction) {
  const fs::path dir = temp_dir("embeddings");
  // One (3..6, 24) embedding per instruction the simulator uses, training and held-out.
  covar::testing::write_sim_text_embeddings((dir / "text.safetensors").string(), 24);
  const std::vector<std::string> over = {"model.text.encoder=precomputed", "model.text.input_width=24",
                                         "data.text_embeddings=" + (dir / "text.safetensors").string()};
  auto args = [&](const std::string& w, const std::string& run) {
    std::vector<std::string> a = {"train", kTiny, "--workers", w, "--run-dir", (dir / run).string()};
    a.insert(a.end(), over.begin(), over.end());
    return a;
  };
  ASSERT_EQ(run(args("0", "w0"), dir / "o0.txt"), 0) << read(dir / "o0.txt");
  auto with_no_eval = args("2", "w2");
  with_no_eval.push_back("--no-eval");
  ASSERT_EQ(run(with_no_eval, dir / "o2.txt"), 0) << read(dir / "o2.txt");
  EXPECT_EQ(final_hashes(dir / "w0"), final_hashes(dir / "w2"));
  const auto ev = nlohmann::json::parse(read(dir / "w0" / "eval" / "latest.json"));
  EXPECT_GT(ev["success"]["train"]["all"]["trials"].get<int>(), 0);
  // Without the file: one line naming the key.
  EXPECT_EQ(
      run({"train", kTiny, "--workers", "0", "--run-dir", (dir / "bad").string(), over[0], over[1]}, dir / "o3.txt"),
      1);
  EXPECT_NE(read(dir / "o3.txt").find("text_embeddings"), std::string::npos) << read(dir / "o3.txt");
  fs::remove_all(dir);
}

// Issue 16: an embedding whose rows are not model.text.input_width wide (here 16 floats short of
// 24 per row) is one line at load naming the file and the instruction, never a short read.
TEST_F(Pipeline, PrecomputedTextEmbeddingOfTheWrongShapeIsOneLineAtLoad) {
  const fs::path dir = temp_dir("embeddings-bad");
  std::map<std::string, covar::data::FloatTensor> emb;
  for (const auto& t : covar::data::all_tasks())
    for (const auto* list : {&t.train_instructions, &t.eval_instructions})
      for (const auto& s : *list) {
        covar::data::FloatTensor f;
        f.shape = {3, 8};
        f.data.assign(24, 0.5f);
        emb[s] = f;
      }
  const fs::path file = dir / "text.safetensors";
  covar::data::write_safetensors(file.string(), emb);
  EXPECT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", (dir / "r").string(), "model.text.encoder=precomputed",
                 "model.text.input_width=24", "data.text_embeddings=" + file.string()},
                dir / "o.txt"),
            1);
  const std::string out = read(dir / "o.txt");
  EXPECT_NE(out.find(file.string() + ": key '"), std::string::npos) << out;
  EXPECT_NE(out.find("embedding of shape (3, 8) with 24 floats, model.text expects (rows >= 1, 24)"), std::string::npos)
      << out;
  EXPECT_TRUE(!fs::exists(dir / "r" / "checkpoints") || fs::is_empty(dir / "r" / "checkpoints"))
      << "a run that failed at load left a checkpoint";
  fs::remove_all(dir);
}

// With EMA on (tiny: decay 0.9, so EMA != raw weights), every evaluation — scheduled inside a
// stage, at a stage's end, and `covar eval` of a run or of a mid-stage checkpoint — evaluates the
// EMA weights: the weights_hash it writes into eval/step-*.json equals the checkpoint's
// ema_weights_hash and differs from its raw weights_hash. The next stage starts from the EMA and
// the refine stage's coarse actions come from it. ema.use_for_inference = false: the raw weights
// everywhere.
TEST_F(Pipeline, EvaluationSamplingAndInitialisationUseTheEmaWeights) {
  const fs::path dir = temp_dir("ema-inference");
  for (const bool use_ema : {true, false}) {
    const fs::path run_dir = dir / (use_ema ? "ema" : "raw");
    // Scheduled evaluations at stage step 2 of cotrain (step 5) and of refine (step 9); every step
    // checkpointed and kept, so each evaluated step has its checkpoint to compare with.
    std::vector<std::string> args = {"train",
                                     kTiny,
                                     "--workers",
                                     "0",
                                     "--run-dir",
                                     run_dir.string(),
                                     "train.eval_every=2",
                                     "checkpoint.every=1",
                                     "checkpoint.keep_last=0"};
    if (!use_ema) args.push_back("ema.use_for_inference=false");
    ASSERT_EQ(run(args, dir / "train.txt"), 0) << read(dir / "train.txt");
    const std::string out = read(dir / "train.txt");
    const std::string file = use_ema ? "ema.safetensors" : "model.safetensors";
    const std::string which = use_ema ? "ema" : "model";
    EXPECT_NE(out.find("video_pretrain/" + fmt_step(3) + "/" + file), std::string::npos) << out;
    EXPECT_NE(out.find("steps each, " + which + " weights"), std::string::npos) << out;
    auto eval_json = [&](int64_t step) {
      return nlohmann::json::parse(read(run_dir / "eval" / (fmt_step(step) + ".json")));
    };
    // `got` (an eval JSON's hash) is the checkpoint's EMA hash (use_ema) or its raw one, not
    // the other.
    auto expect_evaluated = [&](const nlohmann::json& got_json, const fs::path& ckpt, const std::string& what) {
      ASSERT_TRUE(got_json.is_string()) << what << ": no hash in the eval JSON";
      const std::string got = got_json.get<std::string>();
      const auto [raw, ema] = inspect_hashes(ckpt, dir);
      ASSERT_EQ(raw.size(), 16u) << ckpt;
      ASSERT_EQ(ema.size(), 16u) << ckpt;
      ASSERT_NE(raw, ema) << ckpt << ": EMA equals the raw weights: the test cannot tell them apart";
      EXPECT_EQ(got, use_ema ? ema : raw) << what << " vs " << ckpt;
      EXPECT_NE(got, use_ema ? raw : ema) << what << " vs " << ckpt;
    };
    // Inside cotrain (step 5): the live EMA shadow.
    const auto e5 = eval_json(5);
    EXPECT_EQ(e5["stage"], "cotrain");
    EXPECT_EQ(e5["weights"], which);
    expect_evaluated(e5["weights_hash"], run_dir / "checkpoints" / fmt_step(5), "eval step 5");
    // cotrain's end (step 7), and inside refine (step 9): the co-trained model from stages/cotrain.
    const fs::path cotrain_final = run_dir / "stages" / "cotrain" / fmt_step(7);
    expect_evaluated(eval_json(7)["weights_hash"], cotrain_final, "eval step 7");
    const auto e9 = eval_json(9);
    EXPECT_EQ(e9["refine_weights"], which);
    expect_evaluated(e9["weights_hash"], cotrain_final, "eval step 9");
    expect_evaluated(e9["refine_weights_hash"], run_dir / "checkpoints" / fmt_step(9), "eval step 9 (refine)");
    // refine's end (step 10).
    const auto e10 = eval_json(10);
    expect_evaluated(e10["weights_hash"], cotrain_final, "eval step 10");
    const fs::path refine_final = run_dir / "stages" / "refine" / fmt_step(10);
    expect_evaluated(e10["refine_weights_hash"], refine_final, "eval step 10 (refine)");
    // `covar eval` of a mid-stage checkpoint, and of the run: written beside the run's own
    // evaluations (eval/manual/<time>-step-N.json, named on the "written:" line), which stay.
    auto written = [&](const fs::path& out) {
      std::smatch m;
      const std::string text = read(out);
      EXPECT_TRUE(std::regex_search(text, m, std::regex("written: (\\S+)"))) << text;
      const fs::path p = m.empty() ? fs::path() : fs::path(m[1].str());
      EXPECT_EQ(p.parent_path(), run_dir / "eval" / "manual");
      return nlohmann::json::parse(read(p));
    };
    const std::string own5 = read(run_dir / "eval" / (fmt_step(5) + ".json"));
    const std::string own_latest = read(run_dir / "eval" / "latest.json");
    ASSERT_EQ(run({"eval", (run_dir / "checkpoints" / fmt_step(5)).string(), "--episodes", "0", "--clips", "1"},
                  dir / "eval.txt"),
              0)
        << read(dir / "eval.txt");
    expect_evaluated(written(dir / "eval.txt")["weights_hash"], run_dir / "checkpoints" / fmt_step(5),
                     "covar eval step-5");
    // `covar eval RUN`: both final models.
    ASSERT_EQ(run({"eval", run_dir.string(), "--episodes", "0", "--clips", "1"}, dir / "eval2.txt"), 0)
        << read(dir / "eval2.txt");
    const auto r10 = written(dir / "eval2.txt");
    EXPECT_EQ(read(run_dir / "eval" / (fmt_step(5) + ".json")), own5);
    EXPECT_EQ(read(run_dir / "eval" / "latest.json"), own_latest);
    expect_evaluated(r10["weights_hash"], cotrain_final, "covar eval RUN");
    expect_evaluated(r10["refine_weights_hash"], refine_final, "covar eval RUN (refine)");
  }
  fs::remove_all(dir);
}

// The eval lines of metrics.jsonl (file order) of a tiny run evaluated every 2 stage steps:
// cotrain steps 4..7 (evaluations at 5 and at the stage end 7), refine 8..10 (9, end 10).
std::vector<nlohmann::json> eval_lines(const fs::path& run_dir) {
  std::vector<nlohmann::json> out;
  for (const auto& j : metrics_lines(run_dir))
    if (is_eval_line(j)) out.push_back(j);
  return out;
}
const std::vector<std::string> kEvalEvery = {"train.eval_every=2", "checkpoint.every=0"};

TEST_F(Pipeline, SuccessIsLoggedInMetricsAtEveryEvaluation) {
  const fs::path dir = temp_dir("success-metrics");
  const fs::path run_dir = dir / "run";
  std::vector<std::string> args = {"train", kTiny, "--workers", "0", "--run-dir", run_dir.string()};
  args.insert(args.end(), kEvalEvery.begin(), kEvalEvery.end());
  ASSERT_EQ(run(args, dir / "out.txt"), 0) << read(dir / "out.txt");
  const auto lines = metrics_lines(run_dir);
  std::vector<int64_t> eval_steps;
  for (size_t i = 0; i < lines.size(); ++i) {
    const auto& j = lines[i];
    if (!is_eval_line(j)) continue;
    const int64_t step = j["step"].get<int64_t>();
    eval_steps.push_back(step);
    // Right after its step's line, same stage.
    ASSERT_GT(i, 0u);
    EXPECT_EQ(lines[i - 1]["step"], step);
    EXPECT_FALSE(is_eval_line(lines[i - 1]));
    EXPECT_EQ(j["stage"], lines[i - 1]["stage"]);
    // The same numbers as eval/step-N.json: overall and per task group, both phrasing sets,
    // refined only in the refine stage.
    char name[32];
    std::snprintf(name, sizeof name, "step-%08lld.json", static_cast<long long>(step));
    const auto ev = nlohmann::json::parse(read(run_dir / "eval" / name));
    EXPECT_EQ(ev["step"], step);
    const bool refine = j["stage"] == "refine";
    EXPECT_EQ(ev.contains("success_refined"), refine) << step;
    int keys = 0;
    for (const char* kind : {"success", "success_refined"}) {
      if (std::string(kind) == "success_refined" && !refine) {
        EXPECT_FALSE(j.contains("success_refined_train")) << j.dump();
        continue;
      }
      for (const char* set : {"train", "held_out"}) {
        const std::string key = std::string(kind) + "_" + set;
        ASSERT_TRUE(j.contains(key)) << key << " in " << j.dump();
        const double rate = j[key].get<double>();
        EXPECT_GE(rate, 0.0);
        EXPECT_LE(rate, 1.0);
        EXPECT_EQ(rate, ev[kind][set]["all"]["rate"].get<double>()) << key << " at " << step;
        ++keys;
        for (const char* g : {"drawer", "cabinet", "light", "pick", "push"}) {
          ASSERT_TRUE(j.contains(key + "/" + g)) << key << "/" << g;
          EXPECT_EQ(j[key + "/" + g].get<double>(), ev[kind][set][g]["rate"].get<double>()) << key << "/" << g;
          ++keys;
        }
      }
    }
    ASSERT_TRUE(j.contains("image_sensitivity")) << j.dump();
    EXPECT_EQ(j["image_sensitivity"], ev["image_sensitivity"]);
    ASSERT_TRUE(j.contains("instruction_sensitivity")) << j.dump();
    EXPECT_EQ(j["instruction_sensitivity"], ev["instruction_sensitivity"]);
    EXPECT_EQ(int(j.size()), 5 + keys) << j.dump();  // step, stage, eval, both sensitivities and the rates
  }
  EXPECT_EQ(eval_steps, (std::vector<int64_t>{5, 7, 9, 10}));
  fs::remove_all(dir);
}

TEST_F(Pipeline, ResumeKeepsEvaluationLinesUpToTheCheckpointAndNeverRepeatsThem) {
  const fs::path dir = temp_dir("success-resume");
  auto args = [&](const fs::path& run_dir, const std::string& workers, std::vector<std::string> extra) {
    std::vector<std::string> a = {"train", kTiny, "--workers", workers, "--run-dir", run_dir.string()};
    a.insert(a.end(), kEvalEvery.begin(), kEvalEvery.end());
    a.insert(a.end(), extra.begin(), extra.end());
    return a;
  };
  ASSERT_EQ(run(args(dir / "ref", "0", {}), dir / "ref.txt"), 0) << read(dir / "ref.txt");
  const auto ref = eval_lines(dir / "ref");
  ASSERT_EQ(ref.size(), 4u);
  // Checkpoints only at the stage ends (3, 7, 10); killed in the middle of the last step (9
  // updates applied), after the evaluation at 9: the latest checkpoint is step 7.
  const fs::path run_dir = dir / "killed";
  ASSERT_EQ(run(args(run_dir, "1", {}), dir / "k.txt", {"COVAR_FAULT_KILL_COORDINATOR=9"}), 128 + SIGKILL)
      << read(dir / "k.txt");
  std::vector<int64_t> before;
  for (const auto& j : eval_lines(run_dir)) before.push_back(j["step"]);
  ASSERT_EQ(before, (std::vector<int64_t>{5, 7, 9}));
  EXPECT_EQ(checkpoint_steps(run_dir), (std::set<int64_t>{3, 7}));
  // Resumed from step 7 and stopped there: the line at 9 is dropped, 5 and 7 are kept, and the
  // end-of-cotrain evaluation the resume runs again is not logged a second time.
  ASSERT_EQ(run(args(run_dir, "0", {"--resume", "--stop-at-step", "7"}), dir / "r1.txt"), 0) << read(dir / "r1.txt");
  EXPECT_NE(read(dir / "r1.txt").find("resumed"), std::string::npos) << read(dir / "r1.txt");
  auto evals = eval_lines(run_dir);
  ASSERT_EQ(evals.size(), 2u);
  EXPECT_EQ(evals[0], ref[0]);
  EXPECT_EQ(evals[1], ref[1]);
  EXPECT_EQ(last_logged_step(run_dir), 7);
  // To the end: every evaluation once, with the uninterrupted run's numbers, each right after
  // its step's line.
  ASSERT_EQ(run(args(run_dir, "0", {"--resume"}), dir / "r2.txt"), 0) << read(dir / "r2.txt");
  EXPECT_EQ(eval_lines(run_dir), ref);
  std::vector<int64_t> steps;
  const auto lines = metrics_lines(run_dir);
  for (size_t i = 0; i < lines.size(); ++i) {
    if (!is_eval_line(lines[i])) {
      steps.push_back(lines[i]["step"]);
    } else {
      ASSERT_GT(i, 0u);
      EXPECT_EQ(lines[i - 1]["step"], lines[i]["step"]);
    }
  }
  EXPECT_EQ(steps, (std::vector<int64_t>{1, 2, 3, 4, 5, 6, 7, 8, 9, 10}));
  fs::remove_all(dir);
}

}  // namespace
