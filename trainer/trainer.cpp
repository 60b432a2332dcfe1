#include "trainer/trainer.h"

#include <fcntl.h>
#include <sched.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>
#include <xxhash.h>

#include <fmt/ranges.h>
#include <spdlog/spdlog.h>

#include <algorithm>
#include <atomic>
#include <bit>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <limits>
#include <optional>
#include <set>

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
#include "trainer/shards.h"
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

// ---- the coordinator ----------------------------------------------------------------------------

struct StageModel {
  StageKind kind;
  std::unique_ptr<CovarModel<float>> covar;
  std::unique_ptr<RefineModel<float>> refine;
  ParamArena<float>& arena() { return covar ? covar->arena() : refine->arena(); }
};

// One training step as the run records it: what the optimizer did, the shards' loss, and the
// wall time split four ways (docs/training.md, "Step timing"; they add up to seconds).
struct StepResult {
  bool interrupted = false;  // a signal arrived during the shards: nothing was applied
  StepReport rep;
  ShardLoss loss;
  std::vector<BadShard> bad;
  double lr = 0, seconds = 0, compute = 0, transfer = 0, aggregate = 0, optimizer = 0;
  uint64_t bytes_params_out = 0, bytes_table_out = 0, bytes_grads_in = 0, bytes_shared = 0;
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
  bool has_workers() const { return opt_.workers > 0 || !rc_.dds.listen.empty(); }
  // Its own threads: --threads when it computes the shards itself; with workers, whose compute
  // waits for its update, --coordinator-threads (0: every CPU it may run on). Results do not
  // depend on it (core/parallel.h).
  int coordinator_threads() const {
    if (!has_workers()) return opt_.threads;
    if (opt_.coordinator_threads > 0) return opt_.coordinator_threads;
    cpu_set_t cpus;
    return ::sched_getaffinity(0, sizeof cpus, &cpus) == 0 ? std::max(1, CPU_COUNT(&cpus)) : 1;
  }
  StageEnd run_stage(size_t si, int64_t stage_step, std::optional<Resumed>& loaded);
  // One optimizer step of stage si at stage_step: shards, reduction, update (or skip), EMA.
  StepResult train_step(const StageConfig& sc, StageKind k, StageModel& m, AdamW& opt, Ema* ema, int64_t stage_step,
                        int64_t nonfinite_run);
  void log_step(const StageConfig& sc, StageKind k, int64_t stage_step, const StepResult& r, const AdamW& opt,
                nlohmann::json& last_metrics);
  void prepare_run_dir();
  void prepare_data();
  // The resolved table with the data keys as workers are sent them: data.path (the run's
  // generated dataset when the config names none) and data.text_embeddings, absolute.
  toml::table with_absolute_data_paths(toml::table resolved) const;
  StageModel make_model(StageKind k) const;
  void init_stage(size_t si, StageModel& m);
  // The inference weights (EMA per ema.use_for_inference) of checkpoint `ckpt`, tensors whose
  // names start with one of `prefixes`.
  void load_weights_by_name(const fs::path& ckpt, ParamArena<float>& into, const std::vector<std::string>& prefixes);
  // Every shard of `job` through shards_ (in-process or the workers), with the stage table the
  // job needs; the round's timing goes into the step's split.
  ShardTiming run_shards(const Job& job, StageKind k, std::span<const float> pub,
                         const ShardExecutor::OnShard& on_shard, const ShardExecutor::OnTotal& on_total = {});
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
  uint64_t table_version_ = 0;
  size_t p_max_ = 0;
  int64_t step_ = 0;                       // optimizer updates applied in the run
  std::unique_ptr<ShardExecutor> shards_;  // in-process, or the workers (start_workers)
  // Bytes of the next step's parameters, published during this step's update: that step's.
  uint64_t ahead_params_bytes_ = 0, ahead_shared_bytes_ = 0;
  DataSpec data_spec_;  // how workers find and verify the dataset (worker/worker.h)
  // Workers admitted with another build (--accept-build-mismatch): appended to
  // RUN/build-mismatches.jsonl, which the report shows (the bitwise guarantee is void).
  void record_build_mismatches(const std::vector<comm::BuildMismatch>& m);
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
                                                  "train.inject_overflow_steps",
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
    const toml::table now = with_absolute_data_paths(rc_.resolved);  // as prepare_data() will write it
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
  const bool generated = rc_.data_path.empty();
  std::string path = rc_.data_path;
  if (generated) {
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
  // Workers read the dataset from the same absolute path (from here on rc_ holds it too).
  rc_.resolved = with_absolute_data_paths(std::move(rc_.resolved));
  path = rc_.resolved["data"]["path"].value_or(std::string());
  if (const auto emb = rc_.resolved["data"]["text_embeddings"].value<std::string>()) rc_.text_embeddings = *emb;
  rc_.data_path = path;
  ds_ = std::make_unique<data::Dataset>(data::open_dataset(path));
  data_spec_ = DataSpec{generated ? "generated" : "files", path, hex64(data::content_hash(*ds_))};
  config_text_ = to_toml_string(rc_.resolved);
  runner_ = std::make_unique<JobRunner>(rc_.job(), *ds_);
}

toml::table Coordinator::with_absolute_data_paths(toml::table resolved) const {
  if (!resolved.contains("data")) resolved.insert("data", toml::table{});
  toml::table& data = *resolved["data"].as_table();
  data.insert_or_assign("path", fs::absolute(rc_.data_path.empty() ? dir_.data() : fs::path(rc_.data_path)).string());
  if (!rc_.text_embeddings.empty())
    data.insert_or_assign("text_embeddings", fs::absolute(rc_.text_embeddings).string());
  return resolved;
}

StageModel Coordinator::make_model(StageKind k) const {
  StageModel m{k, nullptr, nullptr};
  if (k == StageKind::kRefine)
    m.refine = std::make_unique<RefineModel<float>>(rc_.refine, rc_.model);
  else
    m.covar = std::make_unique<CovarModel<float>>(rc_.model_for(k));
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
  if (k == StageKind::kCotrain && !first && rc_.stage_kinds[si - 1] == StageKind::kVideoPretrain) {
    // The video DiT (and text encoder) start from the pretrain stage's final weights (its EMA
    // with ema.use_for_inference).
    load_weights_by_name(dir_.stages() / "video_pretrain", m.arena(), {"video.", "text."});
  } else if (first && !rc_.init.from.empty() && k != StageKind::kRefine) {
    const InitReport r = init_from(rc_.init, m.arena());
    progress_->message(fmt::format("init.from: {} tensors from {}", r.loaded, r.source));
  }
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
  run_shards(Job{JobKind::kCoarse, s}, StageKind::kCotrain, cot.arena().params(),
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
  Resumed r{make_model(rc_.stage_kinds[si]), nullptr, nullptr};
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
  comm::CoordinatorOptions co{p_max_, uint32_t(rc_.shards), config_text_};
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
  shards_ = std::make_unique<DdsShards>(
      DdsShards::Context{rc_, *runner_, *link_, children_, *progress_, dir_.root, g_signal,
                         [this](const std::vector<comm::BuildMismatch>& m) { record_build_mismatches(m); }});
}

ShardTiming Coordinator::run_shards(const Job& job, StageKind k, std::span<const float> pub,
                                    const ShardExecutor::OnShard& on_shard, const ShardExecutor::OnTotal& on_total) {
  const std::span<const float> table = table_for(k, job);
  return shards_->run(job, k, {pub, table, table.empty() ? 0 : table_version_}, on_shard, on_total);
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
  set_num_threads(coordinator_threads());
  spdlog::info("coordinator: {} thread(s) of its own", num_threads());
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
  if (has_workers())
    start_workers();
  else
    shards_ = std::make_unique<InProcessShards>(*runner_, p_max_);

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
  ShardReduction reduce(m.arena().grads());
  const ShardTiming timing = run_shards(
      Job{JobKind::kTrain, step_}, k, m.arena().params(),  // unchanged until the round is over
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
    // The next step's parameters go out as the update makes them, unless the stage ends here.
    UpdateSink* ahead = stage_step + 1 < sc.steps ? shards_->stage_next(Job{JobKind::kTrain, step_ + 1}, k) : nullptr;
    r.rep = opt.step(m.arena().params(), reduce.gradient(), r.lr, stage_step, ahead);
  } else {
    opt.count_skipped();
    r.rep.lr = r.lr;
    r.rep.grad_norm = std::numeric_limits<double>::quiet_NaN();
  }
  if (!r.rep.applied) {
    std::string what;
    for (const BadShard& b : r.bad) {
      const data::ShardRange sr = data::shard_range(rc_.global_batch, rc_.shards, int(b.shard));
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
  const comm::Traffic tr1 = link_ ? link_->traffic() : comm::Traffic{};
  const auto t_settle = Clock::now();
  shards_->settle_next(r.rep.applied);  // announced, or forgotten with the skipped update
  const auto t1 = Clock::now();
  r.seconds = std::chrono::duration<double>(t1 - t0).count();
  // The wall time split four ways (docs/training.md, "Step timing"); they add up to seconds. The
  // wait for the next parameters' sending to end is transfer.
  r.optimizer = std::chrono::duration<double>(t_settle - t_opt).count();
  r.aggregate = timing.aggregate_s;
  r.compute = std::clamp(timing.compute_s, 0.0, std::max(0.0, r.seconds - r.aggregate - r.optimizer));
  r.transfer = std::max(0.0, r.seconds - r.compute - r.aggregate - r.optimizer);
  if (!link_) r.aggregate += r.transfer, r.transfer = 0;  // in-process: nothing moves; the rest is bookkeeping
  if (link_) {                                            // this step's bulk bytes (docs/training.md, "Step timing")
    const comm::Traffic& tr = link_->traffic();
    r.bytes_params_out = tr1.param_bytes_out - tr0.param_bytes_out + ahead_params_bytes_;
    r.bytes_table_out = tr.table_bytes_out - tr0.table_bytes_out;
    r.bytes_grads_in = tr.grad_bytes_in - tr0.grad_bytes_in;
    r.bytes_shared = tr1.shared_bytes - tr0.shared_bytes + ahead_shared_bytes_;
    ahead_params_bytes_ = tr.param_bytes_out - tr1.param_bytes_out;
    ahead_shared_bytes_ = tr.shared_bytes - tr1.shared_bytes;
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
                        {"samples_per_s", rc_.global_batch / std::max(r.seconds, 1e-9)},
                        {"step_seconds", r.seconds},
                        {"time_compute_s", r.compute},
                        {"time_transfer_s", r.transfer},
                        {"time_aggregate_s", r.aggregate},
                        {"time_optimizer_s", r.optimizer}};
  if (link_) {
    rec["bytes_params_out"] = r.bytes_params_out;
    if (k == StageKind::kRefine) rec["bytes_table_out"] = r.bytes_table_out;
    rec["bytes_grads_in"] = r.bytes_grads_in;
    rec["bytes_shared"] = r.bytes_shared;  // of those, through shared memory (workers on this host)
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
  const StageKind k = rc_.stage_kinds[si];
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
                      r.loss.mean(ShardLoss::kAction), rc_.global_batch / std::max(r.seconds, 1e-9));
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
