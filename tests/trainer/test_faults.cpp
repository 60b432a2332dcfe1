// Faults through the `covar` binary on the tiny config (issue 15): non-finite steps handled the
// same with 0 and 2 workers (skipped, counted, logged; a run of them stops the run with the last
// good step checkpointed), a failed resume that changes nothing, `--resume key=value`, and one
// owner per run directory (a second coordinator is refused naming the holder; a dead holder's
// lock is taken over), timelines (a resume to an older checkpoint moves the later ones
// aside), and a full disk (a small tmpfs). Every process started is reaped by its PID (tests/testing/process.h).
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/mount.h>
#include <unistd.h>
#include <nlohmann/json.hpp>

#include <cerrno>
#include <chrono>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <regex>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include "testing/process.h"

namespace {
namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;
using covar::testing::read_file;
using covar::testing::temp_dir;

const std::string kCovar = COVAR_BINARY;
const std::string kTiny = std::string(COVAR_SOURCE_DIR) + "/configs/tiny.toml";

pid_t spawn(const std::vector<std::string>& args, const fs::path& out, const std::vector<std::string>& env = {}) {
  return covar::testing::spawn_process(kCovar, args, out, env);
}
int wait_for(pid_t pid, double timeout_s = 180) {
  return covar::testing::wait_process(pid, timeout_s, "covar");
}
int run(const std::vector<std::string>& args, const fs::path& out) {
  return wait_for(spawn(args, out));
}

std::string weights_hash(const fs::path& ckpt, const fs::path& scratch) {
  const fs::path out = scratch / "inspect.txt";
  EXPECT_EQ(run({"ckpt", "inspect", ckpt.string()}, out), 0) << read_file(out);
  std::smatch m;
  const std::string text = read_file(out);
  return std::regex_search(text, m, std::regex("\nweights_hash: ([0-9a-f]{16})")) ? m[1].str() : "";
}

std::pair<std::string, std::string> final_hashes(const fs::path& run_dir) {
  return {weights_hash(run_dir / "stages" / "cotrain", run_dir), weights_hash(run_dir / "stages" / "refine", run_dir)};
}

std::vector<nlohmann::json> metrics_lines(const fs::path& run_dir) {
  std::vector<nlohmann::json> out;
  std::ifstream m(run_dir / "metrics.jsonl");
  for (std::string line; std::getline(m, line);)
    if (!line.empty()) out.push_back(nlohmann::json::parse(line));
  return out;
}

std::set<int64_t> skipped_steps(const fs::path& run_dir) {
  std::set<int64_t> out;
  for (const auto& j : metrics_lines(run_dir))
    if (j.value("skipped", false)) out.insert(j["step"].get<int64_t>());
  return out;
}

std::set<std::string> checkpoint_names(const fs::path& run_dir) {
  std::set<std::string> out;
  for (const auto& e : fs::directory_iterator(run_dir / "checkpoints"))
    if (!e.is_symlink()) out.insert(e.path().filename().string());
  return out;
}

// The last non-empty line of a process's output.
std::string last_line(const fs::path& out) {
  std::ifstream f(out);
  std::string line, last;
  while (std::getline(f, line))
    if (!line.empty()) last = line;
  return last;
}

class Faults : public ::testing::Test {
 protected:
  static void SetUpTestSuite() { covar::testing::become_subreaper(); }
  void TearDown() override { covar::testing::reap_children(); }
};

// Shard 1 of steps 2 and 5 returns a NaN loss and gradient: both steps are skipped, counted and
// logged with the shard, the run carries on and ends with the same weights for 0, 1 and 2
// workers.
TEST_F(Faults, NonFiniteStepsAreSkippedTheSameWithZeroOneAndTwoWorkers) {
  const fs::path dir = temp_dir("nonfinite-skip");
  std::set<std::pair<std::string, std::string>> hashes;
  for (int w : {0, 1, 2}) {
    const fs::path run_dir = dir / ("w" + std::to_string(w));
    const fs::path out = dir / ("out" + std::to_string(w) + ".txt");
    ASSERT_EQ(run({"train", kTiny, "--workers", std::to_string(w), "--run-dir", run_dir.string(), "--no-eval",
                   "train.inject_nonfinite_steps=[2, 5]", "train.inject_nonfinite_shard=1"},
                  out),
              0)
        << read_file(out);
    EXPECT_EQ(skipped_steps(run_dir), (std::set<int64_t>{2, 5})) << "workers " << w;
    for (const auto& j : metrics_lines(run_dir))
      if (j.value("skipped", false)) {
        EXPECT_EQ(j["nonfinite_shards"], nlohmann::json::array({1})) << j.dump();
        EXPECT_EQ(j["skipped_steps"], 1) << j.dump();  // one per stage (each stage has its optimizer)
      }
    const std::string text = read_file(out);
    EXPECT_NE(
        text.find("step 2: non-finite shard 1 (samples 1..1 of the batch): loss and gradient: update not applied"),
        std::string::npos)
        << text;
    EXPECT_NE(text.find("stage refine done at step 10"), std::string::npos) << text;
    hashes.insert(final_hashes(run_dir));
  }
  EXPECT_EQ(hashes.size(), 1u);
  fs::remove_all(dir);
}

// Shard 1 of steps 3 (video_pretrain) and 5 (cotrain) returns a finite gradient of 3e38, whose
// unclipped update overflows: the optimizer has written the whole update, and with workers has
// sent it as the next version while writing (docs/training.md, "Publishing while the optimizer
// runs"), before it finds the overflow. The step is skipped, that version is never used, and the
// run ends with the same weights for 0, 1 and 2 workers (and 2 over DDS), each step's parameters
// counted once.
TEST_F(Faults, OverflowingUpdatesAreSkippedTheSameWithZeroOneAndTwoWorkers) {
  const fs::path dir = temp_dir("overflow-skip");
  std::set<std::pair<std::string, std::string>> hashes;
  // Workers through shared memory, and 2 over DDS, where all of the dropped version went out.
  for (const auto& [w, extra] : std::vector<std::pair<int, std::string>>{{0, "train.log_every=1"},
                                                                         {1, "train.log_every=1"},
                                                                         {2, "train.log_every=1"},
                                                                         {2, "dds.shared_memory=false"}}) {
    const std::string tag = std::to_string(w) + (extra.starts_with("dds") ? "-dds" : "");
    const fs::path run_dir = dir / ("w" + tag);
    const fs::path out = dir / ("out" + tag + ".txt");
    ASSERT_EQ(run({"train", kTiny, "--workers", std::to_string(w), "--run-dir", run_dir.string(), "--no-eval",
                   "train.inject_overflow_steps=[2, 5]", "train.inject_nonfinite_shard=1", extra},
                  out),
              0)
        << read_file(out);
    EXPECT_EQ(skipped_steps(run_dir), (std::set<int64_t>{2, 5})) << tag;
    const std::string text = read_file(out);
    EXPECT_NE(text.find("step 5: non-finite the update (a weight or moment overflowed): update not applied"),
              std::string::npos)
        << text;
    if (w > 0) {
      std::map<std::string, int64_t> per_stage;  // the first step's bytes_params_out, by stage
      for (const auto& j : metrics_lines(run_dir)) {
        if (!j.contains("bytes_params_out")) continue;
        const int64_t bytes = j["bytes_params_out"].get<int64_t>();
        const auto [it, fresh] = per_stage.emplace(j["stage"].get<std::string>(), bytes);
        if (j["step"] == 3 || j["step"] == 6) {  // after a skip: the dropped version's DDS chunks too
          EXPECT_EQ(bytes, extra.starts_with("dds") ? 2 * it->second : it->second) << tag << " " << j.dump();
        } else {
          EXPECT_EQ(bytes, it->second) << tag << " " << j.dump();
        }
      }
    }
    hashes.insert(final_hashes(run_dir));
  }
  EXPECT_EQ(hashes.size(), 1u);
  fs::remove_all(dir);
}

// Steps 5, 6 and 7 non-finite with train.max_nonfinite_steps = 3: the run stops with a one-line
// reason and exit 1, the last good step (4) is checkpointed with the weights an uninterrupted run
// has there, the same for 0 and 2 workers, and `--resume` without the fault finishes the run with
// the reference weights.
TEST_F(Faults, ConsecutiveNonFiniteStepsStopWithTheLastGoodStepCheckpointed) {
  const fs::path dir = temp_dir("nonfinite-stop");
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", (dir / "ref").string(), "--no-eval"}, dir / "ref.txt"),
            0);
  ASSERT_EQ(
      run({"train", kTiny, "--workers", "0", "--run-dir", (dir / "ref4").string(), "--no-eval", "--stop-at-step", "4"},
          dir / "ref4.txt"),
      0);
  const std::string ref4 = weights_hash(dir / "ref4" / "checkpoints" / "step-00000004", dir);
  for (int w : {0, 2}) {
    const fs::path run_dir = dir / ("w" + std::to_string(w));
    const fs::path out = dir / ("out" + std::to_string(w) + ".txt");
    EXPECT_EQ(run({"train", kTiny, "--workers", std::to_string(w), "--run-dir", run_dir.string(), "--no-eval",
                   "train.inject_nonfinite_steps=[5, 6, 7]", "train.max_nonfinite_steps=3"},
                  out),
              1)
        << read_file(out);
    EXPECT_EQ(last_line(out),
              "covar: 3 consecutive non-finite steps (train.max_nonfinite_steps = 3): stopped; the last good step 4 is "
              "checkpointed in " +
                  (run_dir / "checkpoints").string());
    EXPECT_EQ(skipped_steps(run_dir), (std::set<int64_t>{5, 6, 7}));
    // No periodic checkpoint (every 3: step 6) inside the run of skipped steps; never "done".
    EXPECT_EQ(checkpoint_names(run_dir), (std::set<std::string>{"step-00000003", "step-00000004"}));
    EXPECT_FALSE(fs::exists(run_dir / "stages" / "cotrain"));
    EXPECT_EQ(weights_hash(run_dir / "checkpoints" / "step-00000004", dir), ref4) << "workers " << w;
  }
  const fs::path out = dir / "resume.txt";
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", (dir / "w0").string(), "--resume", "--no-eval"}, out),
            0)
      << read_file(out);
  EXPECT_EQ(final_hashes(dir / "w0"), final_hashes(dir / "ref"));
  fs::remove_all(dir);
}

