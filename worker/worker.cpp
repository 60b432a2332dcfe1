#include "worker/worker.h"

#include <fmt/format.h>
#include <sched.h>
#include <signal.h>
#include <spawn.h>
#include <spdlog/spdlog.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>
#include <nlohmann/json.hpp>

#include <array>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <deque>
#include <exception>
#include <filesystem>
#include <fstream>
#include <functional>
#include <mutex>
#include <thread>

#include "comm/inject.h"
#include "core/config.h"
#include "core/error.h"
#include "core/file_io.h"
#include "core/log.h"
#include "core/parallel.h"
#include "data/dataset.h"
#include "data/generate.h"
#include "worker/job.h"

namespace covar {
namespace fs = std::filesystem;

std::string DataSpec::to_json() const {
  return nlohmann::json{{"source", source}, {"path", path}, {"hash", hash}}.dump();
}

DataSpec DataSpec::from_json(const std::string& text, const std::string& where) {
  DataSpec d;
  try {
    const auto o = nlohmann::json::parse(text);
    d.source = o.at("source").get<std::string>();
    d.path = o.at("path").get<std::string>();
    d.hash = o.at("hash").get<std::string>();
  } catch (const std::exception& e) {
    fail("{}: the data description is not valid ({})", where, e.what());
  }
  if (d.source != "generated" && d.source != "files")
    fail("{}: data source '{}' is neither 'generated' nor 'files'", where, d.source);
  return d;
}

void write_join_file(const std::string& path, const JoinInfo& j) {
  const nlohmann::json o = {{"format", "covar-join/2"},
                            {"run_id", j.run_id},
                            {"join_token", j.join_token},
                            {"domain_id", j.domain_id},
                            {"coordinator", j.coordinator},
                            {"peers", j.peers},
                            {"dds_config", j.dds_config},
                            {"lease_ms", j.lease_ms},
                            {"chunk_bytes", j.chunk_bytes},
                            {"max_blocking_ms", j.max_blocking_ms},
                            {"data", nlohmann::json::parse(j.data.to_json())},
                            {"build", j.build},
                            {"config", j.config_text}};
  write_file_atomic(path, o.dump(2) + "\n", 0600);  // the join token admits workers: never readable by others
}

JoinInfo read_join_file(const std::string& path_in) {
  fs::path p = path_in;
  if (fs::is_directory(p)) p /= "join.json";
  std::ifstream f(p);
  if (!f) fail("{}: no join file (is the run's coordinator running? `covar worker --join RUN_DIR`)", p.string());
  nlohmann::json o;
  try {
    o = nlohmann::json::parse(f);
  } catch (const std::exception& e) {
    fail("{}: not valid JSON ({})", p.string(), e.what());
  }
  JoinInfo j;
  std::string key;
  try {
    if (o.value("format", std::string()) != "covar-join/2")
      fail("{}: key 'format': '{}' is not covar-join/2 (a join file of another covar version)", p.string(),
           o.value("format", std::string("(none)")));
    auto get = [&](const char* k, auto& v) {
      key = k;
      v = o.at(k).get<std::decay_t<decltype(v)>>();
    };
    get("run_id", j.run_id);
    get("join_token", j.join_token);
    get("domain_id", j.domain_id);
    get("coordinator", j.coordinator);
    key = "peers";
    if (o.contains("peers")) j.peers = o.at("peers").get<std::vector<std::string>>();  // absent before 2026-12-17
    get("dds_config", j.dds_config);
    get("lease_ms", j.lease_ms);
    get("chunk_bytes", j.chunk_bytes);
    get("max_blocking_ms", j.max_blocking_ms);
    get("build", j.build);
    get("config", j.config_text);
    key = "data";
    j.data = DataSpec::from_json(o.at("data").dump(), p.string());
  } catch (const Error&) {
    throw;
  } catch (const std::exception& e) {
    fail("{}: key '{}': {}", p.string(), key, e.what());
  }
  return j;
}

comm::CommConfig comm_config(const JoinInfo& j) {
  comm::CommConfig c;
  c.run_id = j.run_id;
  c.join_token = j.join_token;
  c.domain_id = j.domain_id;
  c.coordinator = j.coordinator;
  c.peers = j.peers;
  c.dds_config = j.dds_config;
  c.lease_ms = j.lease_ms;
  c.chunk_bytes = j.chunk_bytes;
  c.max_blocking_ms = j.max_blocking_ms;
  return c;
}

namespace {
// This host's copy of the run's dataset, checked against the coordinator's content hash: at
// --data PATH when given, else at the coordinator's path; a simulator dataset found at neither
// is generated from the run's [data.generate] (at --data PATH, else beside the join file).
struct WorkerData {
  data::Dataset ds;
  std::string how;  // for the "joined" line
};
WorkerData prepare_data(const JoinInfo& info, const std::string& data_opt, const fs::path& join_dir) {
  const DataSpec& spec = info.data;
  fs::path at = data_opt.empty() ? fs::path(spec.path) : fs::path(data_opt);
  std::string how;
  if (!fs::exists(at)) {
    if (spec.source != "generated")
      fail("run {}: dataset not found at {} ({}); copy it to this host and give --data PATH", info.run_id, at.string(),
           data_opt.empty() ? "the coordinator's path" : "--data");
    if (data_opt.empty()) at = join_dir / "data";
    if (!fs::exists(at / "manifest.json")) {
      data::GenerateOptions g;
      const toml::table cfg = toml::parse(info.config_text, std::string("join file config"));
      const ConfigNode root(&cfg, "", "join file config");
      data::read_config(root.child("data").child("generate"), g);
      g.out = at.string();
      fmt::print(stderr, "covar worker: generating the run's simulator data into {} ...\n", at.string());
      data::generate_dataset(g);
      how = "generated here";
    } else {
      how = "generated here earlier";
    }
  } else {
    how = data_opt.empty() ? "at the coordinator's path" : "given by --data";
  }
  WorkerData w{data::open_dataset(fs::absolute(at).string()), ""};
  const std::string h = hex64(data::content_hash(w.ds));
  if (h != spec.hash)
    fail("run {}: the dataset at {} is not the coordinator's (content hash {}, the coordinator's {})", info.run_id,
         at.string(), h, spec.hash);
  w.how = fmt::format("{} ({}, content hash {})", fs::absolute(at).string(), how, h);
  return w;
}
}  // namespace

namespace {
void send_bad_messages(comm::WorkerLink& link, const std::string& run_id, const comm::Assignment& a, uint32_t shard,
                       const comm::Admission& adm, size_t floats, bool after) {
  comm::inject::GradChunkFields f;
  f.run_id = run_id;
  f.step = a.step;
  f.shard = shard;
  f.worker_id = adm.worker_id;
  f.param_version = a.param_version;
  f.total_floats = floats;
  f.chunk_count = uint32_t((floats + adm.chunk_floats - 1) / adm.chunk_floats);
  f.payload.assign(std::min(floats, adm.chunk_floats), 1e3f);
  if (after) {  // a second copy of chunk 0 of a shard already complete
    comm::inject::send_grad_chunk(link, f);
    return;
  }
  comm::inject::GradChunkFields stale = f, foreign = f, corrupt = f;
  stale.step = a.step >= 2 ? a.step - 2 : a.step + 1000;  // an old step (or, at the start, a future one)
  foreign.run_id = "another-run";
  corrupt.corrupt_checksum = true;
  comm::inject::send_grad_chunk(link, stale);
  comm::inject::send_grad_chunk(link, foreign);
  comm::inject::send_grad_chunk(link, corrupt);
}

// This worker's place in a reduction chain (docs/protocol.md, "Reduction among the workers"):
// it adds its shards' gradients, in shard order, to the sum of the shards before them and passes
// the result on, so the sum is bitwise the one the coordinator would make (zero, then every
// shard in order). The first worker of the chain adds as it computes; any other keeps its shards'
// gradients until its predecessor's sum arrives, then adds them chunk by chunk as the chunks
// come and sends each one on at once. Buffers grow to the largest step and are reused.
class ChainReducer {
 public:
  // One shard into the span (accumulate: added to it); sets the flag when its gradient holds a NaN
  // or Inf.
  using Compute = std::function<ShardLoss(uint32_t, std::span<float>, bool*, bool)>;
  comm::FoldStatus run(comm::WorkerLink& link, const comm::Assignment& a, size_t floats, const Compute& compute) {
    // Multi-host workers may not discover each other (each knows only the coordinator's address).
    if (!link.reach_next(a, kMatchTimeout)) return comm::FoldStatus::superseded;
    const bool first = a.prev < 0;
    const size_t k = a.shards.size();
    // Added up where the next one (or the coordinator) maps it, when it can (the same-host bulk
    // path: then only a notice goes over DDS); else in a buffer of our own, sent in chunks.
    const std::span<float> shared = a.next_shared ? link.shared_sum_buffer() : std::span<float>{};
    if (shared.size() < floats) ensure(sum_, floats);
    float* const acc = shared.size() >= floats ? shared.data() : sum_.data();
    if (!first && keep_.size() < k) keep_.resize(k);
    for (size_t i = 0; i < k; ++i) {
      // The first worker adds each shard's gradient to the sum as it comes out of the model (the
      // first one written: the bits of 0 + it); the others keep theirs until the predecessor's
      // sum is there.
      if (!first) ensure(keep_[i], floats);
      const std::span<float> grad(first ? acc : keep_[i].data(), floats);
      bool nonfinite = false;  // the test ShardReduction makes on the coordinator's side
      const ShardLoss loss = compute(a.shards[i], grad, &nonfinite, first && i > 0);
      link.send_report(a.step, a.shards[i], a.param_version, loss, nonfinite);
    }
    const std::span<float> sum(acc, floats);
    const size_t chunks = link.chunk_count(floats), cf = link.chunk_floats();
    if (first) {
      link.send_fold(a, sum, 0, chunks);
      return comm::FoldStatus::complete;
    }
    const comm::WorkerLink::FoldSink sink{[&](size_t c, const float* prev) {
                                            const size_t b = c * cf;
                                            add_all(acc + b, prev, b, std::min(floats, b + cf) - b, k);
                                          },
                                          [&](size_t c) { link.send_fold(a, sum, c, c + 1); }};
    return link.receive_fold(a, sum, sink, comm::Millis(120000));
  }

