// Whole-model finite-difference gradient checks at tiny size for every coupling × head, with
// fixed inputs, timesteps and text (one sample with CFG-dropped text, one with padding), over
// every parameter tensor (sampled coordinates).
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <set>

#include "model/covar.h"
#include "testing/gradcheck.h"
#include "tiny_config.h"

namespace covar {
namespace {

using testing::GradTensor;
using testing::random_values;

struct Case {
  std::string coupling, head;
  int keypoints = 0;
  bool film = false;    // model.keypoint_film
  bool pooled = false;  // model.pooled_text
};

class WholeModelGrad : public ::testing::TestWithParam<Case> {};

TEST_P(WholeModelGrad, EveryParameterTensor) {
  const auto [coupling, head, keypoints, film, pooled] = GetParam();
  ModelConfig cfg = testing::tiny_model(coupling, head);
  cfg.keypoints = keypoints;
  cfg.keypoint_film = film;
  cfg.pooled_text = pooled;
  cfg.keypoint_hidden = 5;
  CovarModel<double> model(cfg);
  auto& a = model.arena();
  testing::fill_random(a.params().data(), a.size(), 7, 0.4);
  if (keypoints > 0) {
    EXPECT_GE(a.find("action.keypoints.log_scale"), 0);
  }
  EXPECT_EQ(a.find("action.keypoints.film.weight") >= 0, film);
  EXPECT_EQ(a.find("video.text_pool.weight") >= 0 && a.find("action.text_pool.weight") >= 0, pooled);
  const int B = 2, Lt = cfg.text.tokens;
  const size_t nv = size_t(B) * cfg.video_tokens() * cfg.patch_dim();
  const size_t na = size_t(B) * cfg.action_steps * cfg.action_dim;
  const auto video = random_values(nv, 8), actions = random_values(na, 9);
  const std::vector<double> t = {0.3, 0.8};
  const std::vector<int32_t> ids = {2, 5, 7, 0, 3, 9, 4, 1};
  const std::vector<uint8_t> mask = {1, 1, 1, 0, 1, 1, 1, 1}, drop = {0, 1};
  const auto wv = random_values(nv, 10), wa = random_values(na, 11);

  ModelInput<double> in;
  in.batch = B;
  in.video = video.data();
  in.actions = actions.data();
  in.t = t.data();
  in.text_ids = ids.data();
  in.text_mask = mask.data();
  in.text_drop = drop.data();
  (void)Lt;

  std::vector<GradTensor> tensors;
  for (int i = 0; i < int(a.entries().size()); ++i)
    tensors.push_back({a.entry(i).name, a.param(i), a.grad(i), a.entry(i).numel});
  testing::GradCheckOptions opts;
  opts.max_coords = 6;
  // Whole-model sums carry more round-off into the differences than a single layer; the worst
  // coordinates are key-bias directions whose exact gradient is zero (measured ≤ 8e-6). A wrong
  // backward shows errors of 1e-3 and more (GradCheckHarness.CatchesAWrongGradient).
  opts.tolerance = 5e-5;
  auto r = testing::check_gradients(
      "model_" + coupling + "_" + head, tensors,
      [&] {
        model.forward(in);
        return testing::dot(model.video_pred(), wv) + testing::dot(model.action_pred(), wa);
      },
      [&] { model.backward(wv.data(), wa.data()); }, opts);
  EXPECT_GRADIENTS_OK(r);
  // Every component of the model was covered.
  std::set<std::string> components;
  for (const auto& e : a.entries()) components.insert(component_of(e.name));
  EXPECT_TRUE(components.contains("text"));
  EXPECT_TRUE(components.contains("video"));
  EXPECT_TRUE(components.contains("action"));
  EXPECT_TRUE(components.contains("head"));
  EXPECT_EQ(components.contains("coupling"), coupling != "none");
}

INSTANTIATE_TEST_SUITE_P(AllVariants, WholeModelGrad,
                         ::testing::Values(Case{"bridge", "unet"}, Case{"bridge", "resnet"}, Case{"self", "unet"},
                                           Case{"self", "resnet"}, Case{"cross", "unet"}, Case{"cross", "resnet"},
                                           Case{"none", "unet"}, Case{"none", "resnet"}, Case{"bridge", "unet", 3},
                                           Case{"bridge", "unet", 3, true}, Case{"bridge", "unet", 0, false, true},
                                           Case{"none", "resnet", 3, true, true}),
                         [](const auto& info) {
                           return info.param.coupling + "_" + info.param.head +
                                  (info.param.keypoints > 0 ? "_keypoints" : "") + (info.param.film ? "_film" : "") +
                                  (info.param.pooled ? "_pooled" : "");
                         });

// The action-only variant locates things in its initial image: swapping two patches of frame 0
// changes its actions (without position information on the image tokens, its cross-attention
// over them is permutation-invariant and the actions would not change). The control: the same
// input gives the same actions, bit for bit.
TEST(ActionOnlyVariant, ActionsChangeWhenTwoImagePatchesSwap) {
  for (const char* head : {"unet", "resnet"}) {
    const ModelConfig cfg = testing::tiny_model("none", head);
    CovarModel<double> model(cfg);
    // Random weights (the initialisation zeroes the cross-attention outputs, which would hide
    // the image altogether).
    testing::fill_random(model.arena().params().data(), model.arena().size(), 21, 0.4);
    const int B = 1, S = cfg.tokens_per_frame(), P = cfg.patch_dim();
    const auto video = random_values(size_t(B) * cfg.video_tokens() * P, 22);
    const auto actions = random_values(size_t(B) * cfg.action_steps * cfg.action_dim, 23);
    const std::vector<double> t = {0.5};
    const std::vector<int32_t> ids = {2, 5, 7, 0};
    const std::vector<uint8_t> mask = {1, 1, 1, 0}, drop = {0};
    auto act = [&](const std::vector<double>& v) {
      ModelInput<double> in{B, v.data(), actions.data(), t.data(), ids.data(), mask.data(), drop.data()};
      model.forward(in);
      return std::vector<double>(model.action_pred().begin(), model.action_pred().end());
    };
    const auto base = act(video);
    EXPECT_EQ(act(video), base) << head;  // control: unchanged input, bitwise the same output
    auto swapped = video;
    const int p0 = 0, p1 = S - 1;  // two patches of frame 0 (top-left, bottom-right)
    ASSERT_GE(S, 2);
    for (int k = 0; k < P; ++k) std::swap(swapped[size_t(p0) * P + k], swapped[size_t(p1) * P + k]);
    const auto moved = act(swapped);
    double diff = 0, scale = 0;
    for (size_t i = 0; i < base.size(); ++i) {
      diff = std::max(diff, std::abs(moved[i] - base[i]));
      scale = std::max(scale, std::abs(base[i]));
    }
    // Reordering alone moves a permutation-invariant sum by round-off (~1e-16 relative here).
    EXPECT_GT(diff, 1e-6 * scale) << head << ": actions do not depend on where the patches are";
  }
}

TEST(WholeModelGradVideoOnly, EveryParameterTensor) {
  ModelConfig cfg = testing::tiny_model("bridge", "unet");
  cfg.with_action = false;
  CovarModel<double> model(cfg);
  auto& a = model.arena();
  testing::fill_random(a.params().data(), a.size(), 17, 0.4);
  const int B = 2;
  const size_t nv = size_t(B) * cfg.video_tokens() * cfg.patch_dim();
  const auto video = random_values(nv, 18), wv = random_values(nv, 19);
  const std::vector<double> t = {0.1, 0.6};
  const std::vector<int32_t> ids = {2, 5, 0, 0, 3, 9, 4, 1};
  const std::vector<uint8_t> mask = {1, 1, 0, 0, 1, 1, 1, 1}, drop = {0, 0};
  ModelInput<double> in{B, video.data(), nullptr, t.data(), ids.data(), mask.data(), drop.data()};
  std::vector<GradTensor> tensors;
  for (int i = 0; i < int(a.entries().size()); ++i)
    tensors.push_back({a.entry(i).name, a.param(i), a.grad(i), a.entry(i).numel});
  testing::GradCheckOptions opts;
  opts.max_coords = 6;
  opts.tolerance = 5e-5;  // as above
  auto r = testing::check_gradients(
      "model_video_only", tensors,
      [&] {
        model.forward(in);
        return testing::dot(model.video_pred(), wv);
      },
      [&] { model.backward(wv.data(), nullptr); }, opts);
  EXPECT_GRADIENTS_OK(r);
  for (const auto& e : a.entries())
    EXPECT_TRUE(e.name.rfind("video.", 0) == 0 || e.name.rfind("text.", 0) == 0) << e.name;
}

}  // namespace
}  // namespace covar