// The tiny run's final weights without a fault (--workers 0, in DIR/ref): what a faulted run must end with.
std::pair<std::string, std::string> reference_hashes(const fs::path& dir) {
  EXPECT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", (dir / "ref").string(), "--no-eval"}, dir / "ref.txt"),
            0)
      << read_file(dir / "ref.txt");
  return final_hashes(dir / "ref");
}
// The tiny run with 2 local workers, one key=value override and one fault hook (KEY=VALUE in its
// environment) in DIR/f, checked to exit 0 with the weights of a run without the fault (DIR/ref);
// returns its output.
std::string faulted_run_ends_as_reference(const fs::path& dir, const std::string& override_kv,
                                          const std::string& fault) {
  const auto ref = reference_hashes(dir);
  const fs::path out = dir / "faulted.txt";
  EXPECT_EQ(
      wait_for(spawn({"train", kTiny, "--workers", "2", "--run-dir", (dir / "f").string(), "--no-eval", override_kv},
                     out, {fault})),
      0)
      << read_file(out);
  EXPECT_EQ(final_hashes(dir / "f"), ref);
  return read_file(out);
}

// A worker that stops computing while DDS keeps its lease alive (COVAR_FAULT_STALL_WORKER: it
// blocks in the middle of step 5) is caught by the shard deadline: its shards are redone by the
// other worker, the stalled process is killed and restarted, and the run ends with the weights of
// a run without the fault.
TEST_F(Faults, StalledWorkerIsEvictedByTheShardDeadline) {
  const fs::path dir = temp_dir("stall");
  const std::string out =
      faulted_run_ends_as_reference(dir, "train.shard_deadline_seconds=2", "COVAR_FAULT_STALL_WORKER=0:5");
  EXPECT_TRUE(fs::exists(dir / "f" / "logs" / "fault-stall-worker.fired"));  // the fault happened
  EXPECT_NE(out.find("worker 0 has not returned a shard of step 5 within 2 s: stalled"), std::string::npos) << out;
  EXPECT_NE(out.find("killed stalled local worker 0"), std::string::npos) << out;
  fs::remove_all(dir);
}