 private:
  static constexpr comm::Millis kMatchTimeout{3000};
  static void ensure(std::vector<float>& v, size_t n) {
    if (v.size() < n) v.resize(n);
  }
  // acc[0, n) = prev[0, n) + keep_[0][at + ...] + keep_[1][...] + ..., added left to right in shard
  // order (prev may be acc itself). Up to four gradients per pass, each element once in a register
  // through the pass: one stream per operand, read together (3.7 ms for the bench model's 4
  // gradients, against 5.8 ms for a block of the sum in L1 and the gradients added one after
  // another); per element the same additions in the same order as one pass per gradient.
  void add_all(float* acc, const float* prev, size_t at, size_t n, size_t k) {
    const float* src = prev;
    for (size_t i = 0; i < k; i += 4) {
      const size_t m = std::min<size_t>(4, k - i);
      const float* g0 = keep_[i].data() + at;
      const float* g1 = m > 1 ? keep_[i + 1].data() + at : nullptr;
      const float* g2 = m > 2 ? keep_[i + 2].data() + at : nullptr;
      const float* g3 = m > 3 ? keep_[i + 3].data() + at : nullptr;
      switch (m) {
        case 1:
          for (size_t j = 0; j < n; ++j) acc[j] = src[j] + g0[j];
          break;
        case 2:
          for (size_t j = 0; j < n; ++j) acc[j] = (src[j] + g0[j]) + g1[j];
          break;
        case 3:
          for (size_t j = 0; j < n; ++j) acc[j] = ((src[j] + g0[j]) + g1[j]) + g2[j];
          break;
        default:
          for (size_t j = 0; j < n; ++j) acc[j] = (((src[j] + g0[j]) + g1[j]) + g2[j]) + g3[j];
      }
      src = acc;
    }
    if (k == 0 && acc != prev) std::copy_n(prev, n, acc);
  }
  std::vector<float> sum_;
  std::vector<std::vector<float>> keep_;
};

// Sends shard gradients from its own thread, so that a worker with several shards in one
// assignment computes shard k+1 while shard k's gradient goes out (docs/protocol.md, "Overlap").
// Two gradient buffers, allocated (and so pre-faulted) once and reused for the whole session:
// acquire() hands the main thread the next one once its previous send has finished, submit()
// passes it to the sender, drain() waits until every submitted gradient is handed to DDS.
// The WorkerLink is used by one thread at a time: the sender only between submit() and the end
// of that send, the main thread only after drain() (it does not touch the link while computing).
// A send's exception (a write that timed out) is rethrown in the main thread by the next
// acquire() or drain().
class GradientSender {
 public:
  struct Job {
    uint64_t step = 0;
    uint32_t shard = 0;
    uint64_t param_version = 0;
    ShardLoss loss;
    size_t floats = 0;  // of the buffer: the job's result (JobRunner::result_floats)
  };
  using SendFn = std::function<void(const Job&, std::span<const float>)>;

