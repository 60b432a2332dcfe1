// Rectified flow: timestep sampling and shift, the step-0 invariant of the coupling gate,
// CFG and sampling determinism, and an overfit run of the tiny model.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>

#include "core/config.h"
#include "core/error.h"
#include "core/rng.h"
#include "model/flow.h"
#include "model/gemm.h"
#include "optim/adamw.h"
#include "testing/gradcheck.h"
#include "tiny_config.h"

namespace covar {
namespace {

std::vector<float> randf(size_t n, uint64_t seed, double scale = 1.0) {
  const CounterRng rng(seed, RngStream::kTest, 0, 0, 0);
  std::vector<float> v(n);
  for (size_t i = 0; i < n; ++i) v[i] = float(scale * (2 * rng.uniform(i) - 1));
  return v;
}

TEST(Flow, TimestepShiftFromTheRealGrid) {
  ModelConfig m;
  m.frames = 8;
  m.height = m.width = 32;
  m.patch = 4;  // 64 tokens per frame
  FlowConfig f;
  // sqrt(64/1024)·sqrt(8/1) = 0.25·2.828…
  EXPECT_NEAR(shift_ratio(f, m), 0.25 * std::sqrt(8.0), 1e-12);
  EXPECT_DOUBLE_EQ(shift_timestep(0.5, 1.0), 0.5);
  EXPECT_NEAR(shift_timestep(0.5, 3.0), 0.75, 1e-12);
  EXPECT_DOUBLE_EQ(shift_timestep(1.0, 0.3), 1.0);
  // Unlike Open-Sora 1.2's F // 17 · 5, a short clip keeps its timesteps away from 0.
  double mean = 0;
  for (int i = 0; i < 2000; ++i) {
    const double t = sample_timestep(f, m, 1, 0, 0, i);
    ASSERT_GT(t, 0.0);
    ASSERT_LT(t, 1.0);
    mean += t / 2000;
  }
  EXPECT_GT(mean, 0.25);
  f.shift = false;
  f.timestep_sampling = TimestepSampling::kUniform;
  EXPECT_DOUBLE_EQ(sample_timestep(f, m, 1, 0, 0, 5), CounterRng(1, RngStream::kTimestep, 0, 0, 5).uniform(0));
}

// The action time's own distribution (action_timestep = "independent"): "beta" is π0's
// Beta(1.5, 1), weighted towards noise and unshifted; the video's time (draw 0) is unchanged.
// The benchmark's video time (shifted logit-normal at 64 tokens, 4 frames) almost never
// exceeds 0.9; the beta draw does so 1 − 0.9^1.5 ≈ 14.6% of the time.
TEST(Flow, ActionTimeSamplingBetaWeightsTowardsNoise) {
  ModelConfig m;
  m.frames = 4;
  m.height = m.width = 32;
  m.patch = 4;
  FlowConfig f;
  f.action_timestep = ActionTimestep::kIndependent;
  f.action_timestep_sampling = ActionTimestepSampling::kBeta;
  const int n = 20000;
  double mean = 0, high = 0, video_high = 0;
  for (int i = 0; i < n; ++i) {
    const double ta = sample_timestep(f, m, 3, 1, 7, i, 1);
    ASSERT_GE(ta, 0.0);
    ASSERT_LE(ta, 1.0);
    mean += ta / n;
    high += ta > 0.9 ? 1.0 / n : 0.0;
    video_high += sample_timestep(f, m, 3, 1, 7, i, 0) > 0.9 ? 1.0 / n : 0.0;
  }
  EXPECT_NEAR(mean, 0.6, 0.01);  // Beta(1.5, 1)
  EXPECT_NEAR(high, 1 - std::pow(0.9, 1.5), 0.01);
  EXPECT_LT(video_high, 0.01);
  FlowConfig video = f;
  video.action_timestep_sampling = ActionTimestepSampling::kVideo;
  EXPECT_EQ(sample_timestep(f, m, 3, 1, 7, 11, 0), sample_timestep(video, m, 3, 1, 7, 11, 0));
  f.action_timestep_sampling = ActionTimestepSampling::kUniform;
  EXPECT_DOUBLE_EQ(sample_timestep(f, m, 3, 1, 7, 11, 1), CounterRng(3, RngStream::kTimestep, 1, 7, 11).uniform(1));
  // A distribution of its own needs an action time of its own: with shared times, refused.
  toml::table t = toml::parse("action_timestep_sampling = \"beta\"");
  FlowConfig shared;
  try {
    read_config(ConfigNode(&t, "flow", "x.toml"), shared);
    ADD_FAILURE() << "accepted action_timestep_sampling with shared times";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("flow.action_timestep_sampling"), std::string::npos) << e.what();
  }
  toml::table ok = toml::parse("action_timestep = \"independent\"\naction_timestep_sampling = \"beta\"");
  read_config(ConfigNode(&ok, "flow", "x.toml"), shared);
  EXPECT_EQ(shared.action_timestep_sampling, ActionTimestepSampling::kBeta);
}

using testing::TinyBatch;

class FlowGrad : public ::testing::TestWithParam<std::string> {};

TEST_P(FlowGrad, LossGradientMatchesFiniteDifferences) {
  const ModelConfig cfg = testing::tiny_model("bridge", "unet");
  CovarModel<double> model(cfg);
  testing::fill_random(model.arena().params().data(), model.arena().size(), 3, 0.4);
  TinyBatch batch(cfg, 2, 100);
  FlowConfig flow;
  flow.text_dropout = 0.5;
  flow.action_weight = 2.0;
  flow.action_timestep = kind_of<ActionTimestep>(GetParam(), kActionTimestepNames);
  auto& a = model.arena();
  std::vector<testing::GradTensor> tensors;
  for (int i = 0; i < int(a.entries().size()); i += 7)  // every 7th tensor: the loss path, not the model
    tensors.push_back({a.entry(i).name, a.param(i), a.grad(i), a.entry(i).numel});
  testing::GradCheckOptions opts;
  opts.max_coords = 4;
  auto r = testing::check_gradients(
      "flow_loss", tensors,
      [&] { return flow_train_shard(model, flow, batch.samples, 2, 5, 1, 9, false).sum[ShardLoss::kTotal] / 2; },
      [&] { flow_train_shard(model, flow, batch.samples, 2, 5, 1, 9, true); }, opts);
  EXPECT_GRADIENTS_OK(r);
}
INSTANTIATE_TEST_SUITE_P(ActionTimestep, FlowGrad, ::testing::Values("shared", "independent"));

// flow.action_timestep = "independent": each sample's actions are noised to their own time (draw
// 1 of the sample's timestep stream), its video to draw 0. Without coupling the video stream does
// not see the actions, so its loss is unchanged while the action loss is not; the draws are
// different numbers in (0, 1) and a pure function of the sample.
TEST(Flow, IndependentActionTimeNoisesOnlyTheActionsDifferently) {
  const ModelConfig cfg = testing::tiny_model("none", "unet");
  int differ = 0;
  for (uint64_t i = 0; i < 64; ++i) {
    const double tv = sample_timestep(FlowConfig{}, cfg, 5, 1, 3, i, 0);
    const double ta = sample_timestep(FlowConfig{}, cfg, 5, 1, 3, i, 1);
    EXPECT_GT(ta, 0.0);
    EXPECT_LT(ta, 1.0);
    EXPECT_EQ(ta, sample_timestep(FlowConfig{}, cfg, 5, 1, 3, i, 1));
    differ += tv != ta;
  }
  EXPECT_EQ(differ, 64);
  CovarModel<double> model(cfg);
  testing::fill_random(model.arena().params().data(), model.arena().size(), 5, 0.4);
  TinyBatch batch(cfg, 2, 400);
  FlowConfig shared, own;
  shared.text_dropout = own.text_dropout = 0.0;
  own.action_timestep = ActionTimestep::kIndependent;
  const ShardLoss a = flow_train_shard(model, shared, batch.samples, 2, 5, 1, 3, false);
  const ShardLoss b = flow_train_shard(model, own, batch.samples, 2, 5, 1, 3, false);
  EXPECT_EQ(a.sum[ShardLoss::kVideo], b.sum[ShardLoss::kVideo]);
  EXPECT_NE(a.sum[ShardLoss::kAction], b.sum[ShardLoss::kAction]);
}

// The action-only ablation ("w/o video") trains no video model: the video loss is reported but
// does not reach any parameter, so the text encoder learns from the action loss alone; the
// co-generation variants do train the video stream.
TEST(Flow, ActionOnlyVariantTrainsNoVideoStream) {
  for (const char* coupling : {"none", "bridge"}) {
    const ModelConfig cfg = testing::tiny_model(coupling, "unet");
    CovarModel<double> model(cfg);
    testing::fill_random(model.arena().params().data(), model.arena().size(), 5, 0.4);
    TinyBatch batch(cfg, 2, 400);
    FlowConfig flow;
    flow.text_dropout = 0.0;
    auto& a = model.arena();
    a.zero_grad();
    const ShardLoss st = flow_train_shard(model, flow, batch.samples, 2, 5, 1, 3);
    EXPECT_GT(st.sum[ShardLoss::kVideo], 0.0) << coupling;  // reported either way
    double video_grad = 0, text_grad = 0;
    for (int i = 0; i < int(a.entries().size()); ++i) {
      double g = 0;
      for (size_t k = 0; k < a.entry(i).numel; ++k) g += std::abs(a.grad(i)[k]);
      const std::string component = component_of(a.entry(i).name);
      if (component == "video") video_grad += g;
      if (component == "text") text_grad += g;
    }
    EXPECT_GT(text_grad, 0.0) << coupling;
    if (std::string(coupling) == "none") {
      EXPECT_EQ(video_grad, 0.0);
      EXPECT_DOUBLE_EQ(st.sum[ShardLoss::kTotal], flow.action_weight * st.sum[ShardLoss::kAction]);
      // The text gradient is the action loss's alone: the same with the video weight at zero.
      const std::vector<double> g_none(a.grads().begin(), a.grads().end());
      flow.video_weight = 0.0;
      a.zero_grad();
      flow_train_shard(model, flow, batch.samples, 2, 5, 1, 3);
      EXPECT_EQ(g_none, std::vector<double>(a.grads().begin(), a.grads().end()));
    } else {
      EXPECT_GT(video_grad, 0.0);
    }
  }
}

// Shards of a batch add up to the whole batch's gradient (the reduction the coordinator does).
TEST(Flow, ShardGradientsSumToTheBatchGradient) {
  const ModelConfig cfg = testing::tiny_model("bridge", "unet");
  CovarModel<double> model(cfg);
  model.init_parameters(1);
  testing::fill_random(model.arena().params().data(), model.arena().size(), 4, 0.3);
  TinyBatch batch(cfg, 4, 200);
  FlowConfig flow;
  model.arena().zero_grad();
  const auto whole = flow_train_shard(model, flow, batch.samples, 4, 5, 1, 3);
  const std::vector<double> g_whole(model.arena().grads().begin(), model.arena().grads().end());
  model.arena().zero_grad();
  double loss = 0;
  for (int s = 0; s < 2; ++s) {
    std::vector<FlowSample> shard(batch.samples.begin() + 2 * s, batch.samples.begin() + 2 * s + 2);
    loss += flow_train_shard(model, flow, shard, 4, 5, 1, 3).sum[ShardLoss::kTotal];
  }
  EXPECT_NEAR(loss, whole.sum[ShardLoss::kTotal], 1e-9 * std::abs(whole.sum[ShardLoss::kTotal]));
  const auto g = model.arena().grads();
  double max_err = 0;
  for (size_t i = 0; i < g.size(); ++i) max_err = std::max(max_err, std::abs(g[i] - g_whole[i]));
  EXPECT_LT(max_err, 1e-10);
}

// The coupling's video-side gate starts at zero: a co-training model given a video-only model's
// weights predicts the same video, bit for bit.
class StepZero : public ::testing::TestWithParam<std::string> {};
TEST_P(StepZero, CotrainVideoEqualsPretrainedVideoBitwise) {
  ModelConfig vcfg = testing::tiny_model(GetParam(), "unet");
  vcfg.with_action = false;
  CovarModel<float> video_only(vcfg);
  video_only.init_parameters(11);
  // Make the pretrained weights non-trivial (init zeroes the final layer and cross-attn outputs).
  auto& va = video_only.arena();
  const auto noise = randf(va.size(), 12, 0.2);
  for (size_t i = 0; i < va.size(); ++i) va.params()[i] += noise[i];
  ModelConfig ccfg = vcfg;
  ccfg.with_action = true;
  CovarModel<float> cotrain(ccfg);
  cotrain.init_parameters(13);
  auto& ca = cotrain.arena();
  int copied = 0;
  for (const auto& e : va.entries()) {
    const int id = ca.find(e.name);
    ASSERT_GE(id, 0) << e.name;
    std::copy_n(va.param(va.find(e.name)), e.numel, ca.param(id));
    ++copied;
  }
  EXPECT_EQ(copied, int(va.entries().size()));
  TinyBatch batch(ccfg, 2, 300);
  std::vector<float> tokens, acts;
  for (int b = 0; b < 2; ++b) {
    tokens.insert(tokens.end(), batch.video[b].begin(), batch.video[b].end());
    acts.insert(acts.end(), batch.actions[b].begin(), batch.actions[b].end());
  }
  std::vector<int32_t> ids;
  std::vector<uint8_t> mask;
  for (int b = 0; b < 2; ++b) {
    ids.insert(ids.end(), batch.ids[b].begin(), batch.ids[b].end());
    mask.insert(mask.end(), batch.mask[b].begin(), batch.mask[b].end());
  }
  const std::vector<float> t = {0.4f, 0.9f};
  const std::vector<uint8_t> drop = {0, 0};
  ModelInput<float> in{2, tokens.data(), acts.data(), t.data(), ids.data(), mask.data(), drop.data()};
  video_only.forward(in);
  cotrain.forward(in);
  ASSERT_EQ(video_only.video_pred().size(), cotrain.video_pred().size());
  EXPECT_EQ(0, std::memcmp(video_only.video_pred().data(), cotrain.video_pred().data(),
                           cotrain.video_pred().size() * sizeof(float)));
  // And the action branch really is coupled: its gradient reaches the video-side gate.
  if (GetParam() != "none") {
    ca.zero_grad();
    std::vector<float> dv(cotrain.video_pred().size(), 1.0f), da(cotrain.action_pred().size(), 1.0f);
    cotrain.backward(dv.data(), da.data());
    const int gate = ca.find("bridge.0.gate_video");
    double g = 0;
    for (size_t i = 0; i < ca.entry(gate).numel; ++i) g += std::abs(ca.grad(gate)[i]);
    EXPECT_GT(g, 0.0);
  }
}
INSTANTIATE_TEST_SUITE_P(Couplings, StepZero, ::testing::Values("bridge", "self", "cross", "none"));

std::vector<SampleRequest> requests(const TinyBatch& batch, const ModelConfig& m, uint64_t seed) {
  std::vector<SampleRequest> r;
  for (size_t b = 0; b < batch.video.size(); ++b)
    r.push_back(
        {batch.video[b].data(), batch.actions[b].data(), batch.ids[b].data(), batch.mask[b].data(), nullptr, seed + b});
  return r;
}

TEST(Sampling, BitwiseRepeatablePerSeedAndCfgScaleOneIsConditional) {
  const ModelConfig cfg = testing::tiny_model("bridge", "unet");
  CovarModel<float> model(cfg);
  model.init_parameters(21);
  auto& a = model.arena();
  const auto noise = randf(a.size(), 22, 0.1);
  for (size_t i = 0; i < a.size(); ++i) a.params()[i] += noise[i];
  TinyBatch batch(cfg, 2, 400);
  FlowConfig flow;
  SampleConfig sc;
  sc.steps = 6;
  const auto r1 = flow_sample(model, flow, sc, requests(batch, cfg, 7));
  const auto r2 = flow_sample(model, flow, sc, requests(batch, cfg, 7));
  const auto r3 = flow_sample(model, flow, sc, requests(batch, cfg, 8));
  EXPECT_EQ(r1[0].video, r2[0].video);
  EXPECT_EQ(r1[1].actions, r2[1].actions);
  EXPECT_NE(r1[0].actions, r3[0].actions);
  // Conditions are kept: frame 0 and a0 are the given ones.
  const int sp = cfg.tokens_per_frame() * cfg.patch_dim();
  EXPECT_TRUE(std::equal(r1[0].video.begin(), r1[0].video.begin() + sp, batch.video[0].begin()));
  EXPECT_TRUE(std::equal(r1[0].actions.begin(), r1[0].actions.begin() + cfg.action_dim, batch.actions[0].begin()));
  // Scale 1 is the conditional prediction (no unconditional pass); another scale differs.
  SampleConfig guided = sc;
  guided.cfg_video = guided.cfg_action = 3.0;
  const auto r4 = flow_sample(model, flow, guided, requests(batch, cfg, 7));
  EXPECT_NE(r1[0].video, r4[0].video);
  EXPECT_NE(r1[0].actions, r4[0].actions);
}

// Sampling runs its forwards forward-only (ForwardOnly: no attention probabilities, no copies of
// the inputs of norms and cross-attentions): every coupling gives the same bits as a forward that
// keeps them for a backward pass, and a backward after a forward-only forward stops.
TEST(Sampling, ForwardOnlyForwardsGiveTheBitsOfTrainingForwards) {
  for (const char* coupling : {"bridge", "self", "cross", "none"}) {
    SCOPED_TRACE(coupling);
    const ModelConfig cfg = testing::tiny_model(coupling, "unet");
    CovarModel<float> model(cfg);
    model.init_parameters(23);
    auto& a = model.arena();
    const auto noise = randf(a.size(), 24, 0.1);
    for (size_t i = 0; i < a.size(); ++i) a.params()[i] += noise[i];  // open the zero-initialised outputs
    const int B = 2;
    const auto video = randf(size_t(B) * cfg.video_tokens() * cfg.patch_dim(), 25, 1.0);
    const auto actions = randf(size_t(B) * cfg.action_steps * cfg.action_dim, 26, 1.0);
    const std::vector<float> t = {0.3f, 0.8f};
    const std::vector<int32_t> ids = {2, 5, 7, 0, 1, 3, 0, 0};
    const std::vector<uint8_t> mask = {1, 1, 1, 0, 1, 1, 0, 0}, drop = {0, 0};
    const ModelInput<float> in{B, video.data(), actions.data(), t.data(), ids.data(), mask.data(), drop.data()};
    auto run = [&] {
      model.forward(in);
      std::vector<float> out(model.video_pred().begin(), model.video_pred().end());
      out.insert(out.end(), model.action_pred().begin(), model.action_pred().end());
      return out;
    };
    const auto kept = run();
    std::vector<float> only;
    {
      const ForwardOnly<float> fo(a);
      only = run();
    }
    EXPECT_EQ(kept, only);
    const std::vector<float> dv(model.video_pred().size(), 1.f), da(model.action_pred().size(), 1.f);
    EXPECT_DEATH(model.backward(dv.data(), da.data()), "without its forward's");
  }
}

// Overfit two clips: the loss falls 10×, and sampling gives back their actions. The clips are
// smooth like real ones (a moving blob, a joint trajectory), not white noise. With bf16 products
// (train.precision = "bf16") the same bounds hold.
void overfit_two_clips(GemmPrecision precision) {
  set_gemm_precision(precision);
  ModelConfig cfg = testing::tiny_model("bridge", "unet");
  cfg.unet.dims = {32, 32};  // a UNet narrower than the features it decodes learns far slower
  cfg.hidden = 32;
  cfg.action_hidden = 32;
  CovarModel<float> model(cfg);
  model.init_parameters(31);
  TinyBatch batch(cfg, 2, 500);
  const int S = cfg.tokens_per_frame(), P = cfg.patch_dim();
  for (int b = 0; b < 2; ++b) {
    for (int f = 0; f < cfg.frames; ++f)
      for (int s = 0; s < S; ++s)
        for (int p = 0; p < P; ++p)
          batch.video[b][(size_t(f) * S + s) * P + p] =
              0.6f * std::sin(0.7f * float(s + p % 4) + (b ? 0.3f : -0.4f) * f + float(p / 4));
    for (int t = 0; t < cfg.action_steps; ++t)
      for (int l = 0; l < cfg.action_dim; ++l)
        batch.actions[b][size_t(t) * cfg.action_dim + l] = 0.7f * std::sin((b ? 0.5f : -0.4f) * t + 1.3f * l);
  }
  FlowConfig flow;
  flow.text_dropout = 0.0;
  // The tiny grid's shift ratio (≈0.1) crowds timesteps near 0, the hardest regime to memorise.
  flow.shift = false;
  OptimConfig oc;
  oc.lr = 2e-3;
  oc.weight_decay = 0.0;
  AdamW opt(oc, model.arena());
  auto loss_at = [&](int step) {
    double s = 0, sa = 0;
    for (int k = 0; k < 8; ++k) {  // average over several noise draws
      const auto st = flow_train_shard(model, flow, batch.samples, 2, 1, 0, 100000 + step * 8 + k, false);
      s += st.sum[ShardLoss::kTotal] / 2;
      sa += st.sum[ShardLoss::kAction] / 2;
    }
    std::printf("overfit: loss %.4f (action %.4f)\n", s / 8, sa / 8);
    return s / 8;
  };
  const double first = loss_at(0);
  const int steps = 1000;
  for (int step = 0; step < steps; ++step) {
    model.arena().zero_grad();
    flow_train_shard(model, flow, batch.samples, 2, 1, 0, step);
    opt.step(model.arena(), oc.lr * (1.0 - double(step) / steps), step);  // linear decay
  }
  const double last = loss_at(1);
  std::printf("overfit: loss %.4f -> %.4f (%.1fx) after %d steps\n", first, last, first / last, steps);
  EXPECT_LT(last, first / 10);
  SampleConfig sc;
  sc.steps = 30;
  const auto out = flow_sample(model, flow, sc, requests(batch, cfg, 1));
  double max_err = 0, mean_err = 0;
  int n = 0;
  for (int b = 0; b < 2; ++b)
    for (size_t i = cfg.action_dim; i < out[b].actions.size(); ++i) {
      const double e = std::abs(out[b].actions[i] - batch.actions[b][i]);
      max_err = std::max(max_err, e);
      mean_err += e;
      ++n;
    }
  mean_err /= n;
  std::printf("overfit: sampled actions mean |err| %.4f, max %.4f (actions in [-0.8, 0.8])\n", mean_err, max_err);
  EXPECT_LT(mean_err, 0.05);
  EXPECT_LT(max_err, 0.15);
  set_gemm_precision(GemmPrecision::kFp32);
}

TEST(Overfit, TinyModelMemorisesTwoClips) {
  overfit_two_clips(GemmPrecision::kFp32);
}

TEST(Overfit, TinyModelMemorisesTwoClipsWithBf16Products) {
  if (const std::string why = bf16_unavailable(); !why.empty()) GTEST_SKIP() << why;
  overfit_two_clips(GemmPrecision::kBf16);
}

}  // namespace
}  // namespace covar
