#include "apps/peaks.h"

#include <dlfcn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <chrono>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <thread>
#include <cmath>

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
#if defined(__AVX512F__)
constexpr int kLanes = 16;
double fma_loop(long iters, float* sink) {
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
double fma_loop(long iters, float* sink) {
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
double fma_loop(long iters, float* sink) {
  std::array<float, kChains> acc;
  for (int c = 0; c < kChains; ++c) acc[c] = 0.001f * float(c);
  for (long i = 0; i < iters; ++i)
    for (int c = 0; c < kChains; ++c) acc[c] = std::fma(acc[c], 0.999999f, 1e-7f);
  for (float x : acc) *sink += x;
  return 2.0 * kLanes * kChains * double(iters);
}
#endif

// The library's calls, as the CBLAS interface declares them.
using SgemmFn = void (*)(int order, int ta, int tb, int m, int n, int k, float alpha, const float* a, int lda,
                         const float* b, int ldb, float beta, float* c, int ldc);
using SetThreadsFn = void (*)(int);
constexpr int kRowMajor = 101, kNoTrans = 111;

// In a child: loads `so`, runs the SGEMMs and writes the GFLOP/s figures to `fd`.
[[noreturn]] void measure_in_child(const std::string& so, int n, int threads, int runs, int fd) {
  unsetenv("OPENBLAS_CORETYPE");  // the kernel for this CPU
  const std::string t = std::to_string(threads);
  setenv("OPENBLAS_NUM_THREADS", t.c_str(), 1);
  setenv("OMP_NUM_THREADS", t.c_str(), 1);
  void* h = dlopen(so.c_str(), RTLD_NOW | RTLD_LOCAL);
  auto sgemm = h ? reinterpret_cast<SgemmFn>(dlsym(h, "cblas_sgemm")) : nullptr;
  if (!sgemm) _exit(2);
  if (auto set = reinterpret_cast<SetThreadsFn>(dlsym(h, "openblas_set_num_threads"))) set(threads);
  std::vector<float> a(size_t(n) * n), b(a.size()), c(a.size());
  for (size_t i = 0; i < a.size(); ++i) a[i] = float(i % 17) * 0.01f, b[i] = float(i % 13) * 0.01f;
  auto once = [&] { sgemm(kRowMajor, kNoTrans, kNoTrans, n, n, n, 1.0f, a.data(), n, b.data(), n, 0.0f, c.data(), n); };
  once();
  std::vector<double> g;
  for (int r = 0; r < runs; ++r) {
    const auto t0 = Clock::now();
    once();
    g.push_back(2.0 * n * n * double(n) / std::chrono::duration<double>(Clock::now() - t0).count() / 1e9);
  }
  const ssize_t bytes = ssize_t(g.size() * sizeof(double));
  _exit(write(fd, g.data(), size_t(bytes)) == bytes ? 0 : 3);
}

std::vector<double> measure(const std::string& so, int n, int threads, int runs) {
  int p[2];
  if (pipe(p) != 0) return {};
  const pid_t pid = fork();
  if (pid < 0) {
    close(p[0]), close(p[1]);
    return {};
  }
  if (pid == 0) {
    close(p[0]);
    measure_in_child(so, n, threads, runs, p[1]);
  }
  close(p[1]);
  std::vector<double> g(static_cast<size_t>(runs));
  size_t got = 0;
  const size_t want = g.size() * sizeof(double);
  while (got < want) {
    const ssize_t r = read(p[0], reinterpret_cast<char*>(g.data()) + got, want - got);
    if (r <= 0) break;
    got += size_t(r);
  }
  close(p[0]);
  int status = 0;
  waitpid(pid, &status, 0);
  if (got != want || !WIFEXITED(status) || WEXITSTATUS(status) != 0) return {};
  return g;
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
  constexpr long kIters = 20'000'000;  // ≈ 0.1 s per thread at AVX-512 rates
  std::vector<double> out;
  std::vector<float> sink(size_t(threads) * 16, 0.0f);  // a cache line per thread
  for (int r = 0; r <= runs; ++r) {  // run 0 warms the clocks up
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
  for (const char* dir : {"/usr/lib/x86_64-linux-gnu/openblas-pthread", "/usr/lib/x86_64-linux-gnu/openblas-openmp",
                          "/usr/lib/aarch64-linux-gnu/openblas-pthread", "/usr/lib/aarch64-linux-gnu/openblas-openmp"}) {
    const std::string so = std::string(dir) + "/libopenblas.so.0";
    if (!std::filesystem::exists(so)) continue;
    std::vector<double> g = measure(so, n, threads, runs);
    tried.push_back(fmt::format("{} {}", std::filesystem::path(dir).filename().string(),
                                g.empty() ? std::string("failed") : fmt::format("{:.4g} GFLOP/s", median(g))));
    if (!g.empty() && (best.gflops.empty() || median(g) > median(best.gflops))) {
      best.gflops = std::move(g);
      best.library = so;
    }
  }
  if (tried.empty())
    best.note = "no OpenBLAS installed (libopenblas0-pthread or libopenblas0-openmp; scripts/install-deps.sh --test)";
  else
    best.note = fmt::format("OPENBLAS_CORETYPE unset; tried {}", fmt::join(tried, ", "));
  return best;
}

}  // namespace covar::cli
