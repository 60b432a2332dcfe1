// A tiny training program for the exact-resume test: an MLP regression (4 -> 16 tanh -> 1) on
// a ParamArena with a data stream that is a pure function of (seed, step, sample) through
// CounterRng. It uses everything a real run checkpoints: AdamW with groups (an LR multiplier
// and a freeze-until), a warmup+cosine schedule, clipping, EMA, a non-finite step at step 7.
//
//   toy_train RUN_DIR TOTAL_STEPS STOP_AT fresh|resume LOSSES_FILE
//
// Appends "step loss grad_norm lr" (hex floats: exact) per step to LOSSES_FILE and saves a
// checkpoint every 10 steps and at STOP_AT. Exit 1 with one line on a covar::Error.
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <string>

#include "checkpoints/checkpoint.h"
#include "checkpoints/weights_hash.h"
#include "core/config.h"
#include "core/error.h"
#include "core/log.h"
#include "core/rng.h"
#include "optim/adamw.h"
#include "optim/ema.h"
#include "optim/schedule.h"

namespace {

using namespace covar;
constexpr uint64_t kSeed = 1234;
constexpr int kIn = 4, kHidden = 16, kBatch = 8;

struct Toy {
  Toy() {
    w1 = arena.add("net.0.weight", {kHidden, kIn});
    b1 = arena.add("net.0.bias", {kHidden});
    w2 = arena.add("net.2.weight", {1, kHidden});
    b2 = arena.add("net.2.bias", {1});
    arena.allocate();
    const CounterRng init(kSeed, RngStream::kInit, 0, 0, 0);
    for (size_t i = 0; i < arena.size(); ++i) arena.params()[i] = static_cast<float>(0.5 * init.normal(i));
  }
  // Mean squared error over one batch; accumulates gradients.
  double forward_backward(int64_t step) {
    double loss = 0;
    float* W1 = arena.param(w1);
    float* B1 = arena.param(b1);
    float* W2 = arena.param(w2);
    float* B2 = arena.param(b2);
    float* gW1 = arena.grad(w1);
    float* gB1 = arena.grad(b1);
    float* gW2 = arena.grad(w2);
    float* gB2 = arena.grad(b2);
    for (int s = 0; s < kBatch; ++s) {
      const CounterRng r(kSeed, RngStream::kTest, 0, static_cast<uint64_t>(step), static_cast<uint64_t>(s));
      float x[kIn], h[kHidden];
      for (int i = 0; i < kIn; ++i) x[i] = static_cast<float>(r.normal(i));
      const float y = std::sin(x[0]) + 0.5f * x[1] * x[2] - x[3];
      float out = B2[0];
      for (int j = 0; j < kHidden; ++j) {
        float a = B1[j];
        for (int i = 0; i < kIn; ++i) a += W1[j * kIn + i] * x[i];
        h[j] = std::tanh(a);
        out += W2[j] * h[j];
      }
      const float d = out - y;
      loss += static_cast<double>(d) * d / kBatch;
      const float go = 2.0f * d / kBatch;  // (1)
      gB2[0] += go;
      for (int j = 0; j < kHidden; ++j) {
        gW2[j] += go * h[j];
        const float ga = go * W2[j] * (1.0f - h[j] * h[j]);
        gB1[j] += ga;
        for (int i = 0; i < kIn; ++i) gW1[j * kIn + i] += ga * x[i];
      }
    }
    return loss;
  }
  ParamArena<float> arena;
  int w1, b1, w2, b2;
};

int run(int argc, char** argv) {
  if (argc != 6) fail("usage: toy_train RUN_DIR TOTAL_STEPS STOP_AT fresh|resume LOSSES_FILE");
  const std::filesystem::path run_dir = argv[1];
  const int64_t total = std::atoll(argv[2]), stop = std::atoll(argv[3]);
  const bool resume = std::string(argv[4]) == "resume";

  Toy toy;
  OptimConfig oc;
  oc.lr = 3e-2, oc.weight_decay = 0.01, oc.grad_clip = 1.0;
  oc.groups = {{.pattern = "net.0.*", .lr_mult = 0.5}, {.pattern = "net.2.bias", .frozen_until_step = 5}};
  AdamW opt(oc, toy.arena);
  Ema ema(EmaConfig{.decay = 0.9, .start_step = 3}, toy.arena.params());
  const ScheduleConfig sched{
      .kind = covar::ScheduleKind::kWarmupCosine, .warmup_steps = 5, .total_steps = total, .final_frac = 0.1};
  CheckpointManager mgr(run_dir / "checkpoints", CheckpointConfig{.keep_last = 2});

  int64_t start = 0;
  if (resume) {
    const TrainState st = load_checkpoint(resolve_checkpoint(run_dir), {&toy.arena, &ema, &opt});
    start = st.step;
    if (st.data_cursor.value("next_step", -1) != start) fail("data cursor does not match the step");
  } else {
    ensure_fresh_start(run_dir);
  }
  std::FILE* log = std::fopen(argv[5], "a");
  if (!log) fail("{}: cannot open", argv[5]);
  double loss = 0;
  for (int64_t step = start; step < stop; ++step) {
    toy.arena.zero_grad();
    loss = toy.forward_backward(step);
    if (step == 7) toy.arena.grad(toy.w2)[3] = NAN;  // a poisoned batch: the step is skipped
    const double lr = oc.lr * lr_factor(sched, step);
    const StepReport r = opt.step(toy.arena, lr, step);
    if (r.applied) ema.update(toy.arena.params(), step + 1, step + 1);
    std::fprintf(log, "%lld %a %a %a\n", static_cast<long long>(step + 1), loss, r.grad_norm, lr);
    const int64_t done = step + 1;
    if (done % 10 == 0 || done == stop) {
      TrainState st;
      st.step = done, st.stage = "toy", st.stage_step = done, st.seed = kSeed;
      st.data_cursor = {{"next_step", done}};
      st.schedule = {{"kind", covar::kind_name(sched.kind, covar::kScheduleKindNames)}, {"lr", lr}};
      st.skipped_steps = opt.skipped_steps();
      st.metrics = {{"loss", loss}};
      mgr.save(toy.arena, &ema, &opt, st);
    }
  }
  std::fclose(log);
  std::printf("weights_hash: %016llx\nema_hash: %016llx\nskipped: %lld\n",
              static_cast<unsigned long long>(weights_hash(toy.arena)),
              static_cast<unsigned long long>(weights_hash(toy.arena.entries(), ema.weights())),
              static_cast<long long>(opt.skipped_steps()));
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  covar::init_logging("toy_train", "");  // warnings to stderr; stdout carries the result
  try {
    return run(argc, argv);
  } catch (const covar::Error& e) {
    std::fprintf(stderr, "toy_train: %s\n", e.what());
    return 1;
  }
}
