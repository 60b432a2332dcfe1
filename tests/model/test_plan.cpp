// `covar plan` counts: the analytic FLOP count equals the products the model really performs
// (counted by gemm and attention), for every coupling × head, the video-only model and the
// refinement model; parameter counts equal the arena's.
#include <gtest/gtest.h>

#include "model/gemm.h"
#include "model/plan.h"
#include "testing/gradcheck.h"
#include "tiny_config.h"

namespace covar {
namespace {

double measured_train_flops(const ModelConfig& cfg) {
  CovarModel<float> model(cfg);
  model.init_parameters(1);
  const int B = 1;
  std::vector<float> video(size_t(cfg.video_tokens()) * cfg.patch_dim(), 0.1f);
  std::vector<float> actions(size_t(cfg.action_steps) * cfg.action_dim, 0.2f);
  std::vector<float> t = {0.5f};
  std::vector<int32_t> ids(cfg.text.tokens, 2);
  std::vector<uint8_t> mask(cfg.text.tokens, 1), drop = {0};
  ModelInput<float> in{B, video.data(), actions.data(), t.data(), ids.data(), mask.data(), drop.data()};
  reset_flop_count();
  model.forward(in);
  std::vector<float> dv(model.video_pred().size(), 1.0f), da(model.action_pred().size(), 1.0f);
  model.backward(dv.data(), cfg.with_action ? da.data() : nullptr);
  return double(flop_count());
}

struct Case {
  std::string coupling, head;
};
class PlanFlops : public ::testing::TestWithParam<Case> {};

TEST_P(PlanFlops, AnalyticEqualsPerformed) {
  ModelConfig cfg = testing::tiny_model(GetParam().coupling, GetParam().head);
  cfg.frames = 4;
  cfg.action_steps = 8;
  const ModelPlan p = plan_model(cfg, nullptr);
  EXPECT_DOUBLE_EQ(p.train_flops_per_sample, measured_train_flops(cfg));
  CovarModel<float> model(cfg);
  EXPECT_EQ(p.total_params, [&] {
    int64_t n = 0;
    for (const auto& e : model.arena().entries()) n += int64_t(e.numel);
    return n;
  }());
}
INSTANTIATE_TEST_SUITE_P(AllVariants, PlanFlops,
                         ::testing::Values(Case{"bridge", "unet"}, Case{"self", "resnet"}, Case{"cross", "unet"},
                                           Case{"none", "unet"}, Case{"none", "resnet"}),
                         [](const auto& info) { return info.param.coupling + "_" + info.param.head; });

TEST(PlanFlops, VideoOnlyAndRefinement) {
  ModelConfig cfg = testing::tiny_model("bridge", "unet");
  cfg.with_action = false;
  EXPECT_DOUBLE_EQ(plan_model(cfg, nullptr).train_flops_per_sample, measured_train_flops(cfg));

  const ModelConfig mc = testing::tiny_model("bridge", "unet");
  RefineConfig rc;
  rc.hidden = 16;
  rc.heads = 2;
  RefineModel<float> r(rc, mc);
  r.init_parameters(1);
  std::vector<float> coarse(size_t(mc.action_steps) * mc.action_dim, 0.1f),
      img(size_t(mc.tokens_per_frame()) * mc.patch_dim(), 0.2f);
  std::vector<int32_t> ids(mc.text.tokens, 2);
  std::vector<uint8_t> mask(mc.text.tokens, 1);
  reset_flop_count();
  r.forward(1, coarse.data(), img.data(), ids.data(), mask.data());
  std::vector<float> d(coarse.size(), 1.0f);
  r.backward(d.data());
  EXPECT_DOUBLE_EQ(plan_model(mc, &rc).refine_train_flops_per_sample, double(flop_count()));
}

}  // namespace
}  // namespace covar