#include "model/refine.h"

namespace covar {
namespace {

TEST(RefineModelGrad, EveryParameterTensorAndInputs) {
  const ModelConfig mcfg = testing::tiny_model("bridge", "unet");
  RefineConfig rc;
  rc.hidden = 12;
  rc.depth = 2;
  rc.heads = 2;
  RefineModel<double> model(rc, mcfg);
  auto& a = model.arena();
  testing::fill_random(a.params().data(), a.size(), 71, 0.4);
  const int B = 2;
  auto coarse = random_values(size_t(B) * mcfg.action_steps * mcfg.action_dim, 72);
  auto image = random_values(size_t(B) * mcfg.tokens_per_frame() * mcfg.patch_dim(), 73);
  std::vector<double> dcoarse(coarse.size()), dimage(image.size());
  const std::vector<int32_t> ids = {2, 5, 7, 0, 3, 9, 4, 1};
  const std::vector<uint8_t> mask = {1, 1, 1, 0, 1, 1, 1, 1};
  const auto w = random_values(coarse.size(), 74);
  std::vector<GradTensor> tensors;
  for (int i = 0; i < int(a.entries().size()); ++i)
    tensors.push_back({a.entry(i).name, a.param(i), a.grad(i), a.entry(i).numel});
  testing::GradCheckOptions opts;
  opts.max_coords = 8;
  auto r = testing::check_gradients(
      "refine_model", tensors,
      [&] {
        model.forward(B, coarse.data(), image.data(), ids.data(), mask.data());
        return testing::dot(model.refined(), w);
      },
      [&] { model.backward(w.data()); }, opts);
  EXPECT_GRADIENTS_OK(r);
  for (const auto& e : a.entries()) EXPECT_EQ(component_of(e.name), "refine") << e.name;
}

// model.cross_attn_init: "zero" (Open-Sora) starts every text cross-attention closed (output
// projection zero), "xavier" open; keypoint_film always starts as the identity, and
// pooled_text's projections at zero.
TEST(CovarModel, CrossAttentionInitIsZeroOrOpen) {
  for (const char* init : {"zero", "xavier"}) {
    ModelConfig cfg = testing::tiny_model("bridge", "unet");
    cfg.keypoints = 2;
    cfg.keypoint_film = true;
    cfg.pooled_text = true;
    cfg.cross_attn_init = kind_of<CrossAttnInit>(init, kCrossAttnInitNames);
    CovarModel<float> model(cfg);
    model.init_parameters(3);
    auto& a = model.arena();
    int crosses = 0;
    for (int i = 0; i < int(a.entries().size()); ++i) {
      const auto& e = a.entry(i);
      const bool cross = e.name.ends_with("cross_attn.proj.weight"),
                 film = e.name.ends_with("keypoints.film.weight") || e.name.ends_with("text_pool.weight");
      if (!cross && !film) continue;
      crosses += cross;
      double sq = 0;
      for (size_t k = 0; k < e.numel; ++k) sq += double(a.param(i)[k]) * a.param(i)[k];
      EXPECT_EQ(sq == 0.0, film || std::string(init) == "zero") << init << " " << e.name;
    }
    EXPECT_GE(crosses, 2) << "video and action blocks each have a text cross-attention";
  }
}

TEST(RefineModel, StartsAsTheIdentityOnCoarseActions) {
  const ModelConfig mcfg = testing::tiny_model("bridge", "unet");
  RefineModel<float> model(RefineConfig{}, mcfg);
  model.init_parameters(5);
  const int B = 1;
  std::vector<float> coarse(size_t(mcfg.action_steps) * mcfg.action_dim),
      image(size_t(mcfg.tokens_per_frame()) * mcfg.patch_dim(), 0.3f);
  for (size_t i = 0; i < coarse.size(); ++i) coarse[i] = 0.1f * float(i);
  const std::vector<int32_t> ids = {2, 3, 0, 0};
  const std::vector<uint8_t> mask = {1, 1, 0, 0};
  model.forward(B, coarse.data(), image.data(), ids.data(), mask.data());
  EXPECT_EQ(std::vector<float>(model.refined().begin(), model.refined().end()), coarse);
}

}  // namespace
}  // namespace covar