  GradientSender(size_t floats, SendFn send) : send_(std::move(send)) {
    for (auto& b : bufs_) b.assign(floats, 0.0f);
    thread_ = std::thread([this] { loop(); });
  }
  ~GradientSender() {
    {
      std::lock_guard lk(mu_);
      stop_ = true;
      queue_.clear();  // unsent gradients (the main thread is unwinding): dropped
    }
    cv_.notify_all();
    thread_.join();  // a send in progress finishes (at most dds.max_blocking_ms)
  }
  GradientSender(const GradientSender&) = delete;
  GradientSender& operator=(const GradientSender&) = delete;

  // The buffer to compute the next shard into; waits until its previous send has finished.
  std::span<float> acquire() {
    std::unique_lock lk(mu_);
    cv_.wait(lk, [&] { return !busy_[next_] || error_; });
    rethrow_locked();
    return bufs_[next_];
  }
  // Sends the buffer acquire() returned, in submission order.
  void submit(const Job& job) {
    {
      std::lock_guard lk(mu_);
      busy_[next_] = true;
      queue_.push_back({next_, job});
      next_ ^= 1;
    }
    cv_.notify_all();
  }
  // Waits until every submitted gradient has been sent.
  void drain() {
    std::unique_lock lk(mu_);
    cv_.wait(lk, [&] { return (queue_.empty() && !busy_[0] && !busy_[1]) || error_; });
    rethrow_locked();
  }