// train.min_workers is a floor for the whole run: with 2 required and worker 0 killed in step 5,
// the run waits, saying so, until the restarted worker has joined, and ends with the reference
// weights.
TEST_F(Faults, MinWorkersIsAFloorForTheWholeRun) {
  const fs::path dir = temp_dir("min-workers");
  const std::string out = faulted_run_ends_as_reference(dir, "train.min_workers=2", "COVAR_FAULT_KILL_WORKER=0:5");
  EXPECT_NE(out.find("1 of train.min_workers = 2 workers: waiting for more to join"), std::string::npos) << out;
  fs::remove_all(dir);
}

// The refine stage's coarse-action table goes out once (issue 18 item 5): a worker killed in
// step 9 (refine) and restarted has none, so the coordinator publishes it again when the worker
// is ready; with min_workers = 2 the run needs that worker, and ends with the reference weights.
TEST_F(Faults, WorkerRestartedInTheRefineStageGetsTheStageTableAgain) {
  const fs::path dir = temp_dir("refine-kill");
  const std::string out = faulted_run_ends_as_reference(dir, "train.min_workers=2", "COVAR_FAULT_KILL_WORKER=0:9");
  EXPECT_TRUE(fs::exists(dir / "f" / "logs" / "fault-kill-worker.fired"));  // the fault happened
  EXPECT_NE(out.find("worker 0 is gone: its shards of step 9"), std::string::npos) << out;
  int64_t table_bytes = 0, refine_steps = 0;
  for (const auto& j : metrics_lines(dir / "f")) {
    if (!j.contains("bytes_table_out")) continue;
    table_bytes += j["bytes_table_out"].get<int64_t>();
    ++refine_steps;
  }
  EXPECT_EQ(refine_steps, 3);
  // Once at the stage's start, once more (at least) for the restarted worker.
  int64_t first = 0;
  for (const auto& j : metrics_lines(dir / "f"))
    if (j.contains("bytes_table_out") && j["stage_step"] == 1) first = j["bytes_table_out"];
  EXPECT_GT(first, 0);
  EXPECT_GE(table_bytes, 2 * first);
  fs::remove_all(dir);
}

