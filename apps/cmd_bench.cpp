// covar bench [CONFIG] [--threads T] [--batch B] [--workers N]: one command that measures, in one
// run, this machine's float32 GEMM peak (covar's tiled GEMM, same threads), the best library
// SGEMM at the same size and the FMA peak (apps/peaks.h), the training step
// of CONFIG's model (forward + backward + AdamW at batch B on synthetic inputs, median of
// --steps timed steps after warm-up) with samples/s, GFLOP/s from `covar plan`'s FLOP count and
// the share of each of the three peaks, 30-step sampling latency at B=1, peak resident memory, C++ heap
// allocations and page faults per step, and with --workers N the distributed step of a real
// `covar train` run split into compute / transfer / aggregation / optimizer.
// Output: a table on stdout and, with --json FILE, the same figures as JSON.
#include <sys/resource.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <limits>
#include <nlohmann/json.hpp>

#include <fmt/format.h>

#include "apps/commands.h"
#include "apps/peaks.h"
#include "core/error.h"
#include "core/file_io.h"
#include "core/parallel.h"
#include "core/rng.h"
#include "core/spawn.h"
#include "model/flow.h"
#include "model/gemm.h"
#include "model/plan.h"
#include "model/synthetic.h"
#include "optim/adamw.h"
#include "trainer/run_config.h"

// C++ heap allocations of the whole process: apps/alloc_count.cpp replaces operator new in the
// covar-bench binary only, which `covar bench` runs (apps/main.cpp); training processes and
// workers never carry the counter. Weak: in covar itself the symbol is absent (null), and the
// bench reports the allocations as not counted.
namespace covar {
[[gnu::weak]] uint64_t cxx_allocations();
}

namespace covar::cli {
namespace {

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

struct Stats {
  double min = 0, median = 0, max = 0;
  int n = 0;
};
Stats stats_of(std::vector<double> v) {
  Stats s;
  if (v.empty()) return s;
  std::sort(v.begin(), v.end());
  s.n = int(v.size());
  s.min = v.front();
  s.max = v.back();
  s.median = v.size() % 2 ? v[v.size() / 2] : 0.5 * (v[v.size() / 2 - 1] + v[v.size() / 2]);
  return s;
}
nlohmann::json to_json(const Stats& s) {
  return {{"min", s.min}, {"median", s.median}, {"max", s.max}, {"n", s.n}};
}

long minor_faults() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return u.ru_minflt;
}
double peak_rss_mib() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return double(u.ru_maxrss) / 1024.0;  // KiB on Linux
}

// Single-GEMM peak: n×n×n float products through covar's gemm (the model's path).
Stats gemm_peak(int n, int runs) {
  std::vector<float> a(size_t(n) * n), b(a.size()), c(a.size());
  const CounterRng r(1, RngStream::kTest, 0, 0, 0);
  for (size_t i = 0; i < a.size(); ++i) a[i] = float(r.uniform(i) - 0.5), b[i] = float(r.uniform(i + a.size()) - 0.5);
  Workspace ws;
  gemm(false, false, n, n, n, a.data(), b.data(), c.data(), false, ws);  // warm-up
  std::vector<double> gf;
  for (int i = 0; i < runs; ++i) {
    const auto t0 = Clock::now();
    gemm(false, false, n, n, n, a.data(), b.data(), c.data(), false, ws);
    gf.push_back(2.0 * n * n * double(n) / seconds_since(t0) / 1e9);
  }
  return stats_of(gf);
}

struct TrainResult {
  Stats step_s;
  double allocs_per_step = 0, faults_per_step = 0;
};

