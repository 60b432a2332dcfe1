// The `bench` model (configs/model/bench.toml) end to end: a training step's forward + backward
// at B=8 and 30-step sampling at B=1, on 1 and 2 threads. GFLOP/s use `covar plan`'s count.
//
//   ./build/bench/bench_model --benchmark_repetitions=5 --benchmark_report_aggregates_only=true
#include <benchmark/benchmark.h>
#include <sys/resource.h>

#include "core/parallel.h"
#include "core/rng.h"
#include "model/flow.h"
#include "model/plan.h"
#include "model/synthetic.h"
#include "trainer/run_config.h"

#ifndef COVAR_SOURCE_DIR
#define COVAR_SOURCE_DIR "."
#endif

namespace covar {
namespace {

long minor_faults() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return u.ru_minflt;
}

const ModelConfig& bench_config() {
  static const ModelConfig cfg = load_run_config(COVAR_SOURCE_DIR "/configs/model/bench.toml", {}, false).model;
  return cfg;
}

void BM_TrainStep(benchmark::State& state) {
  tune_allocator();
  set_num_threads(int(state.range(0)));
  const ModelConfig& m = bench_config();
  const int B = 8;
  CovarModel<float> model(m);
  model.init_parameters(1);
  SyntheticBatch in(m, B);
  FlowConfig flow;
  uint64_t step = 0;
  for (int warm = 0; warm < 2; ++warm) {  // first touch of every activation buffer
    model.arena().zero_grad();
    flow_train_shard(model, flow, in.samples, B, 1, 1, step++);
  }
  const long f0 = minor_faults();
  for (auto _ : state) {
    model.arena().zero_grad();
    flow_train_shard(model, flow, in.samples, B, 1, 1, step++);
  }
  state.counters["faults/step"] = double(minor_faults() - f0) / double(state.iterations());
  const double flops = plan_model(m, nullptr).train_flops_per_sample * B;
  state.counters["samples/s"] = benchmark::Counter(B, benchmark::Counter::kIsIterationInvariantRate);
  state.counters["GFLOP/s"] = benchmark::Counter(flops / 1e9, benchmark::Counter::kIsIterationInvariantRate);
  set_num_threads(1);
}
BENCHMARK(BM_TrainStep)->Arg(1)->Arg(2)->Unit(benchmark::kMillisecond)->UseRealTime()->MinTime(3.0);

void BM_Sample30(benchmark::State& state) {
  tune_allocator();
  set_num_threads(int(state.range(0)));
  const ModelConfig& m = bench_config();
  CovarModel<float> model(m);
  model.init_parameters(1);
  const SyntheticBatch in(m, 1);
  FlowConfig flow;
  SampleConfig sc;
  sc.steps = 30;
  const SampleRequest req = in.request(1);
  benchmark::DoNotOptimize(flow_sample(model, flow, sc, {req}));  // warm-up
  for (auto _ : state) benchmark::DoNotOptimize(flow_sample(model, flow, sc, {req}));
  set_num_threads(1);
}
BENCHMARK(BM_Sample30)->Arg(1)->Arg(2)->Unit(benchmark::kMillisecond)->UseRealTime()->MinTime(2.0);

}  // namespace
}  // namespace covar

BENCHMARK_MAIN();