// A worker stopped past its lease (COVAR_FAULT_STOP_WORKER: SIGSTOP of every thread, DDS's too,
// for 3 s in step 5) is dropped by the coordinator; once continued it knows it was frozen past
// its lease (or finds the coordinator gone from its side), joins again as a new worker, and the
// run (which waits for it: min_workers = 2) ends with the reference weights.
TEST_F(Faults, StoppedThenContinuedWorkerJoinsAgain) {
  const fs::path dir = temp_dir("stop-cont");
  const std::string out = faulted_run_ends_as_reference(dir, "train.min_workers=2", "COVAR_FAULT_STOP_WORKER=0:5:3000");
  EXPECT_TRUE(fs::exists(dir / "f" / "logs" / "fault-stop-worker.fired"));  // the fault happened
  EXPECT_NE(out.find("worker 0 is gone"), std::string::npos) << out;
  const std::string wlog = read_file(dir / "f" / "logs" / "worker-0.out");
  EXPECT_NE(wlog.find(", joined again as worker"), std::string::npos) << wlog;
  fs::remove_all(dir);
}

// The tiny run stopped (checkpointed) at `step` in DIR/run, with its metrics.jsonl and
// config.toml as they were then (what a refused or failed resume must leave unchanged).
struct StoppedRun {
  fs::path dir;
  std::string metrics, config;
};
StoppedRun stopped_tiny_run(const fs::path& dir, int step) {
  StoppedRun r{dir / "run", "", ""};
  EXPECT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", r.dir.string(), "--no-eval", "--stop-at-step",
                 std::to_string(step)},
                dir / "o1.txt"),
            0)
      << read_file(dir / "o1.txt");
  r.metrics = read_file(r.dir / "metrics.jsonl");
  r.config = read_file(r.dir / "config.toml");
  return r;
}