TrainResult bench_train(const RunConfig& rc, int B, int steps, int warmup) {
  CovarModel<float> model(rc.model);
  model.init_parameters(1);
  SyntheticBatch in(rc.model, B);
  OptimConfig oc;
  oc.lr = 1e-4;
  AdamW opt(oc, model.arena());
  uint64_t step = 0;
  auto one = [&] {
    model.arena().zero_grad();
    flow_train_shard(model, rc.flow, in.samples, B, 1, 1, step);
    opt.step(model.arena(), oc.lr, int64_t(step));
    ++step;
  };
  for (int i = 0; i < warmup; ++i) one();
  std::vector<double> t;
  const bool counted = &cxx_allocations != nullptr;
  const uint64_t news0 = counted ? cxx_allocations() : 0;
  const long f0 = minor_faults();
  for (int i = 0; i < steps; ++i) {
    const auto t0 = Clock::now();
    one();
    t.push_back(seconds_since(t0));
  }
  TrainResult r;
  r.allocs_per_step = counted ? double(cxx_allocations() - news0) / steps : std::numeric_limits<double>::quiet_NaN();
  r.faults_per_step = double(minor_faults() - f0) / steps;
  r.step_s = stats_of(t);
  return r;
}

Stats bench_sample(const RunConfig& rc, int steps, int runs) {
  CovarModel<float> model(rc.model);
  model.init_parameters(1);
  const SyntheticBatch in(rc.model, 1);
  SampleConfig sc = rc.sample;
  sc.steps = steps;
  const SampleRequest req = in.request(1);
  (void)flow_sample(model, rc.flow, sc, {req});  // warm-up
  std::vector<double> t;
  for (int i = 0; i < runs; ++i) {
    const auto t0 = Clock::now();
    (void)flow_sample(model, rc.flow, sc, {req});
    t.push_back(seconds_since(t0));
  }
  return stats_of(t);
}

// --workers N: a real `covar train` of CONFIG with N local workers, its per-step timing split
// read back from metrics.jsonl (steps after the first `skip` are counted).
struct DistResult {
  Stats step_s, compute_s, transfer_s, aggregate_s, optimizer_s;
  bool split = false;
  int steps = 0;
};

DistResult bench_distributed(const std::string& config, const std::vector<std::string>& overrides, int workers,
                             int threads, int skip) {
  std::string tmpl = (fs::temp_directory_path() / "covar-bench-XXXXXX").string();  // $TMPDIR or /tmp
  if (!::mkdtemp(tmpl.data())) fail("covar bench: cannot create a temporary directory {}", tmpl);
  const fs::path dir = fs::path(tmpl);
  const fs::path run = dir / "run", log = dir / "train.log";
  std::vector<std::string> args = {fs::read_symlink("/proc/self/exe").string(),
                                   "train",
                                   config,
                                   "--workers",
                                   std::to_string(workers),
                                   "--threads",
                                   std::to_string(threads),
                                   "--run-dir",
                                   run.string()};
  for (const auto& o : overrides) args.push_back(o);
  std::string err;
  const pid_t pid = spawn_logged(args, log, false, &err);
  if (pid < 0) fail("covar bench: cannot start {}: {}", args[0], err);
  int status = 0;
  while (::waitpid(pid, &status, 0) < 0 && errno == EINTR) {
  }
  auto cleanup = [&] {
    std::error_code ec;
    fs::remove_all(dir, ec);
  };
  if (!WIFEXITED(status) || WEXITSTATUS(status) != 0) {
    std::string last, line;
    std::ifstream f(log);
    while (std::getline(f, line))
      if (!line.empty()) last = line;
    cleanup();
    fail("covar bench: the --workers run of {} failed: {}", config, last);
  }
  std::vector<double> step, comp, xfer, agg, opt;
  bool split = true;
  std::ifstream m(run / "metrics.jsonl");
  std::string line;
  while (std::getline(m, line)) {
    const auto j = nlohmann::json::parse(line, nullptr, false);
    if (j.is_discarded() || !j.contains("step_seconds") || !j.contains("step")) continue;
    if (j["step"].get<int64_t>() <= skip) continue;
    step.push_back(j["step_seconds"].get<double>());
    if (j.contains("time_compute_s") && j.contains("time_transfer_s") && j.contains("time_aggregate_s") &&
        j.contains("time_optimizer_s")) {
      comp.push_back(j["time_compute_s"].get<double>());
      xfer.push_back(j["time_transfer_s"].get<double>());
      agg.push_back(j["time_aggregate_s"].get<double>());
      opt.push_back(j["time_optimizer_s"].get<double>());
    } else {
      split = false;
    }
  }
  cleanup();
  if (step.empty()) fail("covar bench: the --workers run of {} logged no step after step {}", config, skip);
  DistResult r;
  r.steps = int(step.size());
  r.step_s = stats_of(step);
  r.split = split;
  if (split) {
    r.compute_s = stats_of(comp);
    r.transfer_s = stats_of(xfer);
    r.aggregate_s = stats_of(agg);
    r.optimizer_s = stats_of(opt);
  }
  return r;
}