 private:
  void rethrow_locked() {
    if (error_) std::rethrow_exception(std::exchange(error_, nullptr));
  }
  void loop() {
    std::unique_lock lk(mu_);
    for (;;) {
      cv_.wait(lk, [&] { return stop_ || !queue_.empty(); });
      if (stop_) return;
      const auto [b, job] = queue_.front();
      queue_.pop_front();
      lk.unlock();
      std::exception_ptr err;
      try {
        send_(job, bufs_[b]);
      } catch (...) {
        err = std::current_exception();
      }
      lk.lock();
      busy_[b] = false;
      if (err) {
        error_ = err;
        for (const auto& q : queue_) busy_[q.first] = false;  // the rest is not sent
        queue_.clear();
      }
      cv_.notify_all();
    }
  }

  SendFn send_;
  std::array<std::vector<float>, 2> bufs_;
  std::array<bool, 2> busy_{false, false};  // submitted and not yet sent
  size_t next_ = 0;                         // the buffer acquire() returns
  std::deque<std::pair<size_t, Job>> queue_;
  std::exception_ptr error_;
  bool stop_ = false;
  std::mutex mu_;
  std::condition_variable cv_;
  std::thread thread_;
};

// The COVAR_FAULT_STOP_WORKER hook: a shell continues this process after `ms` (posix_spawn, not
// fork: no atfork handler runs in a multi-threaded process).
void stop_for(int ms) {
  const std::string script = fmt::format("sleep {:.3f}; kill -CONT {}", ms / 1000.0, ::getpid());
  const char* argv[] = {"/bin/sh", "-c", script.c_str(), nullptr};
  pid_t waker = -1;
  if (::posix_spawn(&waker, "/bin/sh", nullptr, nullptr, const_cast<char* const*>(argv), environ) != 0) return;
  ::raise(SIGSTOP);
  ::waitpid(waker, nullptr, 0);
}

// A fault hook of the tests, NAME=ID:STEP[:MS] in the environment: its step (and milliseconds)
// when it names this worker, else step -1.
struct FaultHook {
  int64_t step = -1;
  int ms = 0;
};
FaultHook fault_hook(const char* name, uint32_t worker_id) {
  FaultHook h;
  unsigned id = 0;
  long long step = -1;
  int ms = 0;
  if (const char* f = std::getenv(name); f && std::sscanf(f, "%u:%lld:%d", &id, &step, &ms) >= 2 && id == worker_id)
    h.step = step, h.ms = ms;
  return h;
}

// Notices that this whole process was frozen (SIGSTOP, a paused VM) for longer than its lease:
// the coordinator has then dropped it, even when this side's DDS, catching up on buffered
// packets, never sees the coordinator's lease expire. A thread that wakes every 100 ms and
// compares the clock.
class FreezeWatch {
 public:
  explicit FreezeWatch(std::chrono::milliseconds lease)
      : thread_([this, lease] {
          auto last = std::chrono::steady_clock::now();
          while (!stop_.load()) {
            std::this_thread::sleep_for(std::chrono::milliseconds(100));  // a watchdog's period
            const auto now = std::chrono::steady_clock::now();
            if (now - last > lease) frozen_.store(true);
            last = now;
          }
        }) {}
  ~FreezeWatch() {
    stop_.store(true);
    thread_.join();
  }
  bool take() { return frozen_.exchange(false); }