// A resume that fails (the stage's final weights have no optimizer state) changes nothing in
// the run directory: metrics.jsonl keeps its steps past the requested one, config.toml stays.
// `--resume key=value` is a plain --resume and an override, not a checkpoint path.
TEST_F(Faults, FailedResumeChangesNothingAndResumeDoesNotSwallowAnOverride) {
  const fs::path dir = temp_dir("failed-resume");
  const StoppedRun stopped = stopped_tiny_run(dir, 8);
  const fs::path& run_dir = stopped.dir;
  const std::string &metrics = stopped.metrics, &config = stopped.config;
  ASSERT_NE(metrics.find("\"step\":8"), std::string::npos);
  const fs::path out = dir / "o2.txt";
  EXPECT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", run_dir.string(), "--no-eval", "--resume",
                 (run_dir / "stages" / "cotrain").string(), "train.log_every=2"},
                out),
            1)
      << read_file(out);
  EXPECT_NE(last_line(out).find("optimizer"), std::string::npos) << read_file(out);
  EXPECT_EQ(read_file(run_dir / "metrics.jsonl"), metrics);
  EXPECT_EQ(read_file(run_dir / "config.toml"), config);

  // The override after --resume is read as one: a bad value is its error, a good one applies.
  EXPECT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", run_dir.string(), "--resume", "model.hidden=abc"}, out),
            1);
  EXPECT_NE(last_line(out).find("key 'model.hidden': expected an integer"), std::string::npos) << read_file(out);
  EXPECT_EQ(read_file(run_dir / "metrics.jsonl"), metrics);
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", run_dir.string(), "--no-eval", "--resume",
                 "train.log_every=2"},
                out),
            0)
      << read_file(out);
  EXPECT_NE(read_file(run_dir / "config.toml").find("log_every = 2"), std::string::npos);
  EXPECT_NE(read_file(out).find("resumed " + (run_dir / "checkpoints" / "step-00000008").string()), std::string::npos)
      << read_file(out);
  fs::remove_all(dir);
}

