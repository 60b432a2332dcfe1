// AdamW, groups, clipping, EMA and schedules against hand-computed values and definitions.
#include <gtest/gtest.h>

#include <toml++/toml.h>
#include <cmath>
#include <cstring>
#include <limits>

#include "core/config.h"
#include "core/error.h"
#include "core/parallel.h"
#include "optim/adamw.h"
#include "optim/ema.h"
#include "optim/glob.h"
#include "optim/schedule.h"

namespace covar {
namespace {

ParamArena<float> one_param(float value) {
  ParamArena<float> a;
  a.add("w", {1});
  a.allocate();
  a.params()[0] = value;
  return a;
}

TEST(Glob, MatchesWholeNames) {
  EXPECT_TRUE(glob_match("video.*", "video.blocks.3.attn.qkv.weight"));
  EXPECT_TRUE(glob_match("*.bias", "action.head.bias"));
  EXPECT_TRUE(glob_match("video.blocks.?.mlp.*", "video.blocks.3.mlp.fc1.weight"));
  EXPECT_FALSE(glob_match("video.blocks.?.mlp.*", "video.blocks.12.mlp.fc1.weight"));
  EXPECT_FALSE(glob_match("video", "video.x"));
  EXPECT_FALSE(glob_match("*.bias", "bias.weight"));
  EXPECT_TRUE(glob_match("*", ""));
  EXPECT_TRUE(glob_match("a*b*c", "aXXbYYbc"));
}

TEST(AdamW, MatchesHandComputedSteps) {
  // p0 = 1, lr 0.1, betas (0.9, 0.999), eps 1e-8, wd 0.01, grads 0.5, -1, 0.25. By hand:
  //   t=1: p = 0.999 - 0.1 * 0.5 / (0.5 + 1e-8)                          = 0.899000002
  //   t=2: m = -0.055, v = 0.00124975, m^ = -0.055/0.19, v^ = v/0.001999  -> 0.93471135424
  //   t=3: m = -0.0245, v = 0.00131100025                                -> 0.94744570898
  auto a = one_param(1.0f);
  OptimConfig c;
  c.lr = 0.1, c.weight_decay = 0.01, c.eps = 1e-8;
  AdamW opt(c, a);
  const float grads[] = {0.5f, -1.0f, 0.25f};
  const double want_p[] = {0.899000002, 0.9347113542385653, 0.9474457089827375};
  const double want_m[] = {0.05, -0.055, -0.0245};
  const double want_v[] = {0.00025, 0.00124975, 0.00131100025};
  for (int t = 0; t < 3; ++t) {
    a.grads()[0] = grads[t];
    const StepReport r = opt.step(a, c.lr, t);
    EXPECT_TRUE(r.applied);
    EXPECT_NEAR(a.params()[0], want_p[t], 1e-6) << "t=" << t + 1;
    EXPECT_NEAR(opt.exp_avg()[0], want_m[t], 1e-8);
    EXPECT_NEAR(opt.exp_avg_sq()[0], want_v[t], 1e-10);
    EXPECT_EQ(opt.tensor_steps()[0], t + 1);
  }
}

TEST(AdamW, EpsAndDecoupledWeightDecay) {
  // Zero gradient: Adam's term is 0, so only the decoupled decay acts: p *= 1 - lr * wd.
  auto a = one_param(2.0f);
  OptimConfig c;
  c.lr = 0.5, c.weight_decay = 0.1;
  AdamW opt(c, a);
  opt.step(a, c.lr, 0);
  EXPECT_FLOAT_EQ(a.params()[0], 2.0f * (1.0f - 0.05f));
  // Large eps: update = lr * m^ / (sqrt(v^) + eps) = 0.1 * 1 / (1 + 1) with g = 1.
  auto b = one_param(0.0f);
  OptimConfig d;
  d.lr = 0.1, d.weight_decay = 0.0, d.eps = 1.0;
  AdamW o2(d, b);
  b.grads()[0] = 1.0f;
  o2.step(b, d.lr, 0);
  EXPECT_NEAR(b.params()[0], -0.05, 1e-7);
}

ParamArena<float> three_tensors() {
  ParamArena<float> a;
  a.add("video.a", {2});
  a.add("video.b.bias", {2});
  a.add("action.w", {2});
  a.allocate();
  for (auto& p : a.params()) p = 1.0f;
  for (auto& g : a.grads()) g = 1.0f;
  return a;
}

TEST(AdamW, GroupsFirstMatchWinsWithFreezingAndMultipliers) {
  auto a = three_tensors();
  OptimConfig c;
  c.lr = 0.01, c.weight_decay = 0.0;
  c.groups = {{.pattern = "*.bias", .lr_mult = 2.0},
              {.pattern = "video.*", .lr_mult = 0.5, .frozen_until_step = 2},
              {.pattern = "action.*", .frozen = true}};
  AdamW opt(c, a);
  EXPECT_EQ(opt.group_of(0), 1);
  EXPECT_EQ(opt.group_of(1), 0);  // video.b.bias: "*.bias" comes first
  EXPECT_EQ(opt.group_of(2), 2);
  const float* va = a.param(0);
  const float* vb = a.param(1);
  const float* aw = a.param(2);
  // With a constant gradient every Adam step moves by lr * lr_mult (bias-corrected m^/sqrt(v^) =
  // 1).
  for (int64_t s = 0; s < 4; ++s) opt.step(a, c.lr, s);
  EXPECT_NEAR(vb[0], 1.0 - 4 * 0.02, 1e-6);
  EXPECT_NEAR(va[0], 1.0 - 2 * 0.005, 1e-6);  // frozen at steps 0 and 1
  EXPECT_EQ(aw[0], 1.0f);
  EXPECT_EQ(opt.tensor_steps()[0], 2);  // its own count for bias correction
  EXPECT_EQ(opt.tensor_steps()[2], 0);
  EXPECT_EQ(opt.describe().size(), 4u);
}

TEST(AdamW, GlobalNormClippingByDefinition) {
  ParamArena<float> a;
  a.add("x", {2});
  a.add("frozen", {1});
  a.allocate();
  a.grads()[0] = 3.0f, a.grads()[1] = 4.0f;
  a.grads()[a.entry(1).offset] = 100.0f;  // frozen: not part of the norm
  OptimConfig c;
  c.lr = 0.1, c.weight_decay = 0.0, c.eps = 1.0, c.grad_clip = 1.0;
  c.groups = {{.pattern = "frozen", .frozen = true}};
  AdamW opt(c, a);
  const StepReport r = opt.step(a, c.lr, 0);
  EXPECT_DOUBLE_EQ(r.grad_norm, 5.0);
  EXPECT_DOUBLE_EQ(r.clip_scale, 1.0 / (5.0 + 1e-6));
  // Same as an unclipped step on the scaled gradient (eps = 1 makes Adam scale-sensitive).
  ParamArena<float> b;
  b.add("x", {2});
  b.allocate();
  b.grads()[0] = static_cast<float>(3.0 * r.clip_scale), b.grads()[1] = static_cast<float>(4.0 * r.clip_scale);
  OptimConfig d = c;
  d.grad_clip = 0, d.groups.clear();
  AdamW ob(d, b);
  const StepReport rb = ob.step(b, d.lr, 0);
  EXPECT_DOUBLE_EQ(rb.clip_scale, 1.0);
  EXPECT_NEAR(a.params()[0], b.params()[0], 1e-7);
  EXPECT_NEAR(a.params()[1], b.params()[1], 1e-7);
  // Below the threshold nothing is scaled.
  a.grads()[0] = 0.3f, a.grads()[1] = 0.4f;
  EXPECT_DOUBLE_EQ(opt.step(a, c.lr, 1).clip_scale, 1.0);
}

TEST(AdamW, NonFiniteGradientSkipsTheStep) {
  auto a = three_tensors();
  OptimConfig c;
  AdamW opt(c, a);
  opt.step(a, c.lr, 0);
  const std::vector<float> p(a.params().begin(), a.params().end());
  const std::vector<float> m(opt.exp_avg().begin(), opt.exp_avg().end());
  for (float bad : {std::numeric_limits<float>::quiet_NaN(), std::numeric_limits<float>::infinity()}) {
    a.grad(1)[1] = bad;
    const StepReport r = opt.step(a, c.lr, 1);
    EXPECT_FALSE(r.applied);
    EXPECT_FALSE(std::isfinite(r.grad_norm));
    EXPECT_EQ(std::vector<float>(a.params().begin(), a.params().end()), p);
    EXPECT_EQ(std::vector<float>(opt.exp_avg().begin(), opt.exp_avg().end()), m);
  }
  EXPECT_EQ(opt.skipped_steps(), 2);
  EXPECT_EQ(opt.tensor_steps()[0], 1);
}

TEST(AdamW, NonFiniteUpdateIsRolledBack) {
  // The second tensor overflows to +Inf; the first was already updated and must be restored.
  ParamArena<float> a;
  a.add("a", {2});
  a.add("b", {1});
  a.allocate();
  a.params()[0] = 1.0f, a.params()[1] = -2.0f;
  a.params()[a.entries()[1].offset] = 3.4e38f;
  OptimConfig c;
  c.weight_decay = 0.0;
  AdamW opt(c, a);
  std::fill(a.grads().begin(), a.grads().end(), -1.0f);
  const std::vector<float> p(a.params().begin(), a.params().end());
  const StepReport r = opt.step(a, 1e37, 0);
  EXPECT_FALSE(r.applied);
  EXPECT_TRUE(r.nonfinite_update);
  EXPECT_TRUE(std::isfinite(r.grad_norm));
  EXPECT_EQ(std::vector<float>(a.params().begin(), a.params().end()), p);
  for (float m : opt.exp_avg()) EXPECT_EQ(m, 0.0f);
  for (float v : opt.exp_avg_sq()) EXPECT_EQ(v, 0.0f);
  EXPECT_EQ(opt.tensor_steps(), std::vector<int64_t>({0, 0}));
  EXPECT_EQ(opt.skipped_steps(), 1);
  EXPECT_TRUE(opt.step(a, 1e-3, 0).applied);  // a sane LR afterwards updates as usual
}

// The update runs in pieces of 65536 elements on the thread pool and is committed from scratch
// buffers (by swapping the moments when every tensor trains): the result is, bit for bit, PyTorch's
// formula evaluated in double one element after another, for 1 and 2 threads, with and without a
// frozen group, over steps with and without clipping.
TEST(AdamW, PiecewiseParallelUpdateIsTheSerialFormulaBitForBit) {
  for (const bool with_frozen : {false, true}) {
    OptimConfig c;
    c.grad_clip = 50.0;
    c.weight_decay = 0.01;
    if (with_frozen) c.groups = {{.pattern = "action.*", .frozen = true}};
    std::vector<std::vector<float>> results;
    for (const int threads : {1, 2}) {
      set_num_threads(threads);
      ParamArena<float> a;
      a.add("video.w", {300001});  // several pieces, a ragged last one
      a.add("action.w", {70000});
      a.add("head.b", {3});
      a.allocate();
      for (size_t i = 0; i < a.size(); ++i) a.params()[i] = float(std::sin(0.001 * double(i)));
      AdamW opt(c, a);
      // The reference: the formula, serially, on copies.
      std::vector<float> p(a.params().begin(), a.params().end()), m(a.size(), 0.0f), v(a.size(), 0.0f);
      for (int64_t step = 0; step < 3; ++step) {
        for (size_t i = 0; i < a.size(); ++i) a.grads()[i] = float(std::cos(0.37 * double(i) + double(step)) * 0.3);
        const double lr = 1e-3 * double(step + 1);
        const StepReport r = opt.step(a, lr, step);
        ASSERT_TRUE(r.applied);
        EXPECT_LT(r.clip_scale, 1.0);  // the norm (~130) is above grad_clip: clipping is exercised
        for (size_t e = 0; e < a.entries().size(); ++e) {
          if (with_frozen && e == 1) continue;
          const double t = double(step + 1), b1 = c.beta1, b2 = c.beta2;
          const double step_size = lr / (1.0 - std::pow(b1, t)), inv = 1.0 / std::sqrt(1.0 - std::pow(b2, t));
          const double decay = 1.0 - lr * c.weight_decay;
          for (size_t j = a.entries()[e].offset; j < a.entries()[e].offset + a.entries()[e].numel; ++j) {
            const double gj = double(a.grads()[j]) * r.clip_scale;
            const double mj = b1 * m[j] + (1.0 - b1) * gj, vj = b2 * v[j] + (1.0 - b2) * gj * gj;
            m[j] = float(mj), v[j] = float(vj);
            p[j] = float(double(p[j]) * decay - step_size * mj / (std::sqrt(vj) * inv + c.eps));
          }
        }
        ASSERT_EQ(std::memcmp(p.data(), a.params().data(), p.size() * 4), 0) << threads << " threads, step " << step;
        ASSERT_EQ(std::memcmp(m.data(), opt.exp_avg().data(), m.size() * 4), 0) << threads << " threads";
        ASSERT_EQ(std::memcmp(v.data(), opt.exp_avg_sq().data(), v.size() * 4), 0) << threads << " threads";
      }
      if (with_frozen) {
        EXPECT_EQ(opt.tensor_steps(), std::vector<int64_t>({3, 0, 3}));
      }
      results.emplace_back(a.params().begin(), a.params().end());
    }
    set_num_threads(1);
    EXPECT_EQ(results[0], results[1]);
  }
}

// A sink of its own buffer (or none: the optimizer's scratch) that records what ready() said.
struct RecordingSink final : UpdateSink {
  std::vector<float> buf;
  size_t band_floats = 0;
  std::vector<size_t> ends;
  std::vector<float> seen;  // what updated[0, end) held at each ready(), range by range
  std::span<float> destination() override { return buf; }
  size_t band() const override { return band_floats; }
  void ready(std::span<const float> updated, size_t end) override {
    const size_t from = ends.empty() ? 0 : ends.back();
    seen.insert(seen.end(), updated.begin() + ptrdiff_t(from), updated.begin() + ptrdiff_t(end));
    ends.push_back(end);
  }
};

// With a sink (the next parameter publication, docs/training.md "Publishing while the optimizer
// runs"), the update is the same bits; the sink hears of the whole vector in order, in bands, each
// range final when it hears of it, frozen tensors and padding included; a skipped step leaves the
// weights and moments as they were whatever the sink was given.
TEST(AdamW, SinkHearsTheUpdatedVectorBandByBandAndChangesNoBit) {
  for (const bool own_buffer : {false, true}) {
    OptimConfig c;
    c.grad_clip = 50.0;
    c.groups = {{.pattern = "action.*", .frozen = true}};
    auto make = [] {
      ParamArena<float> a;
      a.add("video.w", {300001});
      a.add("action.w", {70001});  // frozen; the padding after it is copied too
      a.add("head.b", {3});
      a.allocate();
      for (size_t i = 0; i < a.size(); ++i) a.params()[i] = float(std::sin(0.001 * double(i)));
      return a;
    };
    ParamArena<float> a = make(), b = make();
    AdamW with(c, a), without(c, b);
    set_num_threads(2);
    for (int64_t step = 0; step < 3; ++step) {
      for (size_t i = 0; i < a.size(); ++i) a.grads()[i] = b.grads()[i] = float(std::cos(0.37 * double(i)) * 0.3);
      RecordingSink sink;
      sink.band_floats = 100000;
      if (own_buffer) sink.buf.assign(a.size(), -7.0f);
      ASSERT_TRUE(with.step(a.params(), a.grads(), 1e-3, step, &sink).applied);
      ASSERT_TRUE(without.step(b, 1e-3, step).applied);
      ASSERT_EQ(std::memcmp(a.params().data(), b.params().data(), a.size() * 4), 0) << step;
      ASSERT_EQ(std::memcmp(with.exp_avg().data(), without.exp_avg().data(), a.size() * 4), 0);
      ASSERT_EQ(std::memcmp(with.exp_avg_sq().data(), without.exp_avg_sq().data(), a.size() * 4), 0);
      ASSERT_EQ(sink.ends.size(), (a.size() + 99999) / 100000) << step;
      for (size_t i = 0; i + 1 < sink.ends.size(); ++i) EXPECT_EQ(sink.ends[i], (i + 1) * 100000);
      EXPECT_EQ(sink.ends.back(), a.size());
      ASSERT_EQ(sink.seen.size(), a.size());
      EXPECT_EQ(std::memcmp(sink.seen.data(), a.params().data(), a.size() * 4), 0) << "own buffer " << own_buffer;
    }
    // Overflow in the last tensor: the sink was given the whole vector, nothing is committed.
    a.params()[a.entries()[2].offset] = 3.4e38f;
    const std::vector<float> p(a.params().begin(), a.params().end());
    const std::vector<float> m(with.exp_avg().begin(), with.exp_avg().end());
    RecordingSink sink;
    sink.band_floats = 1 << 18;
    if (own_buffer) sink.buf.assign(a.size(), 0.0f);
    std::fill(a.grads().begin(), a.grads().end(), -1.0f);
    const StepReport r = with.step(a.params(), a.grads(), 1e37, 3, &sink);
    EXPECT_FALSE(r.applied);
    EXPECT_TRUE(r.nonfinite_update);
    EXPECT_EQ(sink.ends.back(), a.size());
    EXPECT_EQ(std::vector<float>(a.params().begin(), a.params().end()), p);
    EXPECT_EQ(std::vector<float>(with.exp_avg().begin(), with.exp_avg().end()), m);
    set_num_threads(1);
  }
}

TEST(AdamW, AllFinite) {
  std::vector<float> x = {0.0f, -0.0f, 1e-45f, 3.4e38f, -3.4e38f};
  EXPECT_TRUE(all_finite(x));
  for (float bad : {std::numeric_limits<float>::quiet_NaN(), -std::numeric_limits<float>::quiet_NaN(),
                    std::numeric_limits<float>::infinity(), -std::numeric_limits<float>::infinity()}) {
    x[2] = bad;
    EXPECT_FALSE(all_finite(x));
  }
}

// The norm's sum has one order, from the shapes: each tensor in 8 interleaved lanes added
// pairwise (a 1003-element tensor has a tail in lanes 0..2), the tensors in entry order, excluded
// ones left out; the same bits for 1, 2 and 3 threads.
TEST(AdamW, GradNormSumsInAFixedOrderForAnyThreadCount) {
  ParamArena<float> a;
  a.add("x", {1003});
  a.add("frozen", {5});
  a.add("y", {7, 3});
  a.allocate();
  for (size_t i = 0; i < a.grads().size(); ++i) a.grads()[i] = 1.0f / static_cast<float>(i + 1);
  auto tensor = [&](int e) {
    const float* g = a.grads().data() + a.entries()[e].offset;
    double lane[8] = {};
    for (size_t i = 0; i < a.entries()[e].numel; ++i) lane[i % 8] += static_cast<double>(g[i]) * g[i];
    return ((lane[0] + lane[1]) + (lane[2] + lane[3])) + ((lane[4] + lane[5]) + (lane[6] + lane[7]));
  };
  const double want = std::sqrt(tensor(0) + tensor(2));
  const std::vector<bool> include = {true, false, true};
  for (int threads : {1, 2, 3}) {
    set_num_threads(threads);
    EXPECT_EQ(global_grad_norm(a.entries(), a.grads(), &include), want) << threads;
  }
  set_num_threads(1);
  double serial = 0;  // the old serial order: within rounding, not the same sum
  for (int e : {0, 2})
    for (size_t i = 0; i < a.entries()[e].numel; ++i) {
      const float g = a.grads()[a.entries()[e].offset + i];
      serial += static_cast<double>(g) * g;
    }
  EXPECT_NEAR(want, std::sqrt(serial), 1e-14 * want);
}

TEST(Ema, CopiesUntilStartThenAverages) {
  EmaConfig c{.enabled = true, .decay = 0.5, .start_step = 1, .warmup = false};
  std::vector<float> p = {2.0f};
  Ema e(c, p);
  p[0] = 4.0f;
  e.update(p, 1, 1);  // step <= start_step: copy
  EXPECT_EQ(e.weights()[0], 4.0f);
  p[0] = 8.0f;
  e.update(p, 2, 2);
  EXPECT_EQ(e.weights()[0], 6.0f);  // 0.5 * 4 + 0.5 * 8
  p[0] = 0.0f;
  e.update(p, 3, 3);
  EXPECT_EQ(e.weights()[0], 3.0f);
}

TEST(Ema, WarmupCapsTheDecayEarlyInAStage) {
  EmaConfig c{.enabled = true, .decay = 0.999, .start_step = 0, .warmup = true};
  std::vector<float> p = {0.0f};
  Ema e(c, p);
  p[0] = 1.0f;
  e.update(p, 51, 1);  // d = 2/11 at the stage's first update, whatever the run's step
  EXPECT_FLOAT_EQ(e.weights()[0], float(9.0 / 11.0));
  // After 300 updates towards 1 the warmed-up EMA is within 4% of the weights; without warm-up
  // it would still hold 0.999^300 = 74% of its start.
  for (int k = 2; k <= 300; ++k) e.update(p, 50 + k, k);
  EXPECT_GT(e.weights()[0], 0.96f);
  c.warmup = false;
  Ema slow(c, std::vector<float>{0.0f});
  for (int k = 1; k <= 300; ++k) slow.update(p, 50 + k, k);
  EXPECT_LT(slow.weights()[0], 0.3f);
}

TEST(Schedule, HandComputedValues) {
  ScheduleConfig c;
  EXPECT_EQ(lr_factor(c, 0), 1.0);
  EXPECT_EQ(lr_factor(c, 12345), 1.0);

  c = {.kind = ScheduleKind::kLinearWarmup, .warmup_steps = 4};
  EXPECT_DOUBLE_EQ(lr_factor(c, 0), 0.25);
  EXPECT_DOUBLE_EQ(lr_factor(c, 2), 0.75);
  EXPECT_DOUBLE_EQ(lr_factor(c, 3), 1.0);
  EXPECT_DOUBLE_EQ(lr_factor(c, 100), 1.0);

  c = {.kind = ScheduleKind::kCosine, .total_steps = 100, .final_frac = 0.0};
  EXPECT_DOUBLE_EQ(lr_factor(c, 0), 1.0);
  EXPECT_NEAR(lr_factor(c, 50), 0.5, 1e-15);
  EXPECT_NEAR(lr_factor(c, 25), 0.5 * (1 + std::cos(M_PI / 4)), 1e-15);
  EXPECT_NEAR(lr_factor(c, 100), 0.0, 1e-15);

  c = {.kind = ScheduleKind::kWarmupCosine, .warmup_steps = 10, .total_steps = 110, .final_frac = 0.1};
  EXPECT_DOUBLE_EQ(lr_factor(c, 0), 0.1);
  EXPECT_DOUBLE_EQ(lr_factor(c, 4), 0.5);
  EXPECT_DOUBLE_EQ(lr_factor(c, 9), 1.0);
  EXPECT_DOUBLE_EQ(lr_factor(c, 10), 1.0);
  EXPECT_NEAR(lr_factor(c, 60), 0.55, 1e-15);
  EXPECT_NEAR(lr_factor(c, 110), 0.1, 1e-15);
  EXPECT_NEAR(lr_factor(c, 500), 0.1, 1e-15);  // stays at the floor

  c = {.kind = ScheduleKind::kStep, .step_size = 10, .gamma = 0.5};
  EXPECT_EQ(lr_factor(c, 9), 1.0);
  EXPECT_EQ(lr_factor(c, 10), 0.5);
  EXPECT_EQ(lr_factor(c, 25), 0.25);

  c = {.kind = ScheduleKind::kMultistep, .milestones = {5, 8}, .gamma = 0.1};
  EXPECT_EQ(lr_factor(c, 4), 1.0);
  EXPECT_DOUBLE_EQ(lr_factor(c, 5), 0.1);
  EXPECT_DOUBLE_EQ(lr_factor(c, 8), 0.010000000000000002);  // 0.1^2
}

// Parses TOML text into a root node; the table must outlive the node.
struct Toml {
  explicit Toml(std::string_view text) : table(toml::parse(text)) {}
  ConfigNode root() const { return ConfigNode(&table, "", "test.toml"); }
  toml::table table;
};

TEST(OptimConfig, ReadsOptimEmaSchedule) {
  Toml t(R"(
[optim]
lr = 3e-4
betas = [0.8, 0.95]
eps = 1e-6
weight_decay = 0.05
grad_clip = 1.0
[[optim.groups]]
pattern = "video.*"
lr_mult = 0.1
frozen_until_step = 100
[[optim.groups]]
pattern = "*.bias"
weight_decay = 0.0
[ema]
decay = 0.999
start_step = 10
[schedule]
kind = "warmup_cosine"
warmup_steps = 10
total_steps = 1000
final_frac = 0.1
)");
  const ConfigNode root = t.root();
  OptimConfig o;
  read_config(root.child("optim"), o);
  EXPECT_DOUBLE_EQ(o.lr, 3e-4);
  EXPECT_DOUBLE_EQ(o.beta1, 0.8);
  EXPECT_DOUBLE_EQ(o.beta2, 0.95);
  ASSERT_EQ(o.groups.size(), 2u);
  EXPECT_EQ(o.groups[0].frozen_until_step, 100);
  EXPECT_FALSE(o.groups[0].weight_decay.has_value());
  EXPECT_EQ(o.groups[1].weight_decay.value(), 0.0);
  EmaConfig e;
  read_config(root.child("ema"), e);
  EXPECT_DOUBLE_EQ(e.decay, 0.999);
  EXPECT_EQ(e.start_step, 10);
  ScheduleConfig s;
  read_config(root.child("schedule"), s);
  EXPECT_EQ(s.kind, ScheduleKind::kWarmupCosine);
  EXPECT_EQ(s.total_steps, 1000);
}

TEST(OptimConfig, RejectsBadKeysAndValues) {
  auto expect_error = [](std::string_view text, const std::string& part, auto read) {
    Toml t(text);
    try {
      read(t.root());
      ADD_FAILURE() << "no error for " << text;
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find(part), std::string::npos) << e.what();
    }
  };
  auto optim = [](const ConfigNode& r) {
    OptimConfig c;
    read_config(r.child("optim"), c);
  };
  auto sched = [](const ConfigNode& r) {
    ScheduleConfig c;
    read_config(r.child("schedule"), c);
  };
  expect_error("[optim]\nlrr = 1.0\n", "did you mean 'optim.lr'", optim);
  expect_error("[optim]\nbetas = [0.9]\n", "expected 2 values", optim);
  expect_error("[optim]\nbetas = [0.9, 1.0]\n", "out of range", optim);
  expect_error("[[optim.groups]]\nlr_mult = 2.0\n", "pattern", optim);
  expect_error("[schedule]\nkind = \"cosin\"\n", "did you mean 'cosine'", sched);
  expect_error("[schedule]\nkind = \"cosine\"\n", "total_steps", sched);
}

}  // namespace
}  // namespace covar
