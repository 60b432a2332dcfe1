#include <gtest/gtest.h>

#include <algorithm>
#include <set>
#include <sstream>

#include <map>
#include <opencv2/core.hpp>

#include "data/sim.h"

namespace covar::data {
namespace {

// Acceptance: the scripted expert succeeds in >= 98% of 200 seeded episodes per task group.
TEST(Sim, ExpertSucceedsPerTaskGroup) {
  const Sim sim;
  std::map<std::string, std::vector<const TaskSpec*>> groups;
  for (const TaskSpec& t : all_tasks()) groups[group_name(t.group)].push_back(&t);
  ASSERT_EQ(groups.size(), 5u);
  for (const auto& [group, tasks] : groups) {
    int ok = 0;
    for (int e = 0; e < 200; ++e) {
      const TaskSpec& task = *tasks[e % tasks.size()];
      const Demo d = run_expert(sim, task, sim.reset(task, 1234, e, 0));
      EXPECT_FALSE(Sim::success(task, d.states.front())) << task.name << " episode " << e;
      ok += d.success;
    }
    EXPECT_GE(ok, 196) << group;
    std::printf("expert %-8s %d/200\n", group.c_str(), ok);
  }
}

TEST(Sim, ActionsStartWithInitialJointStateAndReplay) {
  const Sim sim;
  for (const TaskSpec& task : all_tasks()) {
    const SimState start = sim.reset(task, 7, 3, 0);
    const Demo d = run_expert(sim, task, start);
    ASSERT_EQ(d.actions.size(), d.states.size());
    for (int j = 0; j < sim.joints(); ++j) EXPECT_EQ(d.actions[0][j], start.q[j]);
    // Replaying the actions from the start state reproduces the states exactly.
    SimState s = start;
    for (size_t t = 1; t < d.actions.size(); ++t) sim.step(s, d.actions[t]);
    EXPECT_EQ(s.to_vector(), d.states.back().to_vector()) << task.name;
    EXPECT_TRUE(Sim::success(task, s)) << task.name;
  }
}

// End-effector actions (SimConfig::action_space = "ee"): (x, y, gripper), a0 = fk(q0); executed
// by IK from the current joints, the demo's actions replay to success on every task, ending
// where the expert ended. The expert itself moves the same way in both spaces.
TEST(Sim, EndEffectorActionsStartAtTheEndEffectorAndReplay) {
  SimConfig c;
  c.action_space = "ee";
  const Sim sim(c), joint_sim;
  ASSERT_EQ(sim.action_dim(), 3);
  for (const TaskSpec& task : all_tasks()) {
    const SimState start = sim.reset(task, 7, 3, 0);
    const Demo d = run_expert(sim, task, start);
    const Demo dj = run_expert(joint_sim, task, start);
    EXPECT_EQ(d.states.back().to_vector(), dj.states.back().to_vector()) << task.name;
    ASSERT_EQ(d.actions[0].size(), 3u);
    const Vec2 e0 = sim.fk(start.q);
    EXPECT_EQ(d.actions[0][0], e0.x);
    EXPECT_EQ(d.actions[0][1], e0.y);
    EXPECT_EQ(d.actions[0][2], start.gripper);
    SimState s = start;
    for (size_t t = 1; t < d.actions.size(); ++t) sim.step(s, d.actions[t]);
    EXPECT_TRUE(Sim::success(task, s)) << task.name;
    const Vec2 got = sim.fk(s.q), want = sim.fk(d.states.back().q);
    EXPECT_NEAR(got.x, want.x, 1e-3) << task.name;
    EXPECT_NEAR(got.y, want.y, 1e-3) << task.name;
  }
}

TEST(Sim, PureFunctionOfSeed) {
  const Sim sim;
  const TaskSpec& t = find_task("pick_red_block");
  EXPECT_EQ(sim.reset(t, 5, 1, 0).to_vector(), sim.reset(t, 5, 1, 0).to_vector());
  EXPECT_NE(sim.reset(t, 5, 1, 0).to_vector(), sim.reset(t, 6, 1, 0).to_vector());
  EXPECT_NE(sim.reset(t, 5, 1, 0).to_vector(), sim.reset(t, 5, 2, 0).to_vector());
  const SimState s = sim.reset(t, 5, 1, 0);
  EXPECT_EQ(SimState::from_vector(s.to_vector(), 3).to_vector(), s.to_vector());
}

// scenes = "shared": episode k of every task starts from one scene, except for what the task
// itself requires (a closed drawer to open, a clear path for a push); "per_task" (the default):
// each task its own. With shared scenes the three picks of an episode differ only in the target.
TEST(Sim, SharedScenesGiveEveryTaskOfAnEpisodeTheSameLayout) {
  SimConfig sc;
  sc.scenes = "shared";
  const Sim shared(sc);
  const Sim per_task;
  auto blocks = [](const SimState& s) {
    std::vector<double> v;
    for (const Vec2& b : s.blocks) v.insert(v.end(), {b.x, b.y});
    return v;
  };
  const TaskSpec &red = find_task("pick_red_block"), &blue = find_task("pick_blue_block");
  const TaskSpec &open = find_task("open_drawer"), &close = find_task("close_drawer");
  const TaskSpec& on = find_task("turn_on_light");
  int push_shared = 0;
  for (uint64_t e = 0; e < 20; ++e) {
    const SimState r = shared.reset(red, 9, e, 0), b = shared.reset(blue, 9, e, 0);
    EXPECT_EQ(r.to_vector(), b.to_vector()) << "episode " << e;
    const SimState o = shared.reset(open, 9, e, 0), c = shared.reset(close, 9, e, 0);
    EXPECT_EQ(blocks(o), blocks(r)) << "episode " << e;
    EXPECT_EQ(o.q, r.q) << "episode " << e;
    EXPECT_LE(o.drawer, 0.03) << "open_drawer starts closed";
    EXPECT_GE(c.drawer, 0.12) << "close_drawer starts open";
    EXPECT_EQ(shared.reset(on, 9, e, 0).light, false) << "turn_on_light starts dark";
    push_shared += blocks(shared.reset(find_task("push_red_block_left"), 9, e, 0)) == blocks(r);
    // Per-task scenes differ between tasks (and shared scenes still differ between episodes).
    EXPECT_NE(blocks(per_task.reset(red, 9, e, 0)), blocks(per_task.reset(blue, 9, e, 0)));
    EXPECT_NE(blocks(r), blocks(shared.reset(red, 9, e + 1, 0)));
  }
  // A push keeps the shared layout whenever the target's path is clear in it.
  EXPECT_GT(push_shared, 0);
}

TEST(Sim, TasksHaveParaphrasesAndUnknownTaskFails) {
  for (const TaskSpec& t : all_tasks()) {
    EXPECT_GE(t.train_instructions.size() + t.eval_instructions.size(), 3u);
    EXPECT_GE(t.eval_instructions.size(), 1u);
  }
  // Held-out phrasings are new orders and combinations of training words (docs/datasets.md).
  std::set<std::string> vocab;
  auto words = [](const std::string& s) {
    std::vector<std::string> w;
    std::istringstream in(s);
    for (std::string x; in >> x;) w.push_back(x);
    return w;
  };
  for (const TaskSpec& t : all_tasks())
    for (const auto& s : t.train_instructions)
      for (const auto& w : words(s)) vocab.insert(w);
  for (const TaskSpec& t : all_tasks())
    for (const auto& s : t.eval_instructions) {
      EXPECT_EQ(std::count(t.train_instructions.begin(), t.train_instructions.end(), s), 0) << s;
      for (const auto& w : words(s))
        EXPECT_TRUE(vocab.count(w)) << "'" << w << "' of '" << s << "' never occurs in training";
    }
  EXPECT_EQ(expand_tasks({"drawer"}).size(), 2u);
  EXPECT_EQ(expand_tasks({"push"}).size(), 6u);
  try {
    find_task("open_drawr");
    FAIL();
  } catch (const std::exception& e) {
    EXPECT_NE(std::string(e.what()).find("did you mean 'open_drawer'"), std::string::npos);
  }
}

TEST(Sim, SixJointArmStillWorks) {
  SimConfig c;
  c.joints = 6;  // L = 7, the bench model's action dims
  const Sim sim(c);
  int ok = 0, n = 0;
  for (const TaskSpec& task : all_tasks())
    for (int e = 0; e < 4; ++e, ++n) ok += run_expert(sim, task, sim.reset(task, 9, e, 0)).success;
  EXPECT_GE(ok, n - 1);
}

TEST(Sim, RendersAnyResolution) {
  const Sim sim;
  const SimState s = sim.reset(find_task("open_drawer"), 1, 0, 0);
  for (auto [h, w] : {std::pair{64, 64}, {32, 48}, {200, 200}}) {
    cv::Mat img;
    sim.render(s, h, w, img);
    EXPECT_EQ(img.rows, h);
    EXPECT_EQ(img.cols, w);
    EXPECT_EQ(img.type(), CV_8UC3);
  }
}

}  // namespace
}  // namespace covar::data
