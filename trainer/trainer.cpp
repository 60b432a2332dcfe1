#include "trainer/trainer.h"

#include <fcntl.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>
#include <xxhash.h>

#include <fmt/ranges.h>
#include <spdlog/spdlog.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <bit>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <limits>
#include <map>
#include <optional>
#include <set>
#include <thread>

#include "checkpoints/checkpoint.h"
#include "checkpoints/weights_hash.h"
#include "comm/netplan.h"
#include "core/config_file.h"
#include "core/dir_lock.h"
#include "core/error.h"
#include "core/file_io.h"
#include "core/log.h"
#include "core/parallel.h"
#include "core/spawn.h"
#include "data/generate.h"
#include "report/report.h"
#include "trainer/evaluate.h"
#include "trainer/run_config.h"
#include "trainer/run_dir.h"
#include "worker/worker.h"

extern char** environ;

namespace covar {
namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

namespace {

std::atomic<int> g_signal{0};
void on_signal(int sig) {
  g_signal.store(sig);
}

// ---- progress -----------------------------------------------------------------------------------

class Progress {
 public:
  Progress(bool enabled, int64_t total, int64_t from)
      : enabled_(enabled),
        tty_(::isatty(STDERR_FILENO)),
        total_(total),
        from_(from),
        start_(Clock::now()),
        last_(start_) {}
  void update(const std::string& stage, int64_t step, double loss, double lv, double la, double sps) {
    if (!enabled_) return;
    const auto now = Clock::now();
    const double elapsed = std::chrono::duration<double>(now - start_).count();
    const int64_t done = step - from_;
    const double eta = done > 0 ? elapsed / done * double(total_ - step) : 0;
    const std::string line =
        fmt::format("[{}] step {}/{}  loss {:.4f} (video {:.4f} action {:.4f})  {:.2f} samples/s  ETA {}", stage, step,
                    total_, loss, lv, la, sps, format_eta(eta));
    if (tty_) {
      std::fprintf(stderr, "\r%s\x1b[K", line.c_str());
    } else if (std::chrono::duration<double>(now - last_).count() >= 5.0 || step == total_) {
      std::fprintf(stderr, "%s\n", line.c_str());
      last_ = now;
    }
    std::fflush(stderr);
  }
  void message(const std::string& text) {
    if (tty_ && enabled_) std::fprintf(stderr, "\r\x1b[K");
    std::fprintf(stderr, "%s\n", text.c_str());
    std::fflush(stderr);
  }
  static std::string format_eta(double s) {
    if (!std::isfinite(s) || s < 0) return "?";
    const int64_t t = int64_t(s + 0.5);
    return t >= 3600 ? fmt::format("{}h{:02}m", t / 3600, t / 60 % 60) : fmt::format("{}m{:02}s", t / 60, t % 60);
  }

 private:
  bool enabled_, tty_;
  int64_t total_, from_;
  Clock::time_point start_, last_;
};

// ---- local worker processes ---------------------------------------------------------------------

class LocalWorkers {
 public:
  void start(const std::string& exe, const RunDir& dir, int n, int threads) {
    exe_ = exe;
    dir_ = dir;
    threads_ = threads;
    for (int i = 0; i < n; ++i) pids_.push_back(spawn(i));
  }
  bool ours(int64_t pid) const { return std::find(pids_.begin(), pids_.end(), pid_t(pid)) != pids_.end(); }
  // SIGKILLs pid if it is one of these workers (a stalled one); restart_dead() reaps it.
  bool kill_if_ours(pid_t pid) {
    for (pid_t p : pids_)
      if (p > 0 && p == pid) return ::kill(p, SIGKILL) == 0;
    return false;
  }
  // Local workers that exited (crashed, killed) are started again, at most `budget` times in
  // all; returns how many were restarted.
  int restart_dead() {
    int n = 0;
    for (size_t i = 0; i < pids_.size(); ++i) {
      int status = 0;
      if (pids_[i] <= 0 || ::waitpid(pids_[i], &status, WNOHANG) != pids_[i]) continue;
      pids_[i] = -1;  // reaped
      if (restarts_ < kRestartBudget) {
        pids_[i] = spawn(int(i));
        ++restarts_, ++n;
      }
    }
    return n;
  }

 private:
  static constexpr int kRestartBudget = 8;
  pid_t spawn(int i) {
    const std::string out = (dir_.logs() / fmt::format("worker-{}.out", i)).string();
    const std::vector<std::string> args = {
        exe_,          "worker",         "--join", dir_.root.string(), "--threads", std::to_string(threads_),
        "--worker-id", std::to_string(i)};
    std::string err;
    const pid_t pid = spawn_logged(args, out, true, &err);
    if (pid < 0) fail("cannot start worker {} ({}): {}", i, exe_, err);
    return pid;
  }

 public:
  // Waits for every child (they exit on the shutdown control or when the coordinator is gone);
  // a child still running after the grace period is killed. Every child is reaped by its PID.
  // admitted: the PIDs the coordinator knows as ready workers; any other child (one still
  // joining, e.g. just restarted) cannot hear the shutdown control and gets SIGTERM at once.
  void stop(double grace_seconds, const std::set<int64_t>& admitted = {}) {
    const auto deadline = Clock::now() + std::chrono::duration<double>(grace_seconds);
    for (pid_t pid : pids_)
      if (pid > 0 && !admitted.contains(pid)) ::kill(pid, SIGTERM);
    for (pid_t pid : pids_) {
      if (pid <= 0) continue;
      int status = 0;
      for (;;) {
        const pid_t r = ::waitpid(pid, &status, WNOHANG);
        if (r == pid || r < 0) break;
        if (Clock::now() >= deadline) {
          ::kill(pid, SIGKILL);
          ::waitpid(pid, &status, 0);
          break;
        }
        std::this_thread::sleep_for(std::chrono::milliseconds(20));  // bounded wait for exit, not synchronisation
      }
    }
    pids_.clear();
  }
  ~LocalWorkers() { stop(0.0); }

 private:
  std::vector<pid_t> pids_;
  std::string exe_;
  RunDir dir_;
  int threads_ = 1;
  int restarts_ = 0;
};

// ---- the coordinator ----------------------------------------------------------------------------

struct StageModel {
  StageKind kind;
  std::unique_ptr<CovarModel<float>> covar;
  std::unique_ptr<RefineModel<float>> refine;
  ParamArena<float>& arena() { return covar ? covar->arena() : refine->arena(); }
};

// A shard whose loss or gradient was not finite (the step is then skipped).
struct BadShard {
  uint32_t shard;
  bool loss, grad;
};

// The step's reduction: the shards' gradients added in shard order straight into the model's
// gradient buffer, so the sum is bitwise the same for any worker count; the NaN/Inf test rides
// along in the same pass.
class ShardReduction {
 public:
  explicit ShardReduction(std::span<float> grads) : grads_(grads) { std::fill(grads_.begin(), grads_.end(), 0.0f); }
  void add(uint32_t shard, std::span<const float> g, const ShardLoss& l) {
    uint32_t nonfinite = 0;
    for (size_t i = 0; i < grads_.size(); ++i) {
      grads_[i] += g[i];
      nonfinite |= nonfinite_bit(g[i]);
    }
    loss_.add(l);
    const bool loss_ok = std::all_of(l.sum.begin(), l.sum.end(), [](double v) { return std::isfinite(v); });
    if (!loss_ok || nonfinite != 0) bad_.push_back({shard, !loss_ok, nonfinite != 0});
  }
  // The workers' chain did the adding: its total is the gradient; the reports (in shard order)
  // give the loss and which shards were not finite.
  void take_total(std::span<const float> sum, std::span<const comm::ShardReport> reports) {
    std::copy(sum.begin(), sum.end(), grads_.begin());
    for (const comm::ShardReport& r : reports) {
      loss_.add(r.loss);
      const bool loss_ok = std::all_of(r.loss.sum.begin(), r.loss.sum.end(), [](double v) { return std::isfinite(v); });
      if (!loss_ok || r.nonfinite) bad_.push_back({r.shard, !loss_ok, r.nonfinite});
    }
  }
  const ShardLoss& loss() const { return loss_; }
  const std::vector<BadShard>& bad() const { return bad_; }

