#include "apps/peaks.h"

#include <dlfcn.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <string_view>
#include <thread>

#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
#endif

#include <fmt/format.h>

namespace covar::cli {
namespace {

using Clock = std::chrono::steady_clock;

// 12 independent chains (enough to cover the FMA latency of 4 cycles × 2 ports, with room),
// `iters` rounds each; returns the FLOPs done. The result is folded into `sink` so that the
// loop cannot be dropped.
constexpr int kChains = 12;
// Not instrumented: under ASan the accumulators would live in memory and the loop would measure
// loads and stores (the sanitizer suite saw 23 GFLOP/s), not the FMA units.
#define COVAR_REGISTERS_ONLY __attribute__((no_sanitize("address", "undefined")))
#if defined(__AVX512F__)
constexpr int kLanes = 16;
COVAR_REGISTERS_ONLY double fma_loop(long iters, float* sink) {
  __m512 acc[kChains];
  for (int c = 0; c < kChains; ++c) acc[c] = _mm512_set1_ps(0.001f * float(c));
  const __m512 m = _mm512_set1_ps(0.999999f), a = _mm512_set1_ps(1e-7f);
  for (long i = 0; i < iters; ++i)
    for (int c = 0; c < kChains; ++c) acc[c] = _mm512_fmadd_ps(acc[c], m, a);
  __m512 s = acc[0];
  for (int c = 1; c < kChains; ++c) s = _mm512_add_ps(s, acc[c]);
  alignas(64) float v[16];
  _mm512_store_ps(v, s);
  for (float x : v) *sink += x;
  return 2.0 * kLanes * kChains * double(iters);
}
#elif defined(__AVX2__) && defined(__FMA__)
constexpr int kLanes = 8;
COVAR_REGISTERS_ONLY double fma_loop(long iters, float* sink) {
  __m256 acc[kChains];
  for (int c = 0; c < kChains; ++c) acc[c] = _mm256_set1_ps(0.001f * float(c));
  const __m256 m = _mm256_set1_ps(0.999999f), a = _mm256_set1_ps(1e-7f);
  for (long i = 0; i < iters; ++i)
    for (int c = 0; c < kChains; ++c) acc[c] = _mm256_fmadd_ps(acc[c], m, a);
  __m256 s = acc[0];
  for (int c = 1; c < kChains; ++c) s = _mm256_add_ps(s, acc[c]);
  alignas(32) float v[8];
  _mm256_store_ps(v, s);
  for (float x : v) *sink += x;
  return 2.0 * kLanes * kChains * double(iters);
}
#else
constexpr int kLanes = 1;
COVAR_REGISTERS_ONLY double fma_loop(long iters, float* sink) {
  std::array<float, kChains> acc;
  for (int c = 0; c < kChains; ++c) acc[c] = 0.001f * float(c);
  for (long i = 0; i < iters; ++i)
    for (int c = 0; c < kChains; ++c) acc[c] = std::fma(acc[c], 0.999999f, 1e-7f);
  for (float x : acc) *sink += x;
  return 2.0 * kLanes * kChains * double(iters);
}
#endif

// The library's call, as the CBLAS interface declares it.
using SgemmFn = void (*)(int order, int ta, int tb, int m, int n, int k, float alpha, const float* a, int lda,
                         const float* b, int ldb, float beta, float* c, int ldc);
constexpr int kRowMajor = 101, kNoTrans = 111;

// Runs `covar bench --sgemm-probe` with the OpenBLAS of `dir` first on the library path and
// OPENBLAS_CORETYPE unset: covar loads OpenBLAS at start-up (OpenCV's LAPACK), and the library
// reads its core type and thread settings then, so each build is measured in a process of its
// own. Returns the figures, and the library the probe found loaded.
std::vector<double> measure(const std::string& dir, int n, int threads, int runs, std::string& loaded) {
  int p[2];
  if (pipe(p) != 0) return {};
  std::vector<std::string> env;
  for (char** e = environ; *e; ++e) {
    const std::string_view kv(*e);
    if (kv.starts_with("OPENBLAS_CORETYPE=") || kv.starts_with("LD_LIBRARY_PATH=") ||
        kv.starts_with("OPENBLAS_NUM_THREADS=") || kv.starts_with("OMP_NUM_THREADS="))
      continue;
    env.emplace_back(kv);
  }
  const char* ld = std::getenv("LD_LIBRARY_PATH");
  env.push_back("LD_LIBRARY_PATH=" + dir + (ld && *ld ? std::string(":") + ld : std::string()));
  env.push_back("OPENBLAS_NUM_THREADS=" + std::to_string(threads));
  env.push_back("OMP_NUM_THREADS=" + std::to_string(threads));
  const std::vector<std::string> args = {
      "covar", "bench", "--sgemm-probe", std::to_string(n), std::to_string(threads), std::to_string(runs)};
  std::vector<char*> argv, envp;
  for (const auto& a : args) argv.push_back(const_cast<char*>(a.c_str()));
  argv.push_back(nullptr);
  for (const auto& e : env) envp.push_back(const_cast<char*>(e.c_str()));
  envp.push_back(nullptr);
  posix_spawn_file_actions_t fa;
  posix_spawn_file_actions_init(&fa);
  posix_spawn_file_actions_adddup2(&fa, p[1], STDOUT_FILENO);
  posix_spawn_file_actions_addclose(&fa, p[0]);
  pid_t pid = -1;
  const int rc = posix_spawn(&pid, "/proc/self/exe", &fa, nullptr, argv.data(), envp.data());
  posix_spawn_file_actions_destroy(&fa);
  close(p[1]);
  std::string out;
  char buf[4096];
  for (ssize_t r; rc == 0 && (r = read(p[0], buf, sizeof buf)) > 0;) out.append(buf, size_t(r));
  close(p[0]);
  if (rc != 0) return {};
  int status = 0;
  waitpid(pid, &status, 0);
  if (!WIFEXITED(status) || WEXITSTATUS(status) != 0) return {};
  // "library PATH" then one GFLOP/s figure per line
  std::vector<double> g;
  size_t at = 0;
  while (at < out.size()) {
    const size_t nl = out.find('\n', at);
    const std::string line = out.substr(at, nl == std::string::npos ? std::string::npos : nl - at);
    at = nl == std::string::npos ? out.size() : nl + 1;
    if (line.starts_with("library "))
      loaded = line.substr(8);
    else if (!line.empty())
      g.push_back(std::strtod(line.c_str(), nullptr));
  }
  return int(g.size()) == runs ? g : std::vector<double>{};
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v.size() % 2 ? v[v.size() / 2] : 0.5 * (v[v.size() / 2 - 1] + v[v.size() / 2]);
}

}  // namespace

const char* fma_isa() {
  return kLanes == 16 ? "AVX-512" : kLanes == 8 ? "AVX2+FMA" : "scalar";
}

std::vector<double> fma_peak_gflops(int threads, int runs) {
  constexpr long kIters = 2'000'000;  // ≈ 4 ms per thread at AVX-512 rates: short enough to run undisturbed
  std::vector<double> out;
  std::vector<float> sink(size_t(threads) * 16, 0.0f);  // a cache line per thread
  for (int r = 0; r <= runs; ++r) {                     // run 0 warms the clocks up
    std::vector<double> flops(size_t(threads), 0.0);
    const auto t0 = Clock::now();
    // One std::thread per share (not the pool, which might give one thread two shares).
    std::vector<std::thread> pool;
    for (int i = 1; i < threads; ++i)
      pool.emplace_back([&, i] { flops[size_t(i)] = fma_loop(kIters, &sink[size_t(i) * 16]); });
    flops[0] = fma_loop(kIters, &sink[0]);
    for (auto& t : pool) t.join();
    const double s = std::chrono::duration<double>(Clock::now() - t0).count();
    double total = 0;
    for (double f : flops) total += f;
    if (r > 0) out.push_back(total / s / 1e9);
  }
  volatile float keep = sink[0];
  (void)keep;
  return out;
}

LibrarySgemm library_sgemm_peak(int n, int threads, int runs) {
  LibrarySgemm best;
  std::vector<std::string> tried;
  for (const char* dir :
       {"/usr/lib/x86_64-linux-gnu/openblas-pthread", "/usr/lib/x86_64-linux-gnu/openblas-openmp",
        "/usr/lib/aarch64-linux-gnu/openblas-pthread", "/usr/lib/aarch64-linux-gnu/openblas-openmp"}) {
    if (!std::filesystem::exists(std::string(dir) + "/libopenblas.so.0")) continue;
    std::string loaded;
    std::vector<double> g = measure(dir, n, threads, runs, loaded);
    const std::string name = std::filesystem::path(dir).filename().string();
    if (!g.empty() && !loaded.starts_with(dir)) {  // another OpenBLAS came first: not this build's figure
      tried.push_back(fmt::format("{}: {} was loaded instead", name, loaded));
      continue;
    }
    tried.push_back(
        fmt::format("{} {}", name, g.empty() ? std::string("failed") : fmt::format("{:.4g} GFLOP/s", median(g))));
    if (!g.empty() && (best.gflops.empty() || median(g) > median(best.gflops))) {
      best.gflops = std::move(g);
      best.library = loaded;
    }
  }
  if (tried.empty())
    best.note = "no OpenBLAS installed (libopenblas0-pthread or libopenblas0-openmp; scripts/install-deps.sh --test)";
  else
    best.note = fmt::format("OPENBLAS_CORETYPE unset; tried {}", fmt::join(tried, ", "));
  return best;
}

int sgemm_probe(int n, int threads, int runs) {
  // The OpenBLAS this process loaded at start-up (covar links it through OpenCV's LAPACK).
  std::string lib;
  if (FILE* f = std::fopen("/proc/self/maps", "r")) {
    char line[4096];
    while (std::fgets(line, sizeof line, f))
      if (const char* p = std::strstr(line, "/libopenblas")) {
        const char* start = std::strchr(line, '/');
        lib.assign(start, std::strcspn(start, "\n"));
        (void)p;
        break;
      }
    std::fclose(f);
  }
  auto sgemm = reinterpret_cast<SgemmFn>(dlsym(RTLD_DEFAULT, "cblas_sgemm"));
  if (lib.empty() || !sgemm) {
    void* h = lib.empty() ? dlopen("libopenblas.so.0", RTLD_NOW | RTLD_GLOBAL) : nullptr;
    if (h) sgemm = reinterpret_cast<SgemmFn>(dlsym(h, "cblas_sgemm")), lib = "libopenblas.so.0";
  }
  if (!sgemm) return 2;
  if (auto set = reinterpret_cast<void (*)(int)>(dlsym(RTLD_DEFAULT, "openblas_set_num_threads"))) set(threads);
  std::vector<float> a(size_t(n) * n), b(a.size()), c(a.size());
  for (size_t i = 0; i < a.size(); ++i) a[i] = float(i % 17) * 0.01f, b[i] = float(i % 13) * 0.01f;
  auto once = [&] { sgemm(kRowMajor, kNoTrans, kNoTrans, n, n, n, 1.0f, a.data(), n, b.data(), n, 0.0f, c.data(), n); };
  once();
  std::printf("library %s\n", lib.c_str());
  for (int r = 0; r < runs; ++r) {
    const auto t0 = Clock::now();
    once();
    std::printf("%.6g\n", 2.0 * n * n * double(n) / std::chrono::duration<double>(Clock::now() - t0).count() / 1e9);
  }
  return std::fflush(stdout) == 0 ? 0 : 3;
}

}  // namespace covar::cli
