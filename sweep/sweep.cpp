// The sweep driver. Trials run as `covar train` subprocesses (posix_spawn, reaped by PID). Grid
// and random trials are known up front and run on up to --parallel threads, each blocking on its
// own child. NLopt runs on its own thread with a blocking objective: each new point goes through
// a queue to the main thread, which launches the trial and hands back the value. Everything the
// sweep decides is a pure function of the sweep file and the recorded results, so re-running
// replays the recorded trials and continues where it stopped.
#include "sweep/sweep.h"

#include <fcntl.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>
#include <xxhash.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstring>
#include <fstream>
#include <future>
#include <map>
#include <mutex>
#include <queue>
#include <sstream>
#include <thread>

#include "core/config_file.h"
#include "core/dir_lock.h"
#include "core/error.h"
#include "core/file_io.h"
#include "core/spawn.h"
#include "report/variants.h"
#include "trainer/run_config.h"

extern char** environ;

namespace covar::sweep {
namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

// ---------------------------------------------------------------------------------------------
// Config keys

namespace {

// A swept value as a TOML value.
toml::table as_toml(const nlohmann::json& v) {
  if (v.is_boolean()) return toml::table{{"v", v.get<bool>()}};
  if (v.is_number_integer()) return toml::table{{"v", v.get<int64_t>()}};
  if (v.is_number()) return toml::table{{"v", v.get<double>()}};
  if (v.is_string()) return toml::table{{"v", v.get<std::string>()}};
  fail("unsupported param value {}", v.dump());
}

}  // namespace

void set_config_key(toml::table& root, const std::string& key, const nlohmann::json& value) {
  const toml::table v = as_toml(value);
  set_dotted_key(root, key, *v.get("v"), fmt::format("param '{}'", key));
}

std::string trial_name(int trial, const Point& params) {
  const std::string s = params.dump();
  const uint64_t h = XXH64(s.data(), s.size(), 0);
  return fmt::format("trial-{:03d}-{:08x}", trial, static_cast<uint32_t>(h >> 32));
}

// ---------------------------------------------------------------------------------------------
// Records

nlohmann::ordered_json TrialRecord::to_json() const {
  nlohmann::ordered_json j;
  j["trial"] = trial;
  j["params"] = params;
  j["objective"] = objective ? nlohmann::ordered_json(*objective) : nlohmann::ordered_json(nullptr);
  j["status"] = status;
  j["error"] = error;
  j["run_dir"] = run_dir;
  j["seconds"] = std::round(seconds * 1000) / 1000;
  if (!intermediate.empty()) j["intermediate"] = intermediate;
  return j;
}

TrialRecord TrialRecord::from_json(const nlohmann::ordered_json& j) {
  TrialRecord r;
  r.trial = j.at("trial").get<int>();
  r.params = j.at("params");
  if (!j.at("objective").is_null()) r.objective = j.at("objective").get<double>();
  r.status = j.at("status").get<std::string>();
  r.error = j.value("error", "");
  r.run_dir = j.value("run_dir", "");
  r.seconds = j.value("seconds", 0.0);
  if (j.contains("intermediate")) r.intermediate = j.at("intermediate");
  return r;
}

// ---------------------------------------------------------------------------------------------
// Interruption: SIGINT/SIGTERM stop launching, forward SIGTERM to running trials (which
// checkpoint and exit 130), and the sweep exits 130 with the interrupted trials unrecorded.

namespace {

std::atomic<bool> g_interrupted{false};
constexpr int kMaxChildren = 256;
std::atomic<pid_t> g_children[kMaxChildren];

void on_signal(int) {
  g_interrupted.store(true);
  for (auto& c : g_children) {
    const pid_t p = c.load();
    if (p > 0) ::kill(p, SIGTERM);
  }
}

void track_child(pid_t pid, bool add) {
  for (auto& c : g_children) {
    pid_t expect = add ? 0 : pid;
    if (c.compare_exchange_strong(expect, add ? pid : 0)) return;
  }
}

struct Launch {
  int rc = -1;        // exit code, or 128 + signal
  std::string error;  // last non-empty line of the trial's log when rc != 0
};

std::string last_line(const fs::path& log) {
  std::ifstream in(log);
  std::string line, last;
  while (std::getline(in, line))
    if (line.find_first_not_of(" \t\r") != std::string::npos) last = line;
  return last;
}

// The number of trials launched so far by this process (the fault hook counts them).
std::atomic<int> g_launched{0};

Launch run_child(const std::vector<std::string>& args, const fs::path& log, const fs::path& pid_file) {
  std::string err;
  const pid_t pid = spawn_logged(args, log, true, &err);
  if (pid < 0) return {-1, fmt::format("cannot start {}: {}", args[0], err)};
  track_child(pid, true);
  write_file_atomic(pid_file, fmt::format("{}\n", pid));
  if (g_interrupted.load()) ::kill(pid, SIGTERM);
  // Fault hook for the tests: SIGKILL the sweep after launching this many + 1 trials, leaving
  // the trial orphaned in the middle of its run.
  if (const char* k = std::getenv("COVAR_SWEEP_FAULT_KILL_AFTER_TRIALS")) {
    if (++g_launched > std::atoi(k)) ::raise(SIGKILL);
  }
  int status = 0;
  while (::waitpid(pid, &status, 0) < 0 && errno == EINTR) {
  }
  track_child(pid, false);
  std::error_code ec;
  fs::remove(pid_file, ec);
  Launch r;
  r.rc = WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
  if (r.rc != 0) {
    r.error = last_line(log);
    if (r.error.empty()) r.error = fmt::format("covar train exited with {}", r.rc);
  }
  return r;
}

bool has_checkpoint(const fs::path& run_dir) {
  std::error_code ec;
  const fs::path c = run_dir / "checkpoints";
  if (!fs::is_directory(c, ec)) return false;
  for (const auto& e : fs::directory_iterator(c, ec))
    if (e.path().filename().string().rfind("step-", 0) == 0) return true;
  return false;
}

// The objective of a finished (or stopped) trial, read from its run directory. For metric:,
// only steps <= upto count (a pruning point); upto < 0 means all.
double read_objective(const SweepConfig& c, const fs::path& run_dir, int64_t upto) {
  const size_t colon = c.objective.find(':');
  const std::string kind = c.objective.substr(0, colon), field = c.objective.substr(colon + 1);
  if (kind == "eval") {
    const fs::path p = run_dir / "eval" / "latest.json";
    std::ifstream in(p);
    if (!in) fail("objective '{}': {} is missing", c.objective, p.string());
    nlohmann::json j;
    try {
      j = nlohmann::json::parse(in);
    } catch (const std::exception& e) {
      fail("objective '{}': {} is not JSON ({})", c.objective, p.string(), e.what());
    }
    const nlohmann::json* cur = &j;
    for (const auto& part : split_dotted_key(field)) {
      if (!cur->is_object() || !cur->contains(part))
        fail("objective '{}': no field '{}' in {}", c.objective, field, p.string());
      cur = &(*cur)[part];
    }
    if (!cur->is_number()) fail("objective '{}': field '{}' in {} is not a number", c.objective, field, p.string());
    return cur->get<double>();
  }
  const fs::path p = run_dir / "metrics.jsonl";
  std::ifstream in(p);
  if (!in) fail("objective '{}': {} is missing", c.objective, p.string());
  std::vector<double> vals;
  std::string line;
  while (std::getline(in, line)) {
    if (line.empty()) continue;
    nlohmann::json j;
    try {
      j = nlohmann::json::parse(line);
    } catch (const std::exception&) {
      continue;  // a torn last line of a killed run
    }
    if (upto >= 0 && j.value("step", int64_t{0}) > upto) continue;
    if (!c.metric_stage.empty() && j.value("stage", std::string()) != c.metric_stage) continue;
    if (j.contains(field) && j[field].is_number()) vals.push_back(j[field].get<double>());
  }
  if (vals.empty())
    fail("objective '{}': no '{}' values{} in {}", c.objective, field,
         c.metric_stage.empty() ? "" : " of stage " + c.metric_stage, p.string());
  const size_t k = std::min<size_t>(vals.size(), static_cast<size_t>(c.metric_window));
  double s = 0;
  for (size_t i = vals.size() - k; i < vals.size(); ++i) s += vals[i];
  return s / static_cast<double>(k);
}

// A trial's run config: the base (with the sweep's overrides), its variant's keys, its params.
toml::table trial_config(const SweepConfig& c, const toml::table& base, int trial, const Point& params) {
  toml::table t = base;
  for (const auto& [k, v] : params.items()) {
    if (k != kVariantKey || c.variants.empty()) {
      set_config_key(t, k, v);
      continue;
    }
    const auto it = std::find_if(c.variants.begin(), c.variants.end(), [&](const Variant& x) { return x.name == v; });
    if (it == c.variants.end()) fail("{}: trial {}: no variant {} in the sweep file", c.file, trial, v.dump());
    for (const auto& [key, value] : it->set) set_config_key(t, key, value);
  }
  return t;
}

// ---------------------------------------------------------------------------------------------

class Driver {
 public:
  Driver(SweepConfig cfg, SweepOptions opt) : c_(std::move(cfg)), o_(std::move(opt)) {}
  int run();