 private:
  std::span<float> grads_;
  ShardLoss loss_;
  std::vector<BadShard> bad_;
};

// One training step as the run records it: what the optimizer did, the shards' loss, and the
// wall time split four ways (docs/training.md, "Step timing"; they add up to seconds).
struct StepResult {
  bool interrupted = false;  // a signal arrived during the shards: nothing was applied
  StepReport rep;
  ShardLoss loss;
  std::vector<BadShard> bad;
  double lr = 0, seconds = 0, compute = 0, transfer = 0, aggregate = 0, optimizer = 0;
  uint64_t bytes_params_out = 0, bytes_table_out = 0, bytes_grads_in = 0;
};

// How a stage's loop ended.
enum class StageEnd { kDone, kInterrupted, kStopped };

class Coordinator {
 public:
  Coordinator(const TrainOptions& opt, RunConfig rc) : opt_(opt), rc_(std::move(rc)) {}
  int run();

 private:
  // A stage's model, EMA and optimizer loaded from the checkpoint being resumed.
  struct Resumed {
    StageModel m;
    std::unique_ptr<AdamW> opt;
    std::unique_ptr<Ema> ema;
  };
  // The resumed checkpoint's stage state, loaded before the run directory changes (a resume that
  // fails changes nothing); sets step_, si and stage_step. Empty for a fresh run.
  std::optional<Resumed> load_resumed(size_t& si, int64_t& stage_step);
  // The transport and the workers: local ones, and with dds.listen, workers from other hosts.
  void start_workers();
  StageEnd run_stage(size_t si, int64_t stage_step, std::optional<Resumed>& loaded);
  // One optimizer step of stage si at stage_step: shards, reduction, update (or skip), EMA.
  StepResult train_step(const StageConfig& sc, StageKind k, StageModel& m, AdamW& opt, Ema* ema, int64_t stage_step,
                        int64_t nonfinite_run);
  void log_step(const StageConfig& sc, StageKind k, int64_t stage_step, const StepResult& r, const AdamW& opt,
                nlohmann::json& last_metrics);
  void prepare_run_dir();
  void prepare_data();
  StageModel make_model(StageKind k) const;
  void init_stage(size_t si, StageModel& m);
  // The inference weights (EMA per ema.use_for_inference) of checkpoint `ckpt`, tensors whose
  // names start with one of `prefixes`.
  void load_weights_by_name(const fs::path& ckpt, ParamArena<float>& into, const std::vector<std::string>& prefixes);
  // One distributed or in-process round: every shard of link step `ls` at `pub`. Calls
  // on_shard(shard, span) in shard order once all are in. Sets compute_s_ (shard computation on
  // the critical path: the largest per-worker sum of reported shard compute times; in-process,
  // the shards' computation) and aggregate_s_ (the time spent in on_shard).
  // With on_total and train.reduce = "workers", the workers reduce along a chain and on_total(sum,
  // reports in shard order) is called instead (on_shard is then used only if the chain is given up).
  using OnShard = std::function<void(uint32_t, std::span<const float>, const ShardLoss&)>;
  using OnTotal = std::function<void(std::span<const float>, std::span<const comm::ShardReport>)>;
  void run_shards(const Job& job, StageKind k, std::span<const float> pub, const OnShard& on_shard,
                  const OnTotal& on_total = {});
  // The chain of a step (CoordinatorLink::assign_chain): the usable workers by id, each with a
  // contiguous, balanced range of shards; empty when the coordinator reduces this step.
  std::vector<comm::CoordinatorLink::ChainPart> plan_chain(const std::vector<comm::WorkerInfo>& ws, size_t floats);
  void make_coarse_table(int64_t s);
  TrainState state_for(const StageModel& m, size_t si, int64_t stage_step, const nlohmann::json& metrics) const;
  void save_checkpoint(StageModel& m, AdamW& opt, Ema* ema, size_t si, int64_t stage_step,
                       const nlohmann::json& metrics);
  void shutdown_workers();
  // An evaluation's line in metrics.jsonl, then report.html refreshed (it draws that line).
  void log_eval(const std::optional<EvalResult>& r);

