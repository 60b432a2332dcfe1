// Micro-benchmarks of the numerical core at the `bench` model's sizes (DESIGN §2: C=128,
// 4 heads, F=8, 32×32 pixels, p=4 → 64 tokens per frame, T=16, B=8), each against the machine's
// single-GEMM peak measured by the same harness. Arg = threads.
//
//   ./build/bench/bench_core --benchmark_repetitions=5 --benchmark_report_aggregates_only=true
#include <benchmark/benchmark.h>

#include <string>
#include <vector>

#include "core/parallel.h"
#include "core/rng.h"
#include "model/attention.h"
#include "model/gemm.h"
#include "model/layers.h"
#include "optim/adamw.h"

namespace covar {
namespace {

std::vector<float> randf(size_t n, uint64_t seed) {
  const CounterRng rng(seed, RngStream::kTest, 0, 0, 0);
  std::vector<float> v(n);
  for (size_t i = 0; i < n; ++i) v[i] = float(2 * rng.uniform(i) - 1);
  return v;
}

void report_flops(benchmark::State& state, double flops_per_iter) {
  state.counters["GFLOP/s"] =
      benchmark::Counter(flops_per_iter, benchmark::Counter::kIsIterationInvariantRate, benchmark::Counter::kIs1000);
}

// The peak: one large square SGEMM through Eigen directly (single product, Eigen's own
// blocking), and the same through covar's tiled gemm.
void BM_GemmPeakEigen(benchmark::State& state) {
  const int n = 1024;
  set_num_threads(1);
  Eigen::setNbThreads(1);
  MatR<float> A = MatR<float>::Random(n, n), B = MatR<float>::Random(n, n), C(n, n);
  for (auto _ : state) {
    C.noalias() = A * B;
    benchmark::DoNotOptimize(C.data());
  }
  report_flops(state, 2.0 * n * n * n);
}
BENCHMARK(BM_GemmPeakEigen)->Unit(benchmark::kMillisecond)->UseRealTime();

void BM_GemmCovar(benchmark::State& state) {
  const int n = int(state.range(1));
  set_num_threads(int(state.range(0)));
  const auto A = randf(size_t(n) * n, 1), B = randf(size_t(n) * n, 2);
  std::vector<float> C(size_t(n) * n);
  Workspace ws;
  for (auto _ : state) {
    gemm(false, false, n, n, n, A.data(), B.data(), C.data(), false, ws);
    benchmark::DoNotOptimize(C.data());
  }
  report_flops(state, 2.0 * n * n * n);
  set_num_threads(1);
}
BENCHMARK(BM_GemmCovar)->Args({1, 1024})->Args({2, 1024})->Unit(benchmark::kMillisecond)->UseRealTime();

// One AdamW step (clipping on) over the bench model's co-training parameters: 4.6 M floats in 64
// tensors. Arg = threads.
void BM_AdamWStep(benchmark::State& state) {
  set_num_threads(int(state.range(0)));
  std::vector<TensorEntry> entries;
  size_t size = 0;
  for (int t = 0; t < 64; ++t) {
    const size_t n = 71000 + 97 * size_t(t);
    entries.push_back({"t" + std::to_string(t), {int64_t(n)}, size, n});
    size += n;
  }
  OptimConfig c;
  c.grad_clip = 1.0;
  AdamW opt(c, entries, size);
  auto params = randf(size, 3);
  const auto grads = randf(size, 4);
  int64_t step = 0;
  for (auto _ : state) {
    const StepReport r = opt.step(params, grads, 1e-4, step++);
    benchmark::DoNotOptimize(r.grad_norm);
  }
  state.counters["GB/s"] = benchmark::Counter(double(size) * 4 * 7, benchmark::Counter::kIsIterationInvariantRate,
                                              benchmark::Counter::kIs1000);
  set_num_threads(1);
}
BENCHMARK(BM_AdamWStep)->Arg(1)->Arg(2)->Unit(benchmark::kMillisecond)->UseRealTime();

// Linear layers of a bench block: rows = B·F·S = 8·8·64 = 4096 tokens.
// {threads, in, out}: qkv 128→384, MLP up 128→512, MLP down 512→128. Forward + backward.
void BM_LinearBench(benchmark::State& state) {
  set_num_threads(int(state.range(0)));
  const int in = int(state.range(1)), out = int(state.range(2));
  const int64_t rows = 4096;
  ParamArena<float> a;
  Linear<float> lin;
  lin.init(a, "fc", in, out);
  a.allocate();
  const auto x = randf(rows * in, 3), dy = randf(rows * out, 4);
  std::vector<float> y(rows * out), dx(rows * in);
  for (auto _ : state) {
    lin.forward(x.data(), y.data(), rows);
    lin.backward(x.data(), dy.data(), dx.data(), rows);
    benchmark::DoNotOptimize(dx.data());
  }
  report_flops(state, 3 * 2.0 * rows * in * out);
  set_num_threads(1);
}
BENCHMARK(BM_LinearBench)
    ->Args({1, 128, 384})
    ->Args({2, 128, 384})
    ->Args({1, 128, 512})
    ->Args({2, 128, 512})
    ->Args({1, 512, 128})
    ->Args({2, 512, 128})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();

// The bench model's attention shapes for B samples, heads 4 × D 32 (C 128): kind 0 spatial (B·8
// groups of 64 tokens), 1 temporal (B·64 groups of 8 strided tokens), 2 joint bridge attention
// (B groups of 512 video + 16 action tokens). Sets rows (the tokens) and the benchmark's label.
constexpr int kBenchHeads = 4, kBenchHeadDim = 32, kBenchWidth = kBenchHeads * kBenchHeadDim;
SdpaShape bench_attention(int kind, int B, int64_t& rows, benchmark::State& state) {
  const int F = 8, S = 64;
  SdpaShape s;
  rows = int64_t(B) * F * S;
  if (kind == 0) {
    s.q = s.kv = TokenGroups{B * F, 1, S, 0, 1, S};
    state.SetLabel("spatial");
  } else if (kind == 1) {
    s.q = s.kv = TokenGroups{B, S, F * S, 1, S, F};
    state.SetLabel("temporal");
  } else {
    s.q = s.kv = TokenGroups::contiguous(B, F * S + 16);
    rows = int64_t(B) * (F * S + 16);
    state.SetLabel("joint");
  }
  s.heads = kBenchHeads;
  s.head_dim = kBenchHeadDim;
  s.ldq = s.ldk = s.ldv = s.ldo = kBenchWidth;
  return s;
}

// SDPA forward + backward at bench sizes (B = 8). Arg {threads, kind}.
void BM_AttentionBench(benchmark::State& state) {
  set_num_threads(int(state.range(0)));
  int64_t rows = 0;
  const SdpaShape s = bench_attention(int(state.range(1)), 8, rows, state);
  const int D = kBenchHeadDim, heads = kBenchHeads, C = kBenchWidth;
  const auto q = randf(rows * C, 5), k = randf(rows * C, 6), v = randf(rows * C, 7), dout = randf(rows * C, 8);
  std::vector<float> o(rows * C), dq(rows * C), dk(rows * C), dv(rows * C);
  Buf<float> probs;
  Workspace ws;
  for (auto _ : state) {
    sdpa_forward(s, q.data(), k.data(), v.data(), nullptr, o.data(), &probs, ws);
    sdpa_backward(s, q.data(), k.data(), v.data(), probs, dout.data(), dq.data(), dk.data(), dv.data(), ws);
    benchmark::DoNotOptimize(dq.data());
  }
  const double per_group_head = double(s.q.len) * s.kv.len * D;
  report_flops(state, (4.0 + 8.0) * per_group_head * heads * s.q.groups());
  set_num_threads(1);
}
BENCHMARK(BM_AttentionBench)
    ->Args({1, 0})
    ->Args({2, 0})
    ->Args({1, 1})
    ->Args({2, 1})
    ->Args({1, 2})
    ->Args({2, 2})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();

// SDPA forward-only (sampling: no probabilities kept) at B = 1, one thread. Arg {kind}.
void BM_AttentionSampling(benchmark::State& state) {
  int64_t rows = 0;
  const SdpaShape s = bench_attention(int(state.range(0)), 1, rows, state);
  const int D = kBenchHeadDim, heads = kBenchHeads, C = kBenchWidth;
  const auto q = randf(rows * C, 5), k = randf(rows * C, 6), v = randf(rows * C, 7);
  std::vector<float> o(rows * C);
  Workspace ws;
  for (auto _ : state) {
    sdpa_forward<float>(s, q.data(), k.data(), v.data(), nullptr, o.data(), nullptr, ws);
    benchmark::DoNotOptimize(o.data());
  }
  report_flops(state, 4.0 * double(s.q.len) * s.kv.len * D * heads * s.q.groups());
}
BENCHMARK(BM_AttentionSampling)->Arg(0)->Arg(1)->Arg(2)->Unit(benchmark::kMicrosecond)->UseRealTime();

// The norms' forward at sampling's shapes, one thread: the qk RMSNorm over rows of a head (joint
// attention, 528 tokens × 4 heads × D 32) and the LayerNorm over the hidden width (528 × 128).
void BM_NormSampling(benchmark::State& state) {
  const bool rms = state.range(0) == 0;
  const int64_t rows = rms ? 528 * 4 : 528;
  const int dim = rms ? 32 : 128;
  ParamArena<float> a;
  RMSNorm<float> rn;
  LayerNorm<float> ln;
  rn.init(a, "rms", dim);
  ln.init(a, "ln", dim, false);
  a.allocate();
  std::fill(a.params().begin(), a.params().end(), 1.0f);
  const auto x = randf(rows * dim, 9);
  std::vector<float> y(x.size()), m(rows), s(rows);
  for (auto _ : state) {
    if (rms)
      rn.forward(x.data(), y.data(), s.data(), rows);
    else
      ln.forward(x.data(), y.data(), m.data(), s.data(), rows);
    benchmark::DoNotOptimize(y.data());
  }
  state.SetLabel(rms ? "rmsnorm 2112x32" : "layernorm 528x128");
}
BENCHMARK(BM_NormSampling)->Arg(0)->Arg(1)->Unit(benchmark::kMicrosecond)->UseRealTime();

}  // namespace
}  // namespace covar

BENCHMARK_MAIN();
