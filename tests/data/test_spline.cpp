#include <gtest/gtest.h>

#include <cmath>

#include "data/rollout.h"
#include "data/spline.h"

namespace covar::data {
namespace {

double cubic(double s, int d) {
  return d == 0 ? 0.3 - 0.5 * s + 0.2 * s * s - 0.01 * s * s * s : 2.0 + 0.7 * s * s * s;
}

// Acceptance: exact on cubic data (for any smoothing weight: cubics are the penalty's null space).
TEST(Spline, ExactOnCubicData) {
  const int n = 12, factor = 4;
  std::vector<double> y(n * 2);
  for (int i = 0; i < n; ++i)
    for (int d = 0; d < 2; ++d) y[i * 2 + d] = cubic(i, d);
  double scale = 0;
  for (double v : y) scale = std::max(scale, std::abs(v));
  for (double lambda : {1e-6, 1e-2, 1.0}) {
    SmoothingSpline sp(lambda);
    const std::vector<double> z = sp.resample(y.data(), n, 2, factor);
    ASSERT_EQ(z.size(), static_cast<size_t>(((n - 1) * factor + 1) * 2));
    for (int t = 0; t <= (n - 1) * factor; ++t)
      for (int d = 0; d < 2; ++d)
        ASSERT_NEAR(z[t * 2 + d], cubic(static_cast<double>(t) / factor, d), 1e-12 * scale * 1e3)
            << "lambda " << lambda << " t " << t;
  }
}

// Acceptance: a reused (symbolic) factorisation gives the same result as a fresh one.
TEST(Spline, ReusedFactorisationEqualsFresh) {
  const int n = 9, factor = 3;
  std::vector<double> y1(n * 3), y2(n * 3);
  for (int i = 0; i < n * 3; ++i) {
    y1[i] = std::sin(0.7 * i);
    y2[i] = std::cos(1.3 * i) + 0.1 * i;
  }
  SmoothingSpline reused(1e-3);
  reused.resample(y1.data(), n, 3, factor);
  reused.set_lambda(0.05);
  const std::vector<double> a = reused.resample(y2.data(), n, 3, factor);
  EXPECT_EQ(reused.symbolic_analyses(), 1);
  SmoothingSpline fresh(0.05);
  const std::vector<double> b = fresh.resample(y2.data(), n, 3, factor);
  EXPECT_EQ(a, b);  // bitwise
  y2.resize((n + 1) * 3, 0.5);
  reused.resample(y2.data(), n + 1, 3, factor);  // another size: one more analysis
  EXPECT_EQ(reused.symbolic_analyses(), 2);
}

TEST(Spline, SmallWeightInterpolatesLargeWeightSmooths) {
  const int n = 20, factor = 2;
  std::vector<double> y(n);
  for (int i = 0; i < n; ++i) y[i] = (i % 2 ? 1.0 : -1.0) + 0.1 * i;
  SmoothingSpline tight(1e-9), loose(10.0);
  const auto zt = tight.resample(y.data(), n, 1, factor), zl = loose.resample(y.data(), n, 1, factor);
  for (int i = 0; i < n; ++i) EXPECT_NEAR(zt[i * factor], y[i], 1e-3);
  auto rough = [](const std::vector<double>& z) {
    double s = 0;
    for (size_t k = 0; k + 4 < z.size(); ++k)
      s += std::pow(z[k] - 4 * z[k + 1] + 6 * z[k + 2] - 4 * z[k + 3] + z[k + 4], 2);
    return s;
  };
  EXPECT_LT(rough(zl), 0.01 * rough(zt));
}

TEST(Rollout, ExpertActionsSucceedAtControlRateAndThroughTheSpline) {
  const Sim sim;
  int ok_spline = 0;
  for (const TaskSpec& task : all_tasks()) {
    const SimState init = sim.reset(task, 21, 0, 0);
    const Demo d = run_expert(sim, task, init);
    ASSERT_TRUE(d.success);
    std::vector<float> a;
    for (const auto& row : d.actions)
      for (double v : row) a.push_back(static_cast<float>(v));
    const int rows = static_cast<int>(d.actions.size());
    ExecConfig exact;
    exact.binary_gripper = false;
    const RolloutResult r = rollout(sim, task, init, a.data(), rows, exact);
    EXPECT_TRUE(r.success) << task.name;
    EXPECT_EQ(r.frames, rows - 1);
    // Every second frame, brought back to the control rate by the spline.
    std::vector<float> sub;
    int sub_rows = 0;
    for (int t = 0; t < rows + 1; t += 2, ++sub_rows) {
      const int src = std::min(t, rows - 1);
      sub.insert(sub.end(), a.begin() + src * 4, a.begin() + src * 4 + 4);
    }
    ExecConfig half;
    half.action_stride = 2;
    half.hold_frames = 4;
    const RolloutResult rs = rollout(sim, task, init, sub.data(), sub_rows, half);
    ok_spline += rs.success;
  }
  EXPECT_GE(ok_spline, 13) << "of " << all_tasks().size();
  std::printf("spline rollouts at half rate: %d/%zu succeed\n", ok_spline, all_tasks().size());
}

TEST(Rollout, EvalEpisodesUseHeldOutInstructionsAndFreshScenes) {
  const Sim sim;
  const auto eval = make_eval_episodes(sim, {"drawer", "pick_red_block"}, 3, 4);
  ASSERT_EQ(eval.size(), 12u);
  for (const EvalEpisode& e : eval) {
    EXPECT_EQ(e.instruction, e.task->eval_instructions[0]);
    EXPECT_FALSE(Sim::success(*e.task, e.init));
    for (int k = 0; k < 4; ++k) EXPECT_NE(e.init.to_vector(), sim.reset(*e.task, 3, k, 0).to_vector());
    EXPECT_TRUE(run_expert(sim, *e.task, e.init).success);
  }
  const std::vector<float> obs = observation(sim, eval[0].init, 64, 64, 32, 32);
  ASSERT_EQ(obs.size(), 3u * 32 * 32);
  for (float v : obs) ASSERT_TRUE(v >= -1 && v <= 1);
}

}  // namespace

// Closed loop: K control frames of each plan, then a new plan from the state they reached.
TEST(Rollout, ClosedLoopReplansFromTheNewState) {
  const Sim sim;
  const auto eps = make_eval_episodes(sim, {"pick_red_block", "open_drawer"}, 5, 1, false);
  ASSERT_EQ(eps.size(), 2u);
  const int rows = 8, l = sim.action_dim(), K = 5;
  ExecConfig exec;
  exec.action_stride = 2;
  exec.replan_every = K;
  exec.max_frames = 23;  // 5 + 5 + 5 + 5 + 3
  // A plan that drifts every joint from the state it is given, so each plan depends on its state.
  auto plan_from = [&](const SimState& s, int round) {
    std::vector<float> p(size_t(rows) * l);
    for (int k = 0; k < rows; ++k) {
      for (int j = 0; j < sim.joints(); ++j) p[size_t(k) * l + j] = float(s.q[j] + 0.01 * k * (j + 1 + round));
      p[size_t(k) * l + l - 1] = float(s.gripper);
    }
    return p;
  };
  std::vector<std::vector<SimState>> seen(eps.size());
  std::vector<std::vector<int>> rounds(eps.size());
  const Planner planner = [&](int round, const std::vector<int>& which, const std::vector<SimState>& states,
                              std::vector<std::vector<float>>& plans) {
    for (size_t j = 0; j < which.size(); ++j) {
      seen[size_t(which[j])].push_back(states[j]);
      rounds[size_t(which[j])].push_back(round);
      plans[j] = plan_from(states[j], round);
    }
  };
  const auto res = run_episodes(sim, eps, rows, exec, planner);
  for (size_t i = 0; i < eps.size(); ++i) {
    ASSERT_EQ(res[i].plans, 5) << i;
    EXPECT_EQ(res[i].frames, 23);
    EXPECT_EQ(rounds[i], (std::vector<int>{0, 1, 2, 3, 4}));
    // Replay independently: each plan must have been made from the state its predecessor's first
    // K frames reached (not from the initial state, not from the end of the previous plan).
    SimState s = eps[i].init;
    SmoothingSpline spline;
    for (int r = 0; r < 5; ++r) {
      EXPECT_EQ(seen[i][size_t(r)].to_vector(), s.to_vector()) << "plan " << r << " of episode " << i;
      const std::vector<float> p = plan_from(s, r);
      const std::vector<double> c = plan_to_controls(p.data(), rows, l, exec, spline);
      const int todo = std::min(K, 23 - r * K);
      for (int t = 1; t <= todo; ++t) sim.step(s, std::vector<double>(c.begin() + t * l, c.begin() + (t + 1) * l));
    }
    EXPECT_EQ(res[i].final_state.to_vector(), s.to_vector());
    EXPECT_NE(seen[i][1].to_vector(), seen[i][0].to_vector());
  }
  // Open loop: one plan, executed whole, then held.
  exec.replan_every = 0;
  exec.hold_frames = 3;
  for (auto& v : seen) v.clear();
  const auto open = run_episodes(sim, eps, rows, exec, planner);
  for (size_t i = 0; i < eps.size(); ++i) {
    EXPECT_EQ(open[i].plans, 1);
    EXPECT_EQ(open[i].frames, (rows - 1) * 2 + 3);
    EXPECT_EQ(seen[i].size(), 1u);
  }
}

// A closed-loop episode stops once its task succeeds; the others go on.
TEST(Rollout, ClosedLoopStopsAtSuccessAndTheGripperIsABinaryCommand) {
  const Sim sim;
  const auto eps = make_eval_episodes(sim, {"turn_on_light"}, 2, 1, false);
  const Demo demo = run_expert(sim, *eps[0].task, eps[0].init);
  ASSERT_TRUE(demo.success);
  const int rows = 8, l = sim.action_dim(), stride = 2;
  ExecConfig exec;
  exec.action_stride = stride;
  exec.replan_every = 4;
  exec.max_frames = 200;
  std::vector<float> frames;
  for (const auto& row : demo.actions)
    for (double v : row) frames.push_back(float(v));
  const Planner expert = [&](int round, const std::vector<int>&, const std::vector<SimState>&,
                             std::vector<std::vector<float>>& plans) {
    plans[0].resize(size_t(rows) * l);
    const int t0 = std::min(int(demo.actions.size()) - 1, round * exec.replan_every);
    clip_action_rows(frames.data(), int(demo.actions.size()), l, t0, rows, stride, plans[0].data());
  };
  const auto res = run_episodes(sim, eps, rows, exec, expert);
  ASSERT_TRUE(res[0].success);
  EXPECT_EQ(res[0].frames, res[0].success_frame);  // stopped at the success
  EXPECT_LT(res[0].frames, 200);
  for (size_t r = 1; r < res[0].controls.size() / size_t(l); ++r) {
    const double g = res[0].controls[r * l + l - 1];
    EXPECT_TRUE(g == 0.0 || g == 1.0) << g;
  }
}
}  // namespace covar::data