// Resuming with a config whose training keys changed is refused with the keys named and nothing
// changed on disk; logging/evaluation keys pass; --accept-config-change resumes and records it.
TEST_F(Faults, ResumeWithAChangedConfigIsRefusedUnlessAccepted) {
  const fs::path dir = temp_dir("changed-config");
  const StoppedRun stopped = stopped_tiny_run(dir, 6);
  const fs::path& run_dir = stopped.dir;
  const std::string &metrics = stopped.metrics, &config = stopped.config;
  const fs::path out = dir / "o2.txt";
  EXPECT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", run_dir.string(), "--no-eval", "--stop-at-step", "7",
                 "--resume", "seed=99", "train.shards=1", "train.log_every=3"},
                out),
            1)
      << read_file(out);
  const std::string refused = last_line(out);
  EXPECT_NE(refused.find("config.toml: --resume: the config differs from the run's in seed, train.shards"),
            std::string::npos)
      << read_file(out);
  EXPECT_EQ(refused.find("log_every"), std::string::npos) << refused;  // a safe key is not listed
  EXPECT_NE(refused.find("--accept-config-change"), std::string::npos) << refused;
  EXPECT_EQ(read_file(run_dir / "metrics.jsonl"), metrics);
  EXPECT_EQ(read_file(run_dir / "config.toml"), config);
  EXPECT_FALSE(fs::exists(run_dir / "config-changes.jsonl"));
  // Safe keys alone resume.
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", run_dir.string(), "--no-eval", "--stop-at-step", "7",
                 "--resume", "train.log_every=3", "checkpoint.every=100"},
                out),
            0)
      << read_file(out);
  EXPECT_FALSE(fs::exists(run_dir / "config-changes.jsonl"));
  // Accepted: resumes, and the run records which keys changed.
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", run_dir.string(), "--no-eval", "--stop-at-step", "8",
                 "--resume", "--accept-config-change", "train.log_every=3", "seed=99"},
                out),
            0)
      << read_file(out);
  const std::string record = read_file(run_dir / "config-changes.jsonl");
  EXPECT_NE(record.find("\"keys\":[\"seed\"]"), std::string::npos) << record;
  fs::remove_all(dir);
}

// config.toml holds every default, so a default that differs between the build that trained and
// the one that resumes is a changed key like any other. Simulated: the recorded default edited,
// and a safe key changed so that the config hash differs, as a different default would make it.
TEST_F(Faults, ResumeUnderADifferentDefaultIsRefused) {
  const fs::path dir = temp_dir("changed-default");
  const StoppedRun stopped = stopped_tiny_run(dir, 6);
  ASSERT_EQ(read_file(kTiny).find("logit_std"), std::string::npos);  // a default in this config
  const size_t at = stopped.config.find("\nlogit_std = ");
  ASSERT_NE(at, std::string::npos) << stopped.config;
  std::string edited = stopped.config;
  const size_t end = edited.find('\n', at + 1);
  edited.replace(at, end - at, "\nlogit_std = 0.5");
  { std::ofstream(stopped.dir / "config.toml") << edited; }
  const fs::path out = dir / "o2.txt";
  EXPECT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", stopped.dir.string(), "--no-eval", "--stop-at-step",
                 "7", "--resume", "train.log_every=3"},
                out),
            1)
      << read_file(out);
  EXPECT_NE(last_line(out).find("differs from the run's in flow.logit_std"), std::string::npos) << read_file(out);
  EXPECT_EQ(read_file(stopped.dir / "metrics.jsonl"), stopped.metrics);
  fs::remove_all(dir);
}