 private:
  std::atomic<bool> stop_{false}, frozen_{false};
  std::thread thread_;
};
}  // namespace

int run_worker(const WorkerProcessOptions& opt) {
  JoinInfo info = read_join_file(opt.join);
  if (!opt.dds_config.empty()) info.dds_config = opt.dds_config;
  const fs::path run_dir = fs::is_directory(opt.join) ? fs::path(opt.join) : fs::path(opt.join).parent_path();
  const std::string tag =
      opt.worker_id >= 0 ? fmt::format("worker-{}", opt.worker_id) : fmt::format("worker-pid{}", ::getpid());
  std::error_code ec;
  fs::create_directories(run_dir / "logs", ec);
  init_logging(tag, ec ? "" : (run_dir / "logs" / (tag + ".log")).string());
  tune_allocator();
  set_num_threads(opt.threads);

  // The data first: a worker that cannot train on the coordinator's dataset does not join.
  const WorkerData wd = prepare_data(info, opt.data, run_dir);
  const data::Dataset& ds = wd.ds;
  const comm::CommConfig cc = comm_config(info);
  const std::string where = comm::describe_network(cc);
  const int lease_ms = cc.lease_ms > 0 ? cc.lease_ms : 1000;  // 0: the XML's, 1 s
  const comm::WorkerOptions wo{uint32_t(opt.threads), opt.worker_id, opt.build_fingerprint};
  auto link = std::make_unique<comm::WorkerLink>(cc, wo);
  const comm::Admission adm = link->join(comm::Millis(int64_t(opt.join_timeout_s) * 1000));
  spdlog::info("admitted as worker {} ({} parameters, {} threads)", adm.worker_id, adm.param_count, opt.threads);
  // A worker confined to fewer CPUs than it has threads runs them in turn (an OMP_PROC_BIND or
  // taskset inherited from the environment, say: model/gemm.cpp's init_libxsmm).
  if (cpu_set_t cpus; ::sched_getaffinity(0, sizeof cpus, &cpus) == 0 && CPU_COUNT(&cpus) < int(opt.threads))
    spdlog::warn(
        "this process may run on {} CPU(s) but has {} threads: they take turns (check taskset, "
        "OMP_PROC_BIND, GOMP_CPU_AFFINITY)",
        CPU_COUNT(&cpus), opt.threads);
  if (DataSpec::from_json(adm.data_spec, "the coordinator's admission").hash != info.data.hash)
    fail("run {}: the coordinator's dataset is not the one its join file names (a stale join file?)", info.run_id);
  fmt::print(stderr, "covar worker: joined run {} as worker {} (DDS domain {}, {}); data {}\n", info.run_id,
             adm.worker_id, link->domain_id(), where, wd.how);
  const toml::table cfg_table = toml::parse(adm.config_text, std::string("coordinator config"));
  JobConfig job = read_job_config(cfg_table, "coordinator config");
  job.data_path = ds.path;
  JobRunner runner(job, ds);
  if (runner.max_param_count() != adm.param_count)
    fail("worker builds {} parameters but the coordinator sends {}: different covar versions?",
         runner.max_param_count(), adm.param_count);
  std::vector<float> params(adm.param_count);
  std::vector<float> table(runner.coarse_table_floats());  // the refine stage's, sent once per stage
  link->attach_table(table);
  link->attach_parameters(params);
  // Fault injection for the tests: COVAR_FAULT_KILL_WORKER=ID:STEP makes worker ID SIGKILL
  // itself in the middle of global step STEP (after computing, before sending).
  const int64_t die_at = fault_hook("COVAR_FAULT_KILL_WORKER", adm.worker_id).step;
  // COVAR_FAULT_STALL_WORKER=ID:STEP: worker ID stops computing at global step STEP (once per
  // run) while its DDS threads keep its lease alive: a stuck kernel, as the coordinator sees it.
  const int64_t stall_at = fault_hook("COVAR_FAULT_STALL_WORKER", adm.worker_id).step;
  // COVAR_FAULT_STOP_WORKER=ID:STEP:MS: worker ID stops itself (SIGSTOP, every thread, DDS's too)
  // at global step STEP for MS milliseconds (once per run), then continues: a suspended laptop
  // or VM, past its lease.
  const FaultHook stop_hook = fault_hook("COVAR_FAULT_STOP_WORKER", adm.worker_id);
  // COVAR_FAULT_INJECT=1: around every real gradient, also send a stale, a foreign-run, a
  // corrupt and (after it) a duplicate chunk, all with garbage payloads the coordinator must drop.
  const bool inject_bad = std::getenv("COVAR_FAULT_INJECT") != nullptr;
  // Declared after the link: destroyed (its thread joined) before it.
  GradientSender sender(adm.param_count, [&](const GradientSender::Job& j, std::span<const float> grad) {
    comm::Assignment a;
    a.step = j.step, a.param_version = j.param_version;
    if (inject_bad) send_bad_messages(*link, info.run_id, a, j.shard, adm, j.floats, false);
    link->send_gradient(j.step, j.shard, j.param_version, grad.first(j.floats), j.loss);
    if (inject_bad) send_bad_messages(*link, info.run_id, a, j.shard, adm, j.floats, true);
  });
  // The coordinator is not heard from: it died, or this process was stopped (SIGSTOP, a
  // suspended VM) past its lease and the coordinator dropped it. A new link joins again, as a
  // new worker, if the same run answers within the grace time; otherwise exit 3.
  const auto rejoin = [&](const char* when) {
    const int grace_ms = std::max(3000, 3 * lease_ms);
    spdlog::warn("run {}: lost the coordinator {}: joining again (up to {} ms)", info.run_id, when, grace_ms);
    sender.drain();
    link.reset();
    link = std::make_unique<comm::WorkerLink>(cc, wo);
    try {
      const comm::Admission again = link->join(comm::Millis(grace_ms));
      if (again.param_count != adm.param_count || again.config_text != adm.config_text)
        fail("run {}: joined again but the coordinator's parameters or config differ from the first admission",
             info.run_id);
      spdlog::info("run {}: joined again as worker {}", info.run_id, again.worker_id);
      fmt::print(stderr, "covar worker: run {}: lost the coordinator {}, joined again as worker {}\n", info.run_id,
                 when, again.worker_id);
    } catch (const Error& e) {
      spdlog::error("run {}: the coordinator is gone without a shutdown ({}): exiting", info.run_id, e.what());
      fmt::print(stderr, "covar worker: run {}: the coordinator is gone without a shutdown\n", info.run_id);
      return false;
    }
    link->attach_table(table);
    link->attach_parameters(params);
    return true;
  };

  ChainReducer chain;
  FreezeWatch freeze{std::chrono::milliseconds(lease_ms)};
  for (;;) {
    const comm::WorkerEvent ev = link->next(comm::Millis(1000));
    if (freeze.take()) {  // whatever the event: the coordinator no longer counts this worker
      if (!rejoin("while this process was frozen past its lease")) return kExitCoordinatorGone;
      continue;
    }
    if (ev.kind == comm::WorkerEvent::Kind::none) continue;
    if (ev.kind == comm::WorkerEvent::Kind::coordinator_gone) {
      if (!rejoin("between steps")) return kExitCoordinatorGone;
      continue;
    }
    if (ev.kind == comm::WorkerEvent::Kind::control) {
      spdlog::info("control {} at step {}: exiting", int(ev.control.kind), ev.control.step);
      return 0;
    }
    const comm::Assignment& a = ev.assignment;
    const comm::ParamStatus ps = link->receive_parameters(a.param_version, params, comm::Millis(120000));
    if (ps == comm::ParamStatus::coordinator_gone) {
      if (!rejoin("while sending parameters")) return kExitCoordinatorGone;
      continue;
    }
    if (ps != comm::ParamStatus::complete) {
      spdlog::warn("parameters v{} not complete ({}): skipping assignment of step {}", a.param_version,
                   ps == comm::ParamStatus::superseded ? "superseded" : "timeout", a.step);
      continue;
    }
    if (a.table_version != 0 && link->table_version() != int64_t(a.table_version)) {
      const comm::ParamStatus ts = link->receive_table(a.table_version, table, comm::Millis(120000));
      if (ts == comm::ParamStatus::coordinator_gone) {
        if (!rejoin("while sending the stage table")) return kExitCoordinatorGone;
        continue;
      }
      if (ts != comm::ParamStatus::complete || link->table_floats() != table.size()) {
        spdlog::warn("stage table v{} not complete ({}): skipping assignment of step {}", a.table_version,
                     ts == comm::ParamStatus::complete     ? "another size"
                     : ts == comm::ParamStatus::superseded ? "superseded"
                                                           : "timeout",
                     a.step);
        continue;
      }
    }
    // Sealed by the coordinator, so only another build's coordinator could send one.
    if (a.job > uint32_t(JobKind::kCoarse)) {
      spdlog::warn("step {}: an assignment of unknown job kind {}: skipped", a.step, a.job);
      continue;
    }
    const Job job = Job::of(a);
    // Where the version is: in `params`, or in the coordinator's shared memory (the same-host bulk
    // path). Taken now: the link is not touched while a shard computes (GradientSender).
    const std::span<const float> pv = link->parameters();
    // One shard into `grad`, with the fault hooks of the tests around it.
    auto compute = [&](uint32_t shard, std::span<float> grad, bool* nonfinite, bool accumulate) {
      ShardLoss loss;
      if (!job.coarse() && job.step == stall_at) {
        const fs::path marker = run_dir / "logs" / "fault-stall-worker.fired";
        if (!fs::exists(marker)) {
          write_file_atomic(marker, fmt::format("{}\n", ::getpid()));
          for (;;) ::pause();  // until a signal ends the process
        }
      }
      if (!job.coarse() && job.step == stop_hook.step) {
        const fs::path marker = run_dir / "logs" / "fault-stop-worker.fired";
        if (!fs::exists(marker)) {
          write_file_atomic(marker, fmt::format("{}\n", ::getpid()));
          stop_for(stop_hook.ms);
        }
      }
      const auto t0 = std::chrono::steady_clock::now();
      if (job.coarse())
        runner.sample_coarse(shard, pv, grad);
      else
        loss = runner.train_shard(StageKind(a.stage), job.step, shard, pv, table, grad, nonfinite, accumulate);
      loss.compute_seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      if (!job.coarse() && job.step == die_at) {
        // Once per run: a restarted worker inherits the environment but finds the marker.
        const fs::path marker = run_dir / "logs" / "fault-kill-worker.fired";
        if (!fs::exists(marker)) {
          write_file_atomic(marker, fmt::format("{}\n", ::getpid()));
          ::raise(SIGKILL);
        }
      }
      return loss;
    };
    if (a.chain) {
      const comm::FoldStatus fs = chain.run(*link, a, runner.result_floats(StageKind(a.stage), job.coarse()), compute);
      if (fs == comm::FoldStatus::coordinator_gone && !rejoin("while reducing")) return kExitCoordinatorGone;
      if (fs == comm::FoldStatus::timeout)
        spdlog::warn("step {}: the previous worker's sum did not come: giving up the chain", a.step);
      continue;
    }
    for (uint32_t shard : a.shards) {
      const std::span<float> grad = sender.acquire();  // free once its previous send is done
      const ShardLoss loss = compute(shard, grad, nullptr, false);
      // sent while the next shard computes
      sender.submit({a.step, shard, a.param_version, loss, runner.result_floats(StageKind(a.stage), job.coarse())});
    }
    sender.drain();  // the link is the main thread's again
  }
}

}  // namespace covar