std::string default_config() {
  if (fs::exists("configs/bench.toml")) return "configs/bench.toml";
  // Installed: <prefix>/bin/covar beside <prefix>/share/covar/configs (cmake/install.cmake).
  std::error_code ec;
  const fs::path exe = fs::read_symlink("/proc/self/exe", ec);
  if (!ec) {
    const fs::path installed = exe.parent_path().parent_path() / "share" / "covar" / "configs" / "bench.toml";
    if (fs::exists(installed, ec)) return installed.string();
  }
#ifdef COVAR_SOURCE_DIR
  const fs::path p = fs::path(COVAR_SOURCE_DIR) / "configs" / "bench.toml";
  if (fs::exists(p)) return p.string();
#endif
  return "configs/bench.toml";
}

struct BenchOpts {
  std::string config;
  std::vector<std::string> overrides;
  int threads = 1, batch = 8, steps = 10, warmup = 3, sample_steps = 30, sample_runs = 5;
  int workers = 0, gemm_n = 1024;
  std::string json;
  bool skip_sample = false;
  std::vector<int> sgemm_probe;  // N THREADS RUNS
};

// Every figure `covar bench` prints and writes.
struct BenchFigures {
  GemmPrecision precision = GemmPrecision::kFp32;
  int batch = 0;
  ModelPlan plan;
  Stats peak, sample, fma, libs;
  TrainResult tr;
  double flops_step = 0, gflops = 0, rss = 0;
  LibrarySgemm lib;
  DistResult dist;
};

BenchFigures measure(const BenchOpts& o) {
  BenchFigures f;
  const RunConfig rc = load_run_config(o.config, o.overrides, false);
  set_gemm_precision(rc.precision);  // train.precision=bf16 measures the bf16 products
  f.precision = rc.precision;
  f.plan = plan_model(rc.model, nullptr);
  f.batch = o.batch;
  // The FMA peak on either side of covar's GEMM peak, so that both see the machine as it was
  // (one CI run measured the FMA loop 18% under the GEMM while another test ran beside it).
  std::vector<double> fma = fma_peak_gflops(o.threads, 11);
  f.peak = gemm_peak(o.gemm_n, 7);
  for (double g : fma_peak_gflops(o.threads, 10)) fma.push_back(g);
  f.fma = stats_of(fma);
  f.tr = bench_train(rc, f.batch, o.steps, o.warmup);
  f.flops_step = f.plan.train_flops_per_sample * f.batch;
  f.gflops = f.flops_step / f.tr.step_s.median / 1e9;
  if (!o.skip_sample) f.sample = bench_sample(rc, o.sample_steps, o.sample_runs);
  f.rss = peak_rss_mib();
  // The library's limit, after the model's measurements (it runs in child processes).
  f.lib = library_sgemm_peak(o.gemm_n, o.threads, 7);
  f.libs = stats_of(f.lib.gflops);
  if (o.workers > 0) {
    std::vector<std::string> ov = o.overrides;
    ov.push_back(fmt::format("train.global_batch={}", f.batch));
    // The simulator's actions have 4 dims (configs/bench.toml).
    if (rc.model.with_action && rc.model.action_dim != 4) ov.push_back("model.action_dim=4");
    f.dist = bench_distributed(o.config, ov, o.workers, o.threads, 2);
  }
  return f;
}