// A coordinator holds RUN/lock for its life: a second `covar train` on the directory gets one
// line naming the holder's PID and host, exits 1 and changes nothing; once the holder is killed
// (its flock goes with it) a new start takes the directory over.
TEST_F(Faults, SecondCoordinatorOnARunDirectoryIsRefused) {
  const fs::path dir = temp_dir("lock");
  const fs::path run_dir = dir / "run";
  // Held alive deterministically: one local worker, two required (train.min_workers).
  const pid_t first =
      spawn({"train", kTiny, "--workers", "1", "--run-dir", run_dir.string(), "--no-eval", "train.min_workers=2"},
            dir / "first.txt");
  ASSERT_GT(first, 0);
  const auto deadline = Clock::now() + std::chrono::seconds(120);
  while (read_file(dir / "first.txt").find("waiting for 2 worker(s)") == std::string::npos) {
    ASSERT_FALSE(covar::testing::has_exited(first)) << read_file(dir / "first.txt");
    ASSERT_LT(Clock::now(), deadline) << read_file(dir / "first.txt");
    std::this_thread::sleep_for(std::chrono::milliseconds(10));  // polling a file
  }
  const std::string lock = read_file(run_dir / "lock"), config = read_file(run_dir / "config.toml");
  char host[256] = {};
  ::gethostname(host, sizeof host - 1);
  EXPECT_EQ(lock, "pid " + std::to_string(first) + " on host " + host + "\n");

  for (const std::vector<std::string>& extra : {std::vector<std::string>{}, std::vector<std::string>{"--resume"}}) {
    std::vector<std::string> args = {"train", kTiny, "--workers", "0", "--run-dir", run_dir.string(), "--no-eval"};
    args.insert(args.end(), extra.begin(), extra.end());
    EXPECT_EQ(run(args, dir / "second.txt"), 1) << read_file(dir / "second.txt");
    EXPECT_EQ(read_file(dir / "second.txt"), "covar: run directory " + run_dir.string() +
                                                 " is in use by another covar process (pid " + std::to_string(first) +
                                                 " on host " + host +
                                                 "): wait for it to finish or stop it, or choose another directory\n");
    EXPECT_EQ(read_file(run_dir / "lock"), lock);
    EXPECT_EQ(read_file(run_dir / "config.toml"), config);
  }

  // Kill the holder and its worker, each reaped by its PID.
  const std::vector<pid_t> workers = covar::testing::child_pids(first);
  ::kill(first, SIGKILL);
  EXPECT_EQ(wait_for(first, 30), 128 + SIGKILL);
  for (pid_t w : workers) {
    ::kill(w, SIGKILL);
    covar::testing::wait_process(w, 30, "worker");
  }
  const fs::path out = dir / "third.txt";
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", run_dir.string(), "--no-eval"}, out), 0)
      << read_file(out);
  EXPECT_NE(read_file(out).find("stage refine done at step 10"), std::string::npos);
  EXPECT_EQ(read_file(run_dir / "lock").rfind("pid ", 0), 0u);
  EXPECT_NE(read_file(run_dir / "lock"), lock);
  fs::remove_all(dir);
}

// Timelines: stopped at 9 (checkpoints 7 and 9, keep_last = 2), resumed from 7 and stopped at
// 8. Step 9 belongs to the abandoned timeline: it is moved, intact, to
// checkpoints/abandoned-<time>/, retention keeps the new timeline's 7 and 8, a plain --resume
// continues from 8 (not 9), and the run ends with the reference weights.
TEST_F(Faults, ResumeToAnOlderCheckpointMovesTheAbandonedTimelineAside) {
  const fs::path dir = temp_dir("timeline");
  const fs::path run_dir = dir / "run", ckpts = run_dir / "checkpoints";
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", (dir / "ref").string(), "--no-eval"}, dir / "ref.txt"),
            0);
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", run_dir.string(), "--no-eval", "--stop-at-step", "9"},
                dir / "o1.txt"),
            0)
      << read_file(dir / "o1.txt");
  ASSERT_EQ(checkpoint_names(run_dir), (std::set<std::string>{"step-00000007", "step-00000009"}));
  const std::string old9 = weights_hash(ckpts / "step-00000009", dir);
  const fs::path out = dir / "o2.txt";
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", run_dir.string(), "--no-eval", "--resume",
                 (ckpts / "step-00000007").string(), "--stop-at-step", "8"},
                out),
            0)
      << read_file(out);
  std::set<std::string> names = checkpoint_names(run_dir);
  ASSERT_EQ(names.size(), 3u) << read_file(out);
  const std::string aside = *names.begin();  // "abandoned-..." sorts before "step-..."
  ASSERT_EQ(aside.rfind("abandoned-", 0), 0u) << aside;
  EXPECT_NE(read_file(out).find("are kept in " + (ckpts / aside).string()), std::string::npos) << read_file(out);
  names.erase(aside);
  EXPECT_EQ(names, (std::set<std::string>{"step-00000007", "step-00000008"}));
  EXPECT_EQ(fs::read_symlink(ckpts / "latest"), "step-00000008");
  EXPECT_EQ(weights_hash(ckpts / aside / "step-00000009", dir), old9);  // moved, intact, still loadable
  ASSERT_EQ(run({"ckpt", "inspect", run_dir.string()}, dir / "inspect.txt"), 0);
  EXPECT_NE(read_file(dir / "inspect.txt")
                .find("\ntimeline head: step-00000007 step-00000008\ntimeline " + aside + ": step-00000009\n"),
            std::string::npos)
      << read_file(dir / "inspect.txt");
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", run_dir.string(), "--no-eval", "--resume"}, out), 0)
      << read_file(out);
  EXPECT_NE(read_file(out).find("resumed " + (ckpts / "step-00000008").string()), std::string::npos) << read_file(out);
  EXPECT_TRUE(fs::exists(ckpts / aside / "step-00000009" / "DONE"));
  EXPECT_EQ(final_hashes(run_dir), final_hashes(dir / "ref"));
  fs::remove_all(dir);
}