  TrainOptions opt_;
  RunConfig rc_;
  RunDir dir_;
  DirLock lock_;  // RUN/lock, held for the run's life
  std::string config_text_, config_hash_;
  std::unique_ptr<data::Dataset> ds_;
  std::unique_ptr<JobRunner> runner_;
  std::unique_ptr<comm::CoordinatorLink> link_;
  LocalWorkers children_;
  std::unique_ptr<MetricsLog> metrics_;
  std::unique_ptr<CheckpointManager> ckpt_;
  std::vector<float> coarse_;  // refine stage: coarse actions of the refine episodes
  // The stage table of a training job of stage k (the refine stage's coarse_; else empty), its
  // version (a new one whenever coarse_ is made or loaded) and the version last published.
  std::span<const float> table_for(StageKind k, const Job& job) const {
    return k == StageKind::kRefine && !job.coarse() ? std::span<const float>(coarse_) : std::span<const float>();
  }
  uint64_t table_version_ = 0, table_sent_ = 0;
  std::vector<float> shard_buf_, pub_;
  size_t p_max_ = 0;
  int64_t step_ = 0;                        // optimizer updates applied in the run
  double compute_s_ = 0, aggregate_s_ = 0;  // of the last run_shards (docs/training.md, "Step timing")
  bool warned_reduce_buffer_ = false;
  bool chain_off_ = false;      // the workers could not reach each other: the coordinator reduces
  std::set<uint32_t> stalled_;  // workers evicted for missing a shard deadline (until they rejoin)
  DataSpec data_spec_;          // how workers find and verify the dataset (worker/worker.h)
  // Workers admitted with another build (--accept-build-mismatch): appended to
  // RUN/build-mismatches.jsonl, which the report shows (the bitwise guarantee is void).
  void record_build_mismatches(const std::vector<comm::BuildMismatch>& m);
  // Recent shard compute times (s) for the automatic deadline: [0] training, [1] sampling shards.
  std::array<std::vector<double>, 2> shard_times_;
  double shard_deadline(bool prep) const;
  std::optional<fs::path> resume_from_;
  TrainState resumed_;
  std::vector<std::string> accepted_changes_;  // --accept-config-change: recorded once loaded
  void check_config_change();
  std::unique_ptr<Progress> progress_;
};

void Coordinator::prepare_run_dir() {
  dir_.root = opt_.run_dir.empty() ? fs::path("runs") / rc_.name : fs::path(opt_.run_dir);
  if (opt_.resume && opt_.resume_path.empty() && !fs::is_directory(dir_.root))
    fail("{}: --resume: no such run directory", dir_.root.string());
  // Before anything is read or written: a second coordinator on this directory stops here.
  lock_ = DirLock::acquire(dir_.root, "run directory");
  if (opt_.resume) {
    if (!opt_.resume_path.empty()) {
      resume_from_ = resolve_checkpoint(opt_.resume_path);
    } else {
      CheckpointManager probe(dir_.checkpoints());
      resume_from_ = probe.find_latest_valid();
      if (!resume_from_ && !probe.scan(false).empty())
        fail("{}: --resume: no valid checkpoint to resume from", dir_.checkpoints().string());
    }
  }
  if (resume_from_) {
    resumed_ = read_checkpoint_state(*resume_from_);
    if (resumed_.config_hash != config_hash_) check_config_change();
  } else {
    // Nothing was ever saved (the run stopped before its first checkpoint): --resume starts
    // from step 0, as PyTorch trainers' "resume from the last checkpoint if there is one" does.
    if (opt_.resume) {
      progress_->message(
          fmt::format("--resume: no checkpoint was saved in {}: starting from step 0", dir_.checkpoints().string()));
      opt_.resume = false;
    }
    ensure_fresh_start(dir_.root);
  }
  dir_.create();
  // A resume writes the config only once its checkpoint has loaded (run()): one that fails
  // changes nothing.
  if (!opt_.resume) write_file_atomic(dir_.config(), config_text_);
}

// Keys a resume may change freely: they decide what is logged, evaluated, sampled and kept,
// never a weight (every random draw is a function of seed, stage, step and sample); and the
// fault-injection keys, whose removal is how a run stopped by an injected fault is resumed.
const std::vector<std::string> kResumeSafeKeys = {"name",
                                                  "train.log_every",
                                                  "train.eval_every",
                                                  "train.eval_episodes",
                                                  "train.sample_episodes",
                                                  "train.lease_seconds",
                                                  "train.shard_deadline_seconds",
                                                  "train.min_workers",
                                                  "train.checkpoint_on_interrupt",
                                                  "train.max_nonfinite_steps",
                                                  "train.inject_nonfinite_steps",
                                                  "train.inject_nonfinite_shard",
                                                  "eval",
                                                  "sample",
                                                  "checkpoint",
                                                  "dds"};

void Coordinator::check_config_change() {
  // The config the checkpoint was trained under: the run directory's config.toml (rewritten at
  // every start), else that of the run the checkpoint belongs to.
  fs::path prev = dir_.config();
  if (!fs::exists(prev)) prev = resume_from_->parent_path().parent_path() / "config.toml";
  std::vector<std::string> changed;
  if (!fs::exists(prev)) {
    changed.push_back(fmt::format("(unknown: no config.toml beside {}; config hash {} vs {})", resume_from_->string(),
                                  resumed_.config_hash, config_hash_));
  } else {
    toml::table before;
    try {
      before = toml::parse_file(prev.string());
    } catch (const toml::parse_error& e) {
      fail("{}: --resume: cannot read the run's config: {}", prev.string(), e.description());
    }
    // A config.toml written before defaults were filled in is read with this build's defaults.
    try {
      before = parse_run_config(before, prev.string()).resolved;
    } catch (const Error&) {
      // Not a valid run config for this build: compared as written, so the difference shows.
    }
    // The data paths as prepare_data() writes them (absolute).
    toml::table now = rc_.resolved;
    if (!now.contains("data")) now.insert("data", toml::table{});
    now["data"].as_table()->insert_or_assign(
        "path", fs::absolute(rc_.data.path.empty() ? dir_.data() : fs::path(rc_.data.path)).string());
    if (!rc_.data.text_embeddings.empty())
      now["data"].as_table()->insert_or_assign("text_embeddings", fs::absolute(rc_.data.text_embeddings).string());
    const auto all = config_differences(before, now);
    const auto risky = config_differences(before, now, kResumeSafeKeys);
    if (all.size() > risky.size())
      spdlog::info("resuming with changed settings that do not affect training: {}",
                   fmt::join(config_differences(before, now, risky), ", "));
    changed = risky;
  }
  if (changed.empty()) return;
  if (!opt_.accept_config_change)
    fail(
        "{}: --resume: the config differs from the run's in {} (changes the training); resume with "
        "the run's config, or pass --accept-config-change",
        prev.string(), fmt::join(changed, ", "));
  spdlog::warn(
      "resuming with a changed config (--accept-config-change): {}; the run no longer matches "
      "a run from scratch with either config",
      fmt::join(changed, ", "));
  accepted_changes_ = changed;
}

void Coordinator::prepare_data() {
  std::string path = rc_.data.path;
  if (path.empty()) {
    path = dir_.data().string();
    if (!fs::exists(dir_.data() / "manifest.json")) {
      data::GenerateOptions g = rc_.data.generate;
      g.out = path;
      progress_->message(fmt::format("generating simulator demos into {} ...", path));
      const auto rep = data::generate_dataset(g, [&](int t, int nt, int e, int ne, const std::string& task) {
        if (e == ne) progress_->message(fmt::format("  task {}/{} {}: {} episodes", t + 1, nt, task, ne));
      });
      progress_->message(fmt::format("generated {} episodes, {} frames", rep.episodes, rep.frames));
    }
  }
  path = fs::absolute(path).string();
  ds_ = std::make_unique<data::Dataset>(data::open_dataset(path));
  // Workers read the dataset from the same absolute path.
  if (!rc_.resolved.contains("data")) rc_.resolved.insert("data", toml::table{});
  rc_.resolved["data"].as_table()->insert_or_assign("path", path);
  if (!rc_.data.text_embeddings.empty()) {
    rc_.job.text_embeddings = fs::absolute(rc_.data.text_embeddings).string();
    rc_.resolved["data"].as_table()->insert_or_assign("text_embeddings", rc_.job.text_embeddings);
  }
  rc_.job.data_path = path;
  data_spec_ = DataSpec{rc_.data.path.empty() ? "generated" : "files", path, hex64(data::content_hash(*ds_))};
  config_text_ = to_toml_string(rc_.resolved);
  runner_ = std::make_unique<JobRunner>(rc_.job, *ds_);
}

StageModel Coordinator::make_model(StageKind k) const {
  StageModel m{k, nullptr, nullptr};
  if (k == StageKind::kRefine)
    m.refine = std::make_unique<RefineModel<float>>(rc_.refine, rc_.model);
  else
    m.covar = std::make_unique<CovarModel<float>>(rc_.job.model_for(k));
  return m;
}

void Coordinator::load_weights_by_name(const fs::path& ckpt, ParamArena<float>& into,
                                       const std::vector<std::string>& prefixes) {
  InitFromConfig ic = inference_weights(ckpt, rc_.ema.for_inference());
  // Everything the source does not have is new here (the action branch, coupling, head).
  for (const auto& e : into.entries()) {
    bool keep = false;
    for (const auto& p : prefixes) keep |= e.name.rfind(p, 0) == 0;
    if (!keep) ic.allow_missing.push_back(e.name);
  }
  const InitReport r = init_from(ic, into);
  progress_->message(fmt::format("initialised {} tensors from {}", r.loaded, r.source));
}

void Coordinator::init_stage(size_t si, StageModel& m) {
  const StageKind k = m.kind;
  if (m.covar)
    m.covar->init_parameters(rc_.seed + 1000 * uint64_t(k));
  else
    m.refine->init_parameters(rc_.seed + 1000 * uint64_t(k));
  const bool first = si == 0;
  if (k == StageKind::kCotrain && !first && rc_.stages[si - 1].name == "video_pretrain") {
    // The video DiT (and text encoder) start from the pretrain stage's final weights (its EMA
    // with ema.use_for_inference).
    load_weights_by_name(dir_.stages() / "video_pretrain", m.arena(), {"video.", "text."});
  } else if (first && !rc_.init.from.empty() && k != StageKind::kRefine) {
    const InitReport r = init_from(rc_.init, m.arena());
    progress_->message(fmt::format("init.from: {} tensors from {}", r.loaded, r.source));
  }
}

void Coordinator::run_shards(const Job& job, StageKind k, std::span<const float> pub, const OnShard& on_shard,
                             const OnTotal& on_total) {
  const uint64_t ls = job.link_step();
  const uint32_t S = uint32_t(rc_.train.shards);
  auto seconds_since = [](Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); };
  compute_s_ = aggregate_s_ = 0;
  if (!link_) {
    shard_buf_.resize(p_max_);
    for (uint32_t s = 0; s < S; ++s) {
      ShardLoss loss;
      const auto tc = Clock::now();
      if (job.coarse())
        runner_->sample_coarse(s, pub, shard_buf_);
      else
        loss = runner_->train_shard(k, job.step, s, pub, table_for(k, job), shard_buf_);
      compute_s_ += seconds_since(tc);
      const auto ta = Clock::now();
      on_shard(s, shard_buf_, loss);
      aggregate_s_ += seconds_since(ta);
    }
    return;
  }
  // Only what this job needs goes out, and only its result comes back (issue 18 item 5).
  const std::span<const float> out = pub.first(runner_->published_floats(k, job.coarse()));
  // The stage table goes out once (table_sent_), and again with the parameters for late joiners.
  const std::span<const float> table = table_for(k, job);
  const uint64_t table_version = table.empty() ? 0 : table_version_;
  auto publish = [&](bool again) {
    if (table_version != 0 && (again || table_sent_ != table_version)) {
      link_->publish_table(table_version, table);
      table_sent_ = table_version;
    }
    link_->publish_parameters(ls, out);
  };
  publish(false);
  link_->begin_step(ls, runner_->result_floats(k, job.coarse()));
  std::map<uint32_t, uint32_t> owner;                 // shard -> worker
  std::map<uint32_t, Clock::time_point> assigned_at;  // shard -> when it was last assigned
  std::vector<std::optional<comm::ShardGradient>> done(S);
  auto usable = [&] {
    auto ws = link_->workers();
    std::erase_if(ws, [&](const comm::WorkerInfo& w) { return stalled_.contains(w.worker_id); });
    return ws;
  };
  // train.min_workers is a floor for the whole run: below it, no shard is assigned and the run
  // waits (60 s at a time) for workers to join or restart.
  const size_t floor = size_t(std::max(1, rc_.train.min_workers));
  auto assign_all = [&](const std::vector<uint32_t>& shards) {
    auto ws = usable();
    while (ws.size() < floor) {
      if (const int n = children_.restart_dead())
        progress_->message(fmt::format("restarted {} local worker(s) that had exited", n));
      const std::string join = "`covar worker --join " + dir_.root.string() + "`";
      progress_->message(ws.empty() ? "no live workers: waiting for one to join (" + join + ")"
                                    : fmt::format("{} of train.min_workers = {} workers: waiting for more to join ({})",
                                                  ws.size(), floor, join));
      link_->wait_for_workers(stalled_.size() + floor, comm::Millis(60000));
      ws = usable();
      if (g_signal.load()) return;
      if (ws.empty()) fail("no worker joined within 60 s: giving up at step {}", job.step);
      if (ws.size() < floor)
        fail("only {} of train.min_workers = {} workers for 60 s: giving up at step {}", ws.size(), floor, job.step);
      publish(true);
    }
    std::map<uint32_t, std::vector<uint32_t>> per;
    for (size_t i = 0; i < shards.size(); ++i) per[ws[i % ws.size()].worker_id].push_back(shards[i]);
    for (auto& [w, list] : per) {
      if (!link_->assign(w, uint32_t(k), ls, list, job.tag(table_version)))
        continue;  // gone meanwhile: picked up by the gone event
      for (uint32_t s : list) owner[s] = w, assigned_at[s] = Clock::now();
    }
  };
  std::vector<uint32_t> all(S);
  for (uint32_t s = 0; s < S; ++s) all[s] = s;
  // The workers reduce when they can (train.reduce = "workers"): one chain per step; a worker of
  // it lost or stalled gives the chain up, and the step's shards are then collected one by one.
  const size_t floats = runner_->result_floats(k, job.coarse());
  std::vector<std::optional<comm::ShardReport>> reports(S);
  std::optional<comm::ReducedGradient> total;
  size_t reported = 0;
  Clock::time_point last_report = Clock::now();
  bool chain = false;
  if (on_total && rc_.train.reduce == ReduceKind::kWorkers && !chain_off_) {
    const auto parts = plan_chain(usable(), floats);
    if (!parts.empty() && parts.size() >= std::min<size_t>(floor, S) &&
        link_->assign_chain(uint32_t(k), ls, parts, job.tag(table_version))) {
      chain = true;
      for (const auto& p : parts)
        for (uint32_t s = p.first; s < p.end; ++s) owner[s] = p.worker_id, assigned_at[s] = Clock::now();
    }
  }
  if (!chain) assign_all(all);
  auto is_done = [&](uint32_t s) { return chain ? reports[s].has_value() : done[s].has_value(); };
  auto give_up_chain = [&](const std::string& why) {
    progress_->message(
        fmt::format("step {}: {}: the workers' reduction is given up for this step, its shards are "
                    "collected one by one",
                    job.step, why));
    link_->abandon_chain();
    chain = false;
    std::fill(reports.begin(), reports.end(), std::nullopt);
    reported = 0;
    total.reset();
    owner.clear();
  };
  // Fault injection for the tests: COVAR_FAULT_KILL_COORDINATOR=STEP kills the coordinator in
  // the middle of global step STEP (parameters published, shards assigned).
  if (const char* f = std::getenv("COVAR_FAULT_KILL_COORDINATOR"); f && !job.coarse() && job.step == std::atoll(f))
    ::raise(SIGKILL);
  size_t remaining = S;
  while (chain ? (reported < S || !total) : remaining > 0) {
    if (g_signal.load()) return;
    const comm::CoordinatorEvents ev = link_->poll(comm::Millis(500));
    for (const auto& g : ev.shards)
      if (!chain && g.shard < S && !done[g.shard]) {
        done[g.shard] = g;
        --remaining;
      }
    if (chain) {
      for (const auto& r : ev.reports)
        if (r.shard < S && !reports[r.shard]) reports[r.shard] = r, ++reported, last_report = Clock::now();
      for (const auto& t : ev.reduced) total = t;
    }
    record_build_mismatches(ev.mismatched);
    if (!ev.ready.empty()) publish(true);                        // a late joiner gets this version too
    for (const auto& w : ev.ready) stalled_.erase(w.worker_id);  // rejoined (a restarted local worker, say)
    std::vector<uint32_t> lost;
    if (!ev.gone.empty())
      if (const int n = children_.restart_dead())
        progress_->message(fmt::format("restarted {} local worker(s) that had exited", n));
    bool chain_broken = false;
    for (uint32_t w : ev.gone) {
      progress_->message(fmt::format("worker {} is gone: its shards of step {} are redone elsewhere", w, job.step));
      for (auto& [s, o] : owner) {
        if (o == w) chain_broken = chain_broken || chain;  // even its reported shards: their sum is lost
        if (o == w && !is_done(s)) lost.push_back(s);
      }
    }
    // A worker alive to DDS but past a shard's deadline is stalled: evicted, its shards redone
    // elsewhere; a local one is killed (and restarted by restart_dead()). Whichever copy of a
    // shard arrives first is taken: both are bitwise the same.
    const double deadline = shard_deadline(job.coarse());
    std::set<uint32_t> late;
    for (const auto& [s, o] : owner)
      if (!is_done(s) && !stalled_.contains(o) && seconds_since(assigned_at[s]) > deadline) late.insert(o);
    for (uint32_t w : late) {
      progress_->message(
          fmt::format("worker {} has not returned a shard of step {} within {:.0f} s: stalled, its "
                      "shards are redone elsewhere",
                      w, job.step, deadline));
      stalled_.insert(w);
      for (const auto& info : link_->workers())
        if (info.worker_id == w && children_.kill_if_ours(pid_t(info.pid)))
          progress_->message(fmt::format("killed stalled local worker {} (pid {}); it is restarted", w, info.pid));
      for (auto& [s, o] : owner)
        if (o == w && !is_done(s)) lost.push_back(s);
    }
    if (!late.empty())
      if (const int n = children_.restart_dead())
        progress_->message(fmt::format("restarted {} local worker(s) that had exited", n));
    if (chain) {
      const bool total_late = reported == S && !total && seconds_since(last_report) > deadline;
      if (!ev.unreachable.empty()) {
        chain_off_ = true;
        give_up_chain(
            fmt::format("worker {} cannot reach the next worker of the chain directly (workers on other "
                        "hosts must discover each other: docs/multihost.md); the coordinator reduces from "
                        "now on",
                        ev.unreachable.front()));
        lost = all;
      } else if (chain_broken || !lost.empty() || total_late) {
        give_up_chain(total_late ? fmt::format("the chain's total did not come within {:.0f} s", deadline)
                                 : std::string("a worker of the chain was lost"));
        lost = all;
      } else {
        continue;
      }
    }
    // Shards whose worker was never able to take them are reassigned too.
    for (uint32_t s = 0; s < S; ++s)
      if (!done[s] && !owner.contains(s) && std::find(lost.begin(), lost.end(), s) == lost.end()) lost.push_back(s);
    if (!lost.empty()) {
      for (uint32_t s : lost) owner.erase(s);
      assign_all(lost);
    }
  }
  // Compute on the critical path: each worker computes its shards one after another, the
  // workers in parallel; only the accepted copy of a shard counts.
  std::map<uint32_t, double> per_worker;
  auto& times = shard_times_[job.coarse() ? 1 : 0];
  for (uint32_t s = 0; s < S; ++s) {
    const auto w = chain ? reports[s]->worker_id : done[s]->worker_id;
    const double t = chain ? reports[s]->loss.compute_seconds : done[s]->loss.compute_seconds;
    per_worker[w] += t;
    times.push_back(t);
  }
  if (times.size() > 256) times.erase(times.begin(), times.end() - 256);
  for (const auto& [w, t] : per_worker) compute_s_ = std::max(compute_s_, t);
  const auto ta = Clock::now();
  if (chain) {
    std::vector<comm::ShardReport> in_order(S);
    for (uint32_t s = 0; s < S; ++s) in_order[s] = *reports[s];
    on_total(total->grad, in_order);
  } else {
    for (uint32_t s = 0; s < S; ++s) on_shard(s, done[s]->grad, done[s]->loss);
  }
  aggregate_s_ = seconds_since(ta);
}

std::vector<comm::CoordinatorLink::ChainPart> Coordinator::plan_chain(const std::vector<comm::WorkerInfo>& ws,
                                                                      size_t floats) {
  const uint32_t S = uint32_t(rc_.train.shards);
  const uint32_t W = uint32_t(std::min<size_t>(ws.size(), S));
  if (W == 0) return {};
  // A worker after the first keeps its shards' gradients until its predecessor's sum comes.
  const double keep_mib = double((S + W - 1) / W) * double(floats) * sizeof(float) / double(1 << 20);
  if (W > 1 && keep_mib > rc_.train.reduce_buffer_mib) {
    if (!warned_reduce_buffer_) {
      warned_reduce_buffer_ = true;
      progress_->message(
          fmt::format("the workers' reduction would keep {:.0f} MiB per worker, over "
                      "train.reduce_buffer_mib = {}: the coordinator reduces instead",
                      keep_mib, rc_.train.reduce_buffer_mib));
    }
    return {};
  }
  std::vector<comm::CoordinatorLink::ChainPart> parts(W);
  for (uint32_t i = 0; i < W; ++i)
    parts[i] = {ws[i].worker_id, uint32_t(uint64_t(i) * S / W), uint32_t(uint64_t(i + 1) * S / W)};
  return parts;
}

double Coordinator::shard_deadline(bool prep) const {
  if (rc_.train.shard_deadline_seconds > 0) return rc_.train.shard_deadline_seconds;
  const auto& times = shard_times_[prep ? 1 : 0];
  if (times.empty()) return 600.0;  // nothing measured yet of this kind (the first step warms up)
  std::vector<double> t = times;
  std::nth_element(t.begin(), t.begin() + t.size() / 2, t.end());
  return std::max(30.0, 20.0 * t[t.size() / 2]);
}

void Coordinator::make_coarse_table(int64_t s) {
  const size_t per = size_t(rc_.model.action_steps) * rc_.model.action_dim;
  coarse_.assign(runner_->coarse_table_floats(), 0.0f);
  StageModel cot = make_model(StageKind::kCotrain);
  InitFromConfig ic = rc_.init;               // a run that starts at refine: init.from names the co-trained model
  if (fs::exists(dir_.stages() / "cotrain"))  // the co-training stage's EMA with ema.use_for_inference
    ic = inference_weights(dir_.stages() / "cotrain", rc_.ema.for_inference());
  if (ic.from.empty())
    fail("stage 'refine' samples coarse actions from a co-trained model: run 'cotrain' first or set init.from");
  init_from(ic, cot.arena());
  progress_->message(fmt::format("refine: sampling coarse actions of {} training clips ({} steps each, {} weights) ...",
                                 runner_->refine_pairs(), rc_.sample.steps, ic.weights));
  pub_.assign(p_max_, 0.0f);
  std::copy(cot.arena().params().begin(), cot.arena().params().end(), pub_.begin());
  run_shards(Job{JobKind::kCoarse, s}, StageKind::kCotrain, pub_,
             [&](uint32_t shard, std::span<const float> out, const ShardLoss&) {
               const auto [b, e] = runner_->coarse_chunk(shard);
               std::copy_n(out.begin(), size_t(e - b) * per, coarse_.begin() + size_t(b) * per);
             });
  ++table_version_;
}

TrainState Coordinator::state_for(const StageModel& m, size_t si, int64_t stage_step,
                                  const nlohmann::json& metrics) const {
  TrainState st;
  st.step = step_;
  st.stage = rc_.stages[si].name;
  st.stage_step = stage_step;
  st.seed = rc_.seed;
  st.data_cursor = {{"step", step_},
                    {"note", "clips, noise and timesteps are functions of (seed, stage, step, sample)"}};
  st.schedule = {{"stage_step", stage_step}, {"kind", kind_name(rc_.stages[si].schedule.kind, kScheduleKindNames)}};
  st.config_hash = config_hash_;
  st.metrics = metrics;
  st.extra["action_stats"] = ds_->stats.to_json();
  st.extra["vocabulary"] = runner_->tokenizer().words();
  if (m.kind == StageKind::kRefine)
    st.tables.push_back(
        {"coarse_actions", {int64_t(runner_->refine_pairs()), rc_.model.action_steps, rc_.model.action_dim}, coarse_});
  return st;
}

void Coordinator::save_checkpoint(StageModel& m, AdamW& opt, Ema* ema, size_t si, int64_t stage_step,
                                  const nlohmann::json& metrics) {
  TrainState st = state_for(m, si, stage_step, metrics);
  st.skipped_steps = opt.skipped_steps();
  ckpt_->save_or_report(m.arena(), ema, &opt, st);
}

void Coordinator::shutdown_workers() {
  if (link_) {
    const comm::Counters& c = link_->counters();
    spdlog::info(
        "dropped messages: foreign_run {} unknown_sender {} stale {} future {} duplicate {} unassigned {} "
        "malformed {} bad_checksum {} joins_refused {}",
        c.foreign_run, c.unknown_sender, c.stale, c.future, c.duplicate, c.unassigned, c.malformed, c.bad_checksum,
        c.joins_refused);
    link_->send_control(comm::ControlKind::shutdown, uint64_t(step_), "training finished");
  }
  std::set<int64_t> admitted;
  if (link_)
    for (const auto& w : link_->workers()) admitted.insert(w.pid);
  children_.stop(15.0, admitted);
  if (link_) {
    // A worker on another host hears the shutdown only while this participant lives: wait until
    // every one has left (a clean exit is seen at once), at most 10 s. Local ones are reaped above.
    const auto remote_left = [&] {
      for (const auto& w : link_->workers())
        if (!children_.ours(w.pid)) return false;
      return true;
    };
    const auto until = Clock::now() + std::chrono::seconds(10);
    while (!remote_left() && Clock::now() < until) (void)link_->poll(comm::Millis(200));
  }
  link_.reset();
}

void Coordinator::log_eval(const std::optional<EvalResult>& r) {
  if (!r) return;
  metrics_->append_eval(r->metrics_line());
  // The run's page, refreshed at every evaluation (a failure here never stops training).
  try {
    write_run_report(dir_.root, dir_.root / "report.html");
  } catch (const std::exception& ex) {
    spdlog::warn("report.html not refreshed: {}", ex.what());
  }
}

void Coordinator::record_build_mismatches(const std::vector<comm::BuildMismatch>& m) {
  if (m.empty()) return;
  AppendFile log(dir_.root / "build-mismatches.jsonl");
  for (const auto& b : m) {
    log.line(nlohmann::json{{"step", step_},
                            {"worker", b.worker.worker_id},
                            {"host", b.worker.host},
                            {"pid", b.worker.pid},
                            {"difference", b.difference}}
                 .dump());
    progress_->message(
        fmt::format("worker {} ({}) runs another build, admitted by --accept-build-mismatch: {}; "
                    "results are no longer guaranteed bit for bit",
                    b.worker.worker_id, b.worker.host, b.difference));
  }
  log.sync();
}

std::optional<Coordinator::Resumed> Coordinator::load_resumed(size_t& si, int64_t& stage_step) {
  si = 0;
  stage_step = 0;
  if (!resume_from_) return std::nullopt;
  step_ = resumed_.step;
  const auto it =
      std::find_if(rc_.stages.begin(), rc_.stages.end(), [&](const auto& s) { return s.name == resumed_.stage; });
  if (it == rc_.stages.end()) fail("{}: stage '{}' is not in this config", resume_from_->string(), resumed_.stage);
  si = size_t(it - rc_.stages.begin());
  stage_step = resumed_.stage_step;
  Resumed r{make_model(stage_kind(it->name)), nullptr, nullptr};
  r.opt = std::make_unique<AdamW>(it->optim, r.m.arena());
  r.ema = rc_.ema.enabled ? std::make_unique<Ema>(rc_.ema, r.m.arena().params()) : nullptr;
  const TrainState loaded = load_checkpoint(*resume_from_, LoadTargets{&r.m.arena(), r.ema.get(), r.opt.get()});
  if (const auto* t = loaded.table("coarse_actions"))
    coarse_ = t->data;
  else if (resumed_.extra.contains("coarse_actions"))  // checkpoints before tables.safetensors
    coarse_ = resumed_.extra["coarse_actions"].get<std::vector<float>>();
  ++table_version_;
  return r;
}

void Coordinator::start_workers() {
  comm::CommConfig cc = rc_.dds;
  cc.run_id = fmt::format("{}-{}", rc_.name, comm::make_join_token().substr(0, 8));
  for (char& c : cc.run_id)
    if (!std::isalnum(static_cast<unsigned char>(c)) && c != '-' && c != '_' && c != '.') c = '_';
  if (cc.run_id.size() > 48) cc.run_id = cc.run_id.substr(cc.run_id.size() - 48);
  cc.join_token = comm::make_join_token();
  if (cc.lease_ms == 0) cc.lease_ms = int(rc_.train.lease_seconds * 1000);
  comm::CoordinatorOptions co{p_max_, uint32_t(rc_.train.shards), config_text_};
  co.data_spec = data_spec_.to_json();
  co.build_fingerprint = opt_.build_fingerprint;
  co.accept_build_mismatch = opt_.accept_build_mismatch;
  link_ = std::make_unique<comm::CoordinatorLink>(cc, co);
  JoinInfo join;
  join.run_id = cc.run_id;
  join.join_token = cc.join_token;
  join.domain_id = int(link_->domain_id());
  if (!cc.listen.empty()) {
    const comm::NetInterface at = comm::find_interface(cc.listen);
    if (!at.loopback) join.coordinator = at.address;
    join.peers = cc.peers;
  }
  join.dds_config = cc.dds_config.empty() ? "" : fs::absolute(cc.dds_config).string();
  join.lease_ms = cc.lease_ms;
  join.chunk_bytes = cc.chunk_bytes;
  join.max_blocking_ms = cc.max_blocking_ms;
  join.data = data_spec_;
  join.config_text = config_text_;
  join.build = opt_.build_fingerprint;
  write_join_file(dir_.join().string(), join);
  const std::string where = comm::describe_network(cc);
  spdlog::info("run {}: DDS domain {}, {}; join file {}", cc.run_id, join.domain_id, where, dir_.join().string());
  if (!join.coordinator.empty())
    progress_->message(fmt::format("listening on {} for workers: `covar worker --join {}` (copy it to each host)",
                                   where, dir_.join().string()));
  children_.start(opt_.self_exe, dir_, opt_.workers, opt_.threads);
  // The local workers, or more when [train] min_workers asks for workers joining from elsewhere.
  const size_t want = size_t(std::max({1, rc_.train.min_workers, opt_.workers}));
  progress_->message(fmt::format("waiting for {} worker(s) ...", want));
  const auto ws = link_->wait_for_workers(want, comm::Millis(120000));
  if (ws.size() < want)
    fail("only {} of {} workers joined within 120 s (see {})", ws.size(), want, dir_.logs().string());
  spdlog::info("{} workers ready", ws.size());
  // The joins so far come back from the next poll as events; the first publication reaches these
  // workers anyway, so take them now rather than publish step 1's parameters twice.
  record_build_mismatches(link_->poll(comm::Millis(0)).mismatched);
}

int Coordinator::run() {
  config_text_ = to_toml_string(rc_.resolved);
  config_hash_ = hex64(XXH3_64bits(config_text_.data(), config_text_.size()));
  progress_ = std::make_unique<Progress>(opt_.progress, rc_.total_steps(), 0);
  prepare_run_dir();
  init_logging("coordinator", (dir_.logs() / "coordinator.log").string());
  spdlog::info("run {} in {}", rc_.name, dir_.root.string());

  // Where to start, then the run directory's config and record of accepted changes.
  size_t si = 0;
  int64_t stage_step = 0;
  std::optional<Resumed> loaded = load_resumed(si, stage_step);
  prepare_data();
  write_file_atomic(dir_.config(), config_text_);
  if (!accepted_changes_.empty()) {
    // The run's record of it (the report and `ckpt inspect` readers need nothing else).
    AppendFile log(dir_.root / "config-changes.jsonl");
    log.line(
        nlohmann::json{{"step", step_}, {"checkpoint", resume_from_->string()}, {"keys", accepted_changes_}}.dump());
    log.sync();
  }
  set_num_threads(opt_.threads);
  tune_allocator();
  ckpt_ = std::make_unique<CheckpointManager>(dir_.checkpoints(), rc_.checkpoint);
  // --resume PATH to an older checkpoint makes it the head: the later ones (the abandoned
  // timeline) are moved aside, out of retention's and a later plain --resume's sight.
  if (resume_from_ && !opt_.resume_path.empty())
    if (const auto aside = ckpt_->abandon_after(step_))
      progress_->message(fmt::format(
          "resuming at step {}: the later checkpoints (an abandoned timeline) are kept in {}", step_, aside->string()));
  p_max_ = runner_->max_param_count();
  metrics_ = std::make_unique<MetricsLog>(dir_.metrics(), step_);
  progress_ = std::make_unique<Progress>(opt_.progress, rc_.total_steps(), step_);
  if (opt_.workers > 0 || !rc_.dds.listen.empty()) start_workers();

  struct sigaction sa {};
  sa.sa_handler = on_signal;
  sigaction(SIGINT, &sa, nullptr);
  sigaction(SIGTERM, &sa, nullptr);

  int exit_code = 0;
  for (; si < rc_.stages.size(); ++si, stage_step = 0) {
    const StageEnd end = run_stage(si, stage_step, loaded);
    if (end == StageEnd::kInterrupted) exit_code = 130;
    if (end != StageEnd::kDone) break;
  }
  shutdown_workers();
  return exit_code;
}

StepResult Coordinator::train_step(const StageConfig& sc, StageKind k, StageModel& m, AdamW& opt, Ema* ema,
                                   int64_t stage_step, int64_t nonfinite_run) {
  StepResult r;
  const auto t0 = Clock::now();
  const comm::Traffic tr0 = link_ ? link_->traffic() : comm::Traffic{};
  const size_t P = m.arena().size();
  pub_.assign(p_max_, 0.0f);
  std::copy(m.arena().params().begin(), m.arena().params().end(), pub_.begin());
  ShardReduction reduce(m.arena().grads());
  run_shards(
      Job{JobKind::kTrain, step_}, k, pub_,
      [&](uint32_t s, std::span<const float> g, const ShardLoss& l) { reduce.add(s, g.first(P), l); },
      [&](std::span<const float> sum, std::span<const comm::ShardReport> reps) {
        reduce.take_total(sum.first(P), reps);
      });
  if (g_signal.load()) {
    r.interrupted = true;
    return r;
  }
  r.loss = reduce.loss();
  r.bad = reduce.bad();
  const auto t_opt = Clock::now();
  r.lr = sc.optim.lr * lr_factor(sc.schedule, stage_step);
  // A non-finite loss, gradient or update skips the step the same way whatever computed it
  // (in-process or any number of workers): the shards' results are identical bit for bit.
  if (r.bad.empty()) {
    r.rep = opt.step(m.arena(), r.lr, stage_step);
  } else {
    opt.count_skipped();
    r.rep.lr = r.lr;
    r.rep.grad_norm = std::numeric_limits<double>::quiet_NaN();
  }
  if (!r.rep.applied) {
    std::string what;
    for (const BadShard& b : r.bad) {
      const data::ShardRange sr = data::shard_range(rc_.train.global_batch, rc_.train.shards, int(b.shard));
      what += fmt::format("{}shard {} (samples {}..{} of the batch): {}", what.empty() ? "" : "; ", b.shard, sr.begin,
                          sr.end - 1,
                          b.loss && b.grad ? "loss and gradient"
                          : b.loss         ? "loss"
                                           : "gradient");
    }
    if (what.empty())
      what = r.rep.nonfinite_update ? "the update (a weight or moment overflowed)" : "the summed gradient (overflow)";
    const std::string msg = fmt::format("step {}: non-finite {}: update not applied ({} in a row, {} skipped in all)",
                                        step_ + 1, what, nonfinite_run + 1, opt.skipped_steps());
    spdlog::info("{}", msg);  // the log file; the terminal gets it once, below
    progress_->message(msg);
  }
  ++step_;
  if (r.rep.applied && ema) ema->update(m.arena().params(), step_, stage_step + 1);
  const auto t1 = Clock::now();
  r.seconds = std::chrono::duration<double>(t1 - t0).count();
  // The wall time split four ways (docs/training.md, "Step timing"); they add up to seconds.
  r.optimizer = std::chrono::duration<double>(t1 - t_opt).count();
  r.aggregate = aggregate_s_;
  r.compute = std::clamp(compute_s_, 0.0, std::max(0.0, r.seconds - r.aggregate - r.optimizer));
  r.transfer = std::max(0.0, r.seconds - r.compute - r.aggregate - r.optimizer);
  if (!link_) r.aggregate += r.transfer, r.transfer = 0;  // in-process: nothing moves; the rest is bookkeeping
  if (link_) {                                            // this step's bulk bytes (docs/training.md, "Step timing")
    const comm::Traffic& tr = link_->traffic();
    r.bytes_params_out = tr.param_bytes_out - tr0.param_bytes_out;
    r.bytes_table_out = tr.table_bytes_out - tr0.table_bytes_out;
    r.bytes_grads_in = tr.grad_bytes_in - tr0.grad_bytes_in;
  }
  return r;
}

void Coordinator::log_step(const StageConfig& sc, StageKind k, int64_t stage_step, const StepResult& r,
                           const AdamW& opt, nlohmann::json& last_metrics) {
  last_metrics = {{"loss", r.loss.mean(ShardLoss::kTotal)}};
  if (k != StageKind::kRefine) last_metrics["loss_video"] = r.loss.mean(ShardLoss::kVideo);
  if (k == StageKind::kCotrain) last_metrics["loss_action"] = r.loss.mean(ShardLoss::kAction);
  if (k == StageKind::kRefine) last_metrics["loss_refine"] = r.loss.mean(ShardLoss::kRefine);
  if (step_ % rc_.train.log_every != 0 && stage_step != sc.steps && r.rep.applied) return;
  nlohmann::json rec = {{"step", step_},
                        {"stage", sc.name},
                        {"stage_step", stage_step},
                        {"lr", r.lr},
                        {"grad_norm", r.rep.grad_norm},
                        {"skipped", !r.rep.applied},
                        {"skipped_steps", opt.skipped_steps()},
                        {"samples_per_s", rc_.train.global_batch / std::max(r.seconds, 1e-9)},
                        {"step_seconds", r.seconds},
                        {"time_compute_s", r.compute},
                        {"time_transfer_s", r.transfer},
                        {"time_aggregate_s", r.aggregate},
                        {"time_optimizer_s", r.optimizer}};
  if (link_) {
    rec["bytes_params_out"] = r.bytes_params_out;
    if (k == StageKind::kRefine) rec["bytes_table_out"] = r.bytes_table_out;
    rec["bytes_grads_in"] = r.bytes_grads_in;
  }
  if (!r.bad.empty()) {
    rec["nonfinite_shards"] = nlohmann::json::array();
    for (const BadShard& b : r.bad) rec["nonfinite_shards"].push_back(b.shard);
  }
  rec.update(last_metrics);
  metrics_->append(rec);
}

StageEnd Coordinator::run_stage(size_t si, int64_t stage_step, std::optional<Resumed>& loaded) {
  const StageConfig& sc = rc_.stages[si];
  const StageKind k = stage_kind(sc.name);
  const bool resumed_here = resume_from_ && resumed_.stage == sc.name;
  StageModel m = resumed_here ? std::move(loaded->m) : make_model(k);
  AdamW opt = resumed_here ? std::move(*loaded->opt) : AdamW(sc.optim, m.arena());
  std::unique_ptr<Ema> ema;
  bool state_complete = true;  // false: interrupted before the stage's state was complete
  if (resumed_here) {
    ema = std::move(loaded->ema);
    loaded.reset();
    if (k == StageKind::kRefine && coarse_.size() != runner_->coarse_table_floats())
      fail("{}: coarse_actions holds {} floats; this config's refine stage needs {} ({} clips)", resume_from_->string(),
           coarse_.size(), runner_->coarse_table_floats(), runner_->refine_pairs());
    progress_->message(
        fmt::format("resumed {} at step {} ({} {}/{})", resume_from_->string(), step_, sc.name, stage_step, sc.steps));
    resume_from_.reset();
  } else {
    init_stage(si, m);
    ema = rc_.ema.enabled ? std::make_unique<Ema>(rc_.ema, m.arena().params()) : nullptr;
    if (k == StageKind::kRefine) {
      make_coarse_table(step_);
      state_complete = !g_signal.load();  // interrupted: the coarse-action table is partial
    }
  }
  progress_->message(fmt::format("stage {} ({}): {} steps, {} parameters", si, sc.name, sc.steps, m.arena().size()));
  nlohmann::json last_metrics = nlohmann::json::object();
  int64_t nonfinite_run = 0;  // consecutive steps skipped as non-finite, up to this one
  while (stage_step < sc.steps) {
    if (g_signal.load()) break;
    if (opt_.stop_at_step >= 0 && step_ >= opt_.stop_at_step) break;
    const StepResult r = train_step(sc, k, m, opt, ema.get(), stage_step, nonfinite_run);
    if (r.interrupted) break;
    ++stage_step;
    nonfinite_run = r.rep.applied ? 0 : nonfinite_run + 1;
    log_step(sc, k, stage_step, r, opt, last_metrics);
    if (nonfinite_run >= rc_.train.max_nonfinite_steps) {
      // Skipped steps change nothing, so the state now is the last good step's: saved under
      // that step (and its skip count), as if it had been checkpointed then.
      const int64_t good = step_ - nonfinite_run;
      step_ = good;
      stage_step -= nonfinite_run;
      opt.set_skipped_steps(opt.skipped_steps() - nonfinite_run);
      if (!fs::exists(dir_.checkpoints() / step_dir_name(good) / "DONE"))  // e.g. the stage's start
        save_checkpoint(m, opt, ema.get(), si, stage_step, last_metrics);
      shutdown_workers();
      fail(
          "{} consecutive non-finite steps (train.max_nonfinite_steps = {}): stopped; the last good step {} is "
          "checkpointed in {}",
          nonfinite_run, rc_.train.max_nonfinite_steps, good, dir_.checkpoints().string());
    }
    progress_->update(sc.name, step_, r.loss.mean(ShardLoss::kTotal), r.loss.mean(ShardLoss::kVideo),
                      r.loss.mean(ShardLoss::kAction), rc_.train.global_batch / std::max(r.seconds, 1e-9));
    const bool end = stage_step == sc.steps;
    // A scheduled evaluation inside a stage (trainer/evaluate.h), before the step's checkpoint:
    // a run resumed from that checkpoint has the evaluation's metrics line and never repeats it.
    if (!opt_.skip_eval && k != StageKind::kVideoPretrain && rc_.train.eval_every > 0 &&
        stage_step % rc_.train.eval_every == 0 && !end)
      log_eval(EvalHooks::during_training(rc_, dir_, *runner_, m.covar.get(), m.refine.get(), ema.get(), coarse_, step_,
                                          sc.name));
    // No periodic checkpoint inside a run of skipped steps: "latest" stays the last good one.
    if ((rc_.checkpoint.every > 0 && step_ % rc_.checkpoint.every == 0 && nonfinite_run == 0) || end ||
        (opt_.stop_at_step >= 0 && step_ >= opt_.stop_at_step))
      save_checkpoint(m, opt, ema.get(), si, stage_step, last_metrics);
  }
  if (g_signal.load()) {
    if (!rc_.train.checkpoint_on_interrupt) {
      progress_->message(
          fmt::format("interrupted at step {} (train.checkpoint_on_interrupt = false: no checkpoint written)", step_));
    } else if (!state_complete) {
      // Nothing of this stage to keep; the previous stage's end (same step) was checkpointed.
      progress_->message(
          fmt::format("interrupted at step {} during the {} stage's sampling job: not checkpointed "
                      "(the latest checkpoint is the previous stage's end); continue with --resume",
                      step_, sc.name));
    } else {
      save_checkpoint(m, opt, ema.get(), si, stage_step, last_metrics);
      progress_->message(fmt::format("interrupted at step {} (checkpointed); continue with --resume", step_));
    }
    return StageEnd::kInterrupted;
  }
  if (stage_step < sc.steps) {  // --stop-at-step
    progress_->message(fmt::format("stopped at step {} (checkpointed); continue with --resume", step_));
    return StageEnd::kStopped;
  }
  // Never "done" with non-finite weights (skipped updates keep them finite; this guards the
  // weights a stage starts from, e.g. init.from).
  if (!all_finite(m.arena().params()) || (ema && !all_finite(ema->weights())))
    fail("stage {} ended at step {} with non-finite weights{}: not saved as the stage's result", sc.name, step_,
         ema && !all_finite(ema->weights()) ? " (EMA)" : "");
  // The stage's final weights (EMA when enabled), kept apart from retention.
  {
    CheckpointConfig keep;
    keep.keep_last = 1;
    CheckpointManager final_ckpt(dir_.stages() / sc.name, keep);
    TrainState st = state_for(m, si, stage_step, last_metrics);
    final_ckpt.save(m.arena(), ema.get(), nullptr, st);
  }
  // Re-run when resuming from this stage's last checkpoint; its metrics line is then kept once.
  if (!opt_.skip_eval)
    log_eval(
        EvalHooks::after_stage(rc_, dir_, *runner_, m.covar.get(), m.refine.get(), ema.get(), coarse_, step_, sc.name));
  progress_->message(
      fmt::format("stage {} done at step {}: weights_hash {}", sc.name, step_, hex64(weights_hash(m.arena()))));
  return StageEnd::kDone;
}

}  // namespace

int train(const TrainOptions& opt) {
  RunConfig rc = load_run_config(opt.config, opt.overrides);
  Coordinator c(opt, std::move(rc));
  return c.run();
}

}  // namespace covar