void print_figures(const BenchOpts& o, const BenchFigures& f) {
  const int B = f.batch;
  fmt::print("covar bench: {} (B={}, {} thread{}, {} products)\n", o.config, B, o.threads, o.threads > 1 ? "s" : "",
             kind_name(f.precision, kGemmPrecisionNames));
  fmt::print("  {:<34} {:>10} {:>10} {:>10}\n", "", "min", "median", "max");
  auto row = [](const std::string& what, const Stats& s, double k, const std::string& unit) {
    fmt::print("  {:<34} {:>10.4g} {:>10.4g} {:>10.4g}  {}\n", what, s.min * k, s.median * k, s.max * k, unit);
  };
  row(fmt::format("GEMM peak {}³ (covar)", o.gemm_n), f.peak, 1.0, "GFLOP/s");
  if (f.libs.n > 0)
    row(fmt::format("library SGEMM {}³", o.gemm_n), f.libs, 1.0,
        fmt::format("GFLOP/s {}", fs::path(f.lib.library).parent_path().filename().string()));
  else
    fmt::print("  {:<34} {:>10}  {}\n", fmt::format("library SGEMM {}³", o.gemm_n), "-", f.lib.note);
  row(fmt::format("FMA peak ({})", fma_isa()), f.fma, 1.0, "GFLOP/s (the max is the peak)");
  if (f.peak.median > 1.05 * f.fma.max)  // no product beats the FMA units: something else ran on the core
    fmt::print(
        "  (the FMA peak reads below the GEMM: the machine was busy while it ran, so the shares of it are low)\n");
  row(fmt::format("train step ({} steps)", f.tr.step_s.n), f.tr.step_s, 1e3, "ms");
  fmt::print("  {:<34} {:>10.4g} samples/s, {:.4g} GFLOP/s\n", "  at the median", B / f.tr.step_s.median, f.gflops);
  fmt::print("  {:<34} {:>10.0f}% of covar's GEMM peak, {} of the library SGEMM, {:.0f}% of the FMA peak\n", "  share",
             100.0 * f.gflops / f.peak.median,
             f.libs.n > 0 ? fmt::format("{:.0f}%", 100.0 * f.gflops / f.libs.median) : std::string("-"),
             100.0 * f.gflops / f.fma.max);
  fmt::print("  {:<34} {:>10.4g} GFLOP (plan), {:.3g} C++ allocations, {:.3g} page faults\n", "  per step",
             f.flops_step / 1e9, f.tr.allocs_per_step, f.tr.faults_per_step);
  if (!o.skip_sample)
    row(fmt::format("sampling {} steps, B=1 ({} runs)", o.sample_steps, f.sample.n), f.sample, 1e3, "ms");
  fmt::print("  {:<34} {:>10.1f} MiB\n", "peak resident memory", f.rss);
  if (o.workers == 0) return;
  const DistResult& d = f.dist;
  fmt::print("  distributed: {} workers x {} thread{}, {} steps of `covar train` (after step 2)\n", o.workers,
             o.threads, o.threads > 1 ? "s" : "", d.steps);
  row("  step", d.step_s, 1e3, "ms");
  fmt::print("  {:<34} {:>10.4g} samples/s\n", "  at the median", B / d.step_s.median);
  if (!d.split) {
    fmt::print("  (this covar train does not record the compute/transfer split)\n");
    return;
  }
  row("  compute", d.compute_s, 1e3, "ms");
  row("  transfer", d.transfer_s, 1e3, "ms");
  row("  aggregation", d.aggregate_s, 1e3, "ms");
  row("  optimizer", d.optimizer_s, 1e3, "ms");
  fmt::print("  {:<34} {:>10.1f} %\n", "  transfer + aggregation share",
             100.0 * (d.transfer_s.median + d.aggregate_s.median) / d.step_s.median);
}