// A full disk anywhere in a run (a small tmpfs, as root): the run stops with one line naming the
// file and the device's "No space left on device", leaves no temporary behind, keeps the last
// good checkpoint loadable, and once there is room, `--resume` ends with the reference weights
// (when nothing was saved yet, it says so and starts from step 0). The three sizes run out before the first
// checkpoint, in the end-of-stage save of stage 0, and in a later step checkpoint.
TEST_F(Faults, DiskFullStopsCleanlyAndResumesToTheReferenceWeights) {
  if (::geteuid() != 0) GTEST_SKIP() << "needs root to mount a tmpfs (CI runs as root)";
  const fs::path dir = temp_dir("disk-full");
  const auto ref = reference_hashes(dir);
  const std::string data = "data.path=" + (dir / "ref" / "data").string();
  for (const char* size : {"300k", "1200k", "2400k"}) {
    SCOPED_TRACE(size);
    const fs::path mnt = dir / (std::string("mnt-") + size);
    fs::create_directories(mnt);
    ASSERT_EQ(::mount("tmpfs", mnt.c_str(), "tmpfs", 0, (std::string("size=") + size).c_str()), 0)
        << "mount tmpfs: " << std::strerror(errno);
    struct Unmount {
      fs::path p;
      ~Unmount() { ::umount2(p.c_str(), MNT_DETACH); }
    } unmount{mnt};
    const fs::path run_dir = mnt / "run", out = dir / (std::string("full-") + size + ".txt");
    const int rc = run({"train", kTiny, "--workers", "2", "--run-dir", run_dir.string(), "--no-eval", data}, out);
    const std::string last = last_line(out);
    EXPECT_EQ(rc, 1) << read_file(out);
    EXPECT_TRUE(last.starts_with("covar: ") && last.find(run_dir.string()) != std::string::npos &&
                last.ends_with("No space left on device (previous checkpoints are intact)"))
        << last;
    for (const auto& e : fs::recursive_directory_iterator(run_dir))
      EXPECT_EQ(e.path().filename().string().find(".tmp"), std::string::npos) << e.path();
    const bool saved = !checkpoint_names(run_dir).empty();
    EXPECT_EQ(saved, std::string(size) != "300k");
    // Room again: the same command continues from the last good checkpoint.
    ASSERT_EQ(::mount("tmpfs", mnt.c_str(), "tmpfs", MS_REMOUNT, "size=64m"), 0) << std::strerror(errno);
    ASSERT_EQ(
        run({"train", kTiny, "--workers", "2", "--run-dir", run_dir.string(), "--no-eval", data, "--resume"}, out), 0)
        << read_file(out);
    EXPECT_EQ(read_file(out).find("--resume: no checkpoint was saved in") != std::string::npos, !saved)
        << read_file(out);
    EXPECT_EQ(final_hashes(run_dir), ref);
  }
  fs::remove_all(dir);
}

}  // namespace