 private:
  struct Prepared {
    int trial;
    Point params;
    std::string name;
    fs::path config;
    std::string invalid;  // load_run_config's error, if any
  };

  Prepared prepare(int trial, const Point& params);
  TrialRecord run_trial(const Prepared& p);
  void record(const TrialRecord& r);
  void write_outputs();
  double internal(double objective) const { return c_.mode == "maximize" ? -objective : objective; }
  std::optional<double> median_at(int64_t step);
  int run_listed(const std::vector<Point>& points);
  int run_nlopt();

  SweepConfig c_;
  SweepOptions o_;
  fs::path dir_;
  toml::table base_;
  std::mutex mu_;  // records_, the trials.jsonl stream
  std::map<int, TrialRecord> records_;
  AppendFile jsonl_;
  bool no_best_ = false;
  DirLock lock_;  // SWEEP/lock, held for the sweep's life
};

Driver::Prepared Driver::prepare(int trial, const Point& params) {
  Prepared p{trial, params, trial_name(trial, params), {}, {}};
  const toml::table t = trial_config(c_, base_, trial, params);
  fs::create_directories(dir_ / "configs");
  p.config = dir_ / "configs" / (p.name + ".toml");
  write_file_atomic(p.config,
                    fmt::format("# {} of sweep '{}': {}\n{}", p.name, c_.name, params.dump(), to_toml_string(t)));
  try {
    (void)load_run_config(p.config.string());
  } catch (const Error& e) {
    p.invalid = e.what();
  }
  return p;
}

std::optional<double> Driver::median_at(int64_t step) {
  std::vector<double> v;
  const std::string key = std::to_string(step);
  for (const auto& [i, r] : records_)
    if (r.status == "done" && r.intermediate.contains(key)) v.push_back(internal(r.intermediate[key].get<double>()));
  if (static_cast<int>(v.size()) < c_.prune.min_trials || v.empty()) return std::nullopt;
  std::sort(v.begin(), v.end());
  const size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

TrialRecord Driver::run_trial(const Prepared& p) {
  const auto t0 = Clock::now();
  TrialRecord r;
  r.trial = p.trial;
  r.params = p.params;
  r.run_dir = p.name;
  auto finish = [&](std::string status, std::string error) {
    r.status = std::move(status);
    r.error = std::move(error);
    r.seconds = std::chrono::duration<double>(Clock::now() - t0).count();
    return r;
  };
  if (!p.invalid.empty()) return finish("failed", p.invalid);
  const fs::path run_dir = dir_ / p.name;
  fs::create_directories(dir_ / "logs");
  const fs::path log = dir_ / "logs" / (p.name + ".log");
  const fs::path pid_file = dir_ / (p.name + ".pid");
  std::vector<int64_t> stops;
  if (c_.prune.enabled) stops = c_.prune.at_steps;
  stops.push_back(-1);  // the end of the run
  for (const int64_t stop : stops) {
    std::vector<std::string> args = {o_.covar_binary,           "train",     p.config.string(),          "--run-dir",
                                     run_dir.string(),          "--workers", std::to_string(c_.workers), "--threads",
                                     std::to_string(c_.threads)};
    if (!c_.eval) args.push_back("--no-eval");
    if (stop >= 0) args.insert(args.end(), {"--stop-at-step", std::to_string(stop)});
    if (has_checkpoint(run_dir)) args.push_back("--resume");
    const Launch l = run_child(args, log, pid_file);
    if (g_interrupted.load() || l.rc == 130) {
      r.status = "interrupted";
      return r;
    }
    if (l.rc != 0) return finish("failed", fmt::format("covar train exited with {}: {}", l.rc, l.error));
    try {
      const double v = read_objective(c_, run_dir, stop);
      if (!std::isfinite(v)) return finish("failed", fmt::format("objective '{}' is {}", c_.objective, v));
      if (stop < 0) {
        r.objective = v;
        break;
      }
      r.intermediate[std::to_string(stop)] = v;
      std::lock_guard<std::mutex> lock(mu_);
      const auto m = median_at(stop);
      if (m && internal(v) > *m)
        return finish("pruned", fmt::format("{} = {} at step {} is worse than the median {} of done trials",
                                            c_.objective, v, stop, internal(*m) * (c_.mode == "maximize" ? -1 : 1)));
    } catch (const Error& e) {
      return finish("failed", e.what());
    }
  }
  return finish("done", "");
}

void Driver::record(const TrialRecord& r) {
  std::lock_guard<std::mutex> lock(mu_);
  records_[r.trial] = r;
  jsonl_.line(r.to_json().dump());
  fmt::print("trial {} {}{}  {}  ({:.1f} s){}\n", r.trial, r.status,
             r.objective ? fmt::format(" {}={}", c_.objective, *r.objective) : "", r.params.dump(), r.seconds,
             r.error.empty() ? "" : "  " + r.error);
  std::fflush(stdout);
}

int Driver::run_listed(const std::vector<Point>& points) {
  std::vector<Prepared> todo;
  for (int i = 0; i < static_cast<int>(points.size()); ++i) {
    if (records_.count(i)) {
      if (records_[i].params.dump() != points[i].dump())
        fail("{}: trial {} was recorded with params {} but the sweep file now gives {}; use a new --run-dir",
             (dir_ / "trials.jsonl").string(), i, records_[i].params.dump(), points[i].dump());
      continue;
    }
    Prepared p = prepare(i, points[i]);
    // A config no trial can run is the sweep file's fault: stop before launching anything.
    if (!p.invalid.empty()) fail("{}: trial {} {}: {}", c_.file, i, points[i].dump(), p.invalid);
    todo.push_back(std::move(p));
  }
  const int skipped = static_cast<int>(points.size() - todo.size());
  if (skipped > 0) fmt::print("sweep {}: {} of {} trials already recorded\n", c_.name, skipped, points.size());
  std::atomic<size_t> next{0};
  auto work = [&] {
    for (;;) {
      if (g_interrupted.load()) return;
      const size_t k = next++;
      if (k >= todo.size()) return;
      const TrialRecord r = run_trial(todo[k]);
      if (r.status != "interrupted") record(r);
    }
  };
  const int p = std::max(1, std::min<int>(o_.parallel, static_cast<int>(todo.size())));
  std::vector<std::thread> pool;
  for (int i = 1; i < p; ++i) pool.emplace_back(work);
  work();
  for (auto& t : pool) t.join();
  return g_interrupted.load() ? 130 : 0;
}

int Driver::run_nlopt() {
  const Space space(c_.params);
  // The queue to the main thread: one pending point at a time (the objective blocks).
  std::mutex qmu;
  std::condition_variable qcv;
  std::optional<Prepared> request;
  std::optional<TrialRecord> answer;
  bool search_done = false;
  std::map<std::string, double> cache;  // rounded point -> value NLopt saw
  int next_trial = 0;
  double worst = -HUGE_VAL;
  MinimizeResult result;
  std::string search_error;

  auto value_of = [&](const TrialRecord& r) {
    if (r.status == "done" && r.objective) {
      worst = std::max(worst, internal(*r.objective));
      return internal(*r.objective);
    }
    if (c_.failure_penalty) return *c_.failure_penalty;
    return std::isfinite(worst) ? worst + std::max(1.0, std::abs(worst)) : 1e6;
  };
  auto objective = [&](const std::vector<double>& x) -> double {
    const Point pt = space.to_point(x);
    const std::string key = pt.dump();
    if (auto it = cache.find(key); it != cache.end()) return it->second;
    const int trial = next_trial++;
    TrialRecord r;
    bool have = false;
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (auto it = records_.find(trial); it != records_.end()) {
        if (it->second.params.dump() != key)
          throw Error(
              fmt::format("{}: trial {} was recorded with params {} but the search now asks for {}; "
                          "use a new --run-dir",
                          (dir_ / "trials.jsonl").string(), trial, it->second.params.dump(), key));
        r = it->second;
        have = true;
      }
    }
    if (!have) {
      if (g_interrupted.load()) throw StopSearch{};
      std::unique_lock<std::mutex> lock(qmu);
      request = prepare(trial, pt);
      qcv.notify_all();
      qcv.wait(lock, [&] { return answer.has_value(); });
      r = *answer;
      answer.reset();
      if (r.status == "interrupted") throw StopSearch{};
    }
    const double v = value_of(r);
    cache[key] = v;
    return v;
  };
  std::thread search([&] {
    try {
      result = nlopt_minimize(c_.algorithm, space.lower(), space.upper(), c_.trials, c_.seed, objective);
    } catch (const std::exception& e) {
      search_error = e.what();
    }
    std::lock_guard<std::mutex> lock(qmu);
    search_done = true;
    qcv.notify_all();
  });
  for (;;) {
    Prepared p;
    {
      std::unique_lock<std::mutex> lock(qmu);
      qcv.wait(lock, [&] { return search_done || request.has_value(); });
      if (!request) break;
      p = std::move(*request);
      request.reset();
    }
    TrialRecord r = run_trial(p);
    if (r.status != "interrupted") record(r);
    std::lock_guard<std::mutex> lock(qmu);
    answer = std::move(r);
    qcv.notify_all();
  }
  search.join();
  if (!search_error.empty()) throw Error(search_error);
  if (g_interrupted.load()) return 130;
  fmt::print("nlopt {}: {} evaluations, {} trials, status {}\n", c_.algorithm, result.evaluations, next_trial,
             result.status);
  return 0;
}

std::string csv_field(const std::string& s) {
  if (s.find_first_of(",\"\n") == std::string::npos) return s;
  std::string q = "\"";
  for (char ch : s) q += ch == '"' ? std::string("\"\"") : std::string(1, ch);
  return q + "\"";
}

std::string value_text(const nlohmann::ordered_json& v) {
  if (v.is_string()) return v.get<std::string>();
  if (v.is_number_float()) return fmt::format("{}", v.get<double>());
  return v.dump();
}

void Driver::write_outputs() {
  std::vector<const TrialRecord*> rs;
  for (const auto& [i, r] : records_) rs.push_back(&r);
  std::stable_sort(rs.begin(), rs.end(), [&](const TrialRecord* a, const TrialRecord* b) {
    return report::ranks_before({a->status, a->objective, a->trial}, {b->status, b->objective, b->trial},
                                c_.mode == "maximize");
  });
  std::ostringstream csv;
  std::vector<std::string> keys;  // the params' columns: the variant, then each swept key
  if (!c_.variants.empty()) keys.push_back(kVariantKey);
  for (const auto& p : c_.params) keys.push_back(p.key);
  csv << "rank,trial,status,objective";
  for (const auto& k : keys) csv << "," << csv_field(k);
  csv << ",run_dir\n";
  int rank = 0;
  for (const TrialRecord* r : rs) {
    csv << ++rank << "," << r->trial << "," << r->status << ","
        << (r->objective ? fmt::format("{}", *r->objective) : std::string());
    for (const auto& k : keys) csv << "," << csv_field(value_text(r->params[k]));
    csv << "," << csv_field(r->run_dir) << "\n";
  }
  write_file_atomic(dir_ / "summary.csv", csv.str());
  fmt::print("\n{}", csv.str());
  // Success by variant, mean ± sd over the replicate key (report/variants.h).
  std::vector<report::TrialRef> refs;
  for (const auto& [i, r] : records_) refs.push_back({r.trial, r.params, r.status, r.objective, dir_ / r.run_dir});
  const report::VariantSummary vs = report::summarize_variants(refs, c_.replicate_key, c_.objective);
  if (vs.has_success()) {
    write_file_atomic(dir_ / "variants.md", vs.markdown());
    write_file_atomic(dir_ / "variants.json", vs.to_json().dump(2) + "\n");
    fmt::print("\n{}", vs.markdown());
  }
  if (rs.empty() || rs[0]->status != "done" || !rs[0]->objective) {
    no_best_ = true;
    return;
  }
  {
    const fs::path cfg = dir_ / "configs" / (rs[0]->run_dir + ".toml");
    std::ifstream in(cfg);
    std::stringstream text;
    text << in.rdbuf();
    write_file_atomic(dir_ / "best.toml", fmt::format("# best of sweep '{}': {}, {} = {}\n{}", c_.name, rs[0]->run_dir,
                                                      c_.objective, *rs[0]->objective, text.str()));
    fmt::print("best: {} ({} = {}), config {}\n", rs[0]->run_dir, c_.objective, *rs[0]->objective,
               (dir_ / "best.toml").string());
  }
}

int Driver::run() {
  dir_ = o_.run_dir.empty() ? fs::path("runs") / c_.name : fs::path(o_.run_dir);
  const fs::path state = dir_ / "sweep.toml", jsonl = dir_ / "trials.jsonl";
  std::stringstream text;
  text << std::ifstream(c_.file).rdbuf();
  if (fs::exists(state)) {
    std::stringstream old;
    old << std::ifstream(state).rdbuf();
    if (old.str() != text.str())
      fail("{}: the sweep file differs from {} that started this sweep; use a new --run-dir", c_.file, state.string());
  } else if (o_.resume) {
    fail("--resume: no sweep to resume in {} (run without --resume to start it)", dir_.string());
  }
  try {
    base_ = load_config_file(c_.base_config, c_.overrides);
  } catch (const Error& e) {
    fail("{}: base_config: {}", c_.file, e.what());
  }
  // One sweep per directory (each trial's `covar train` locks its own run directory too).
  lock_ = DirLock::acquire(dir_, "sweep directory");
  if (!fs::exists(state)) write_file_atomic(state, text.str());
  if (std::ifstream in{jsonl}) {
    std::string line;
    while (std::getline(in, line)) {
      if (line.empty()) continue;
      try {
        TrialRecord r = TrialRecord::from_json(nlohmann::ordered_json::parse(line));
        records_[r.trial] = std::move(r);
      } catch (const std::exception&) {
        // A line torn by a kill: that trial runs again.
      }
    }
  }
  // Rewrite the records (dropping a torn line) so appends start on a fresh line.
  {
    std::string lines;
    for (const auto& [i, r] : records_) lines += r.to_json().dump() + "\n";
    write_file_atomic(jsonl, lines);
  }
  jsonl_ = AppendFile(jsonl);

  struct sigaction sa {};
  sa.sa_handler = on_signal;
  sigemptyset(&sa.sa_mask);
  sigaction(SIGINT, &sa, nullptr);
  sigaction(SIGTERM, &sa, nullptr);

  const unsigned cores = std::max(1u, std::thread::hardware_concurrency());
  const int per_trial = (c_.workers + 1) * c_.threads;
  const int fit = std::max(1, static_cast<int>(cores) / per_trial);
  if (o_.parallel > fit) {
    fmt::print(stderr, "--parallel {}: {} cores fit {} trial(s) of {} process(es) x {} thread(s); running {}\n",
               o_.parallel, cores, fit, c_.workers + 1, c_.threads, fit);
    o_.parallel = fit;
  }
  if (c_.method == "nlopt" && o_.parallel > 1) {
    fmt::print(stderr, "--parallel {}: method 'nlopt' asks for one point at a time; running trials one by one\n",
               o_.parallel);
    o_.parallel = 1;
  }
  fmt::print("sweep {} ({}, {} params) in {}\n", c_.name, c_.method == "nlopt" ? "nlopt " + c_.algorithm : c_.method,
             c_.params.size(), dir_.string());
  std::fflush(stdout);
  int rc = 0;
  if (c_.method == "nlopt") {
    rc = run_nlopt();
  } else {
    rc = run_listed(listed_points(c_));
  }
  jsonl_ = AppendFile();
  write_outputs();
  if (rc == 130)
    fmt::print(stderr, "sweep interrupted; run `covar sweep {} --resume{}` to continue\n", c_.file,
               o_.run_dir.empty() ? "" : " --run-dir " + o_.run_dir);
  if (rc == 0 && no_best_)
    fail("no trial finished in {}; the errors are in {}", dir_.string(), (dir_ / "trials.jsonl").string());
  return rc;
}

}  // namespace

namespace {

// --dry-run: every listed trial's config built and checked by load_run_config, then listed.
int dry_run(const SweepConfig& c) {
  toml::table base;
  try {
    base = load_config_file(c.base_config, c.overrides);
  } catch (const Error& e) {
    fail("{}: base_config: {}", c.file, e.what());
  }
  const fs::path tmp = fs::temp_directory_path() / fmt::format("covar-sweep-dry-run-{}.toml", ::getpid());
  auto check = [&](const toml::table& t, const std::string& what) {
    write_file_atomic(tmp, to_toml_string(t));
    try {
      (void)load_run_config(tmp.string());
    } catch (const Error& e) {
      std::error_code ec;
      fs::remove(tmp, ec);
      fail("{}: {}: {}", c.file, what, e.what());
    }
  };
  const std::vector<Point> points = listed_points(c);
  fmt::print("sweep {} ({}), base config {}\n", c.name, c.method == "nlopt" ? "nlopt " + c.algorithm : c.method,
             c.base_config);
  for (int i = 0; i < static_cast<int>(points.size()); ++i) {
    check(trial_config(c, base, i, points[i]), fmt::format("trial {} {}", i, points[i].dump()));
    fmt::print("{}  {}\n", trial_name(i, points[i]), points[i].dump());
  }
  if (c.method == "nlopt") {
    check(base, "base config");
    fmt::print("nlopt: the points come from the search, at most {} trials\n", c.trials);
  } else {
    fmt::print("{} trials{}, configs checked; objective {} ({}), replicate key {}\n", points.size(),
               c.variants.empty() ? "" : fmt::format(" ({} variants)", c.variants.size()), c.objective, c.mode,
               c.replicate_key);
  }
  std::error_code ec;
  fs::remove(tmp, ec);
  return 0;
}

}  // namespace

std::vector<Point> listed_points(const SweepConfig& c) {
  std::vector<Point> points;
  if (c.method == "grid") {
    std::vector<Point> grid = c.params.empty() ? std::vector<Point>{Point::object()} : grid_points(c.params);
    if (c.variants.empty()) {
      points = std::move(grid);
    } else {
      for (const auto& v : c.variants)
        for (const auto& g : grid) {
          Point pt = Point::object();
          pt[kVariantKey] = v.name;
          for (const auto& [k, x] : g.items()) pt[k] = x;
          points.push_back(std::move(pt));
        }
    }
    if (c.trials > 0 && static_cast<size_t>(c.trials) < points.size()) points.resize(c.trials);
  } else if (c.method == "random") {
    for (int i = 0; i < c.trials; ++i) points.push_back(random_point(c.params, c.seed, i));
  }
  return points;
}

int run_sweep(const SweepOptions& options) {
  SweepConfig c = load_sweep_config(options.sweep_file);
  if (options.dry_run) return dry_run(c);
  Driver d(std::move(c), options);
  return d.run();
}

}  // namespace covar::sweep