nlohmann::json figures_json(const BenchOpts& o, const BenchFigures& f) {
  const int B = f.batch;
  nlohmann::json j = {
      {"config", o.config},
      {"threads", o.threads},
      {"precision", kind_name(f.precision, kGemmPrecisionNames)},
      {"batch", B},
      {"params", f.plan.total_params},
      {"gemm_peak_gflops", to_json(f.peak)},
      {"gemm_size", o.gemm_n},
      {"train_step_s", to_json(f.tr.step_s)},
      {"samples_per_s", B / f.tr.step_s.median},
      {"train_flops_per_step", f.flops_step},
      {"gflops", f.gflops},
      {"peak_share", f.gflops / f.peak.median},
      {"fma_peak_gflops", to_json(f.fma)},
      {"fma_isa", fma_isa()},
      {"library_sgemm_gflops", f.libs.n > 0 ? to_json(f.libs) : nlohmann::json()},
      {"library_sgemm", f.lib.library},
      {"library_sgemm_note", f.lib.note},
      {"shares",
       {{"gemm", f.gflops / f.peak.median},
        {"library_sgemm", f.libs.n > 0 ? nlohmann::json(f.gflops / f.libs.median) : nlohmann::json()},
        {"fma", f.gflops / f.fma.max}}},
      {"allocations_per_step", f.tr.allocs_per_step},
      {"page_faults_per_step", f.tr.faults_per_step},
      {"peak_rss_mib", f.rss},
  };
  if (!o.skip_sample) j["sample_s"] = to_json(f.sample), j["sample_steps"] = o.sample_steps;
  if (o.workers > 0) {
    const DistResult& d = f.dist;
    nlohmann::json dj = {{"workers", o.workers},
                         {"steps", d.steps},
                         {"step_s", to_json(d.step_s)},
                         {"samples_per_s", B / d.step_s.median}};
    if (d.split) {
      dj["compute_s"] = to_json(d.compute_s);
      dj["transfer_s"] = to_json(d.transfer_s);
      dj["aggregate_s"] = to_json(d.aggregate_s);
      dj["optimizer_s"] = to_json(d.optimizer_s);
    }
    j["distributed"] = dj;
  }
  return j;
}

}  // namespace

void add_bench_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("bench", "Measure GEMM peak, training step and sampling speed");
  auto o = std::make_shared<BenchOpts>();
  config_arg(cmd->add_option("config", o->config, "Run or model config (default configs/bench.toml)"));
  overrides_arg(cmd->add_option("overrides", o->overrides, "key=value overrides"));
  cmd->add_option("--threads", o->threads, "Threads for every measurement")->capture_default_str();
  cmd->add_option("--batch", o->batch, "Training batch")->capture_default_str()->check(CLI::Range(1, 4096));
  cmd->add_option("--steps", o->steps, "Timed training steps (at least 10)")
      ->capture_default_str()
      ->check(CLI::Range(10, 100000));
  cmd->add_option("--warmup", o->warmup, "Untimed steps first")->capture_default_str()->check(CLI::Range(1, 1000));
  cmd->add_option("--sample-steps", o->sample_steps, "Euler steps of the sampling measurement")
      ->capture_default_str()
      ->check(CLI::Range(1, 10000));
  cmd->add_option("--sample-runs", o->sample_runs, "Timed sampling runs")
      ->capture_default_str()
      ->check(CLI::Range(1, 1000));
  cmd->add_flag("--skip-sample", o->skip_sample, "Do not measure sampling");
  cmd->add_option("--gemm-size", o->gemm_n, "n of the n×n×n GEMM peak")
      ->capture_default_str()
      ->check(CLI::Range(64, 8192));
  cmd->add_option("--workers", o->workers, "Also time a distributed `covar train` of CONFIG with N local workers")
      ->check(CLI::Range(0, 64));
  cmd->add_option("--json", o->json, "Write the figures as JSON to this file ('-' = stdout)");
  cmd->add_option("--sgemm-probe", o->sgemm_probe, "(internal: the library SGEMM measurement's child)")
      ->expected(3)
      ->group("");
  cmd->callback([o] {
    if (!o->sgemm_probe.empty()) {
      const int rc = sgemm_probe(o->sgemm_probe[0], o->sgemm_probe[1], o->sgemm_probe[2]);
      if (rc != 0) std::exit(rc);
      return;
    }
    if (o->config.empty()) o->config = default_config();
    tune_allocator();
    set_num_threads(o->threads);
    const BenchFigures f = measure(*o);
    print_figures(*o, f);
    if (o->json.empty()) return;
    const nlohmann::json j = figures_json(*o, f);
    if (o->json == "-")
      fmt::print("{}\n", j.dump(2));
    else
      write_file_atomic(o->json, j.dump(2) + "\n");
  });
}

}  // namespace covar::cli
