// The model's scratch (model/workspace.h): nested frames get fresh memory by construction, a
// stack shared by two threads at once is caught, each pool thread has its own stack, and a
// warm model step borrows without allocating.
#include <gtest/gtest.h>

#include <cstdint>
#include <set>
#include <thread>
#include <vector>

#include "core/parallel.h"
#include "model/flow.h"
#include "model/workspace.h"
#include "tiny_config.h"

namespace covar {
namespace {

TEST(Workspace, NestedFramesGetDisjointMemoryAndGiveItBack) {
  Workspace ws;
  float* outer_first = nullptr;
  {
    Workspace::Frame outer(ws);
    outer_first = outer.take<float>(100);
    for (int i = 0; i < 100; ++i) outer_first[i] = float(i);
    {
      Workspace::Frame inner(ws);  // a nested call: its memory lies above the outer frame's
      float* in = inner.zeros<float>(100);
      EXPECT_GE(in, outer_first + 100);
      for (int i = 0; i < 100; ++i) EXPECT_EQ(in[i], 0.0f);
      for (int i = 0; i < 100; ++i) in[i] = -1.0f;
    }
    for (int i = 0; i < 100; ++i) ASSERT_EQ(outer_first[i], float(i)) << "the inner frame wrote over the outer one";
    Workspace::Frame again(ws);  // the inner frame's memory is given back: taken again, same place
    EXPECT_EQ(again.take<float>(1), outer_first + 112);  // 100 floats rounded up to 64 bytes
  }
  Workspace::Frame fresh(ws);
  EXPECT_EQ(fresh.take<float>(1), outer_first);
  EXPECT_EQ(reinterpret_cast<uintptr_t>(outer_first) % 64, 0u);
}

TEST(Workspace, GrowthKeepsEarlierMemoryAndSettlesIntoOneBlock) {
  Workspace ws;
  const int64_t big = 3 << 20;  // floats: 12 MiB, past the first block
  {
    Workspace::Frame f(ws);
    int32_t* a = f.take<int32_t>(1000);
    for (int i = 0; i < 1000; ++i) a[i] = i * 7;
    float* b = f.take<float>(big);  // a new block; a stays where it is
    b[big - 1] = 1.0f;
    float* c = f.take<float>(big);
    c[0] = 2.0f;
    for (int i = 0; i < 1000; ++i) ASSERT_EQ(a[i], i * 7);
    EXPECT_GT(ws.blocks(), 1);
  }
  EXPECT_EQ(ws.blocks(), 1);  // the empty stack became one block of the high-water size
  const size_t settled = ws.capacity();
  EXPECT_GE(settled, size_t(2 * big * sizeof(float)));
  for (int round = 0; round < 3; ++round) {  // the same needs again: no growth
    Workspace::Frame f(ws);
    f.take<int32_t>(1000);
    f.take<float>(big);
    f.take<float>(big);
    EXPECT_EQ(ws.blocks(), 1);
  }
  EXPECT_EQ(ws.capacity(), settled);
}

TEST(WorkspaceDeathTest, OneStackUsedByTwoThreadsAtOnceIsCaught) {
  ::testing::FLAGS_gtest_death_test_style = "threadsafe";
  Workspace ws;
  EXPECT_DEATH(
      {
        Workspace::Frame mine(ws);
        // Not a pool helper: thread_index() is 0, the same stack as the frame still open here.
        std::thread other([&] { Workspace::Frame theirs(ws); });
        other.join();
      },
      "used by two threads at once");
}

TEST(Workspace, ParallelTasksBorrowFromTheirOwnThreadsStack) {
  set_num_threads(2);
  Workspace ws;
  std::vector<const void*> where(64);
  std::vector<int> index(64);
  parallel_for(64, [&](int i) {
    Workspace::Frame f(ws);
    float* p = f.take<float>(256);
    for (int k = 0; k < 256; ++k) p[k] = float(i);  // another thread's task on this memory would show
    where[i] = p;
    index[i] = thread_index();
    for (int k = 0; k < 256; ++k) ASSERT_EQ(p[k], float(i));
  });
  set_num_threads(1);
  std::set<const void*> by_thread[2];
  for (int i = 0; i < 64; ++i) {
    ASSERT_GE(index[i], 0);
    ASSERT_LT(index[i], 2);
    by_thread[index[i]].insert(where[i]);
  }
  // Each thread's tasks reuse that thread's one place; the two threads' places differ.
  for (int t = 0; t < 2; ++t) EXPECT_LE(by_thread[t].size(), 1u);
  if (!by_thread[0].empty() && !by_thread[1].empty()) {
    EXPECT_NE(*by_thread[0].begin(), *by_thread[1].begin());
  }
}

// A model step borrows all its scratch from the arena's workspace; once warm, a step neither
// grows it nor leaves a frame open.
TEST(Workspace, WarmModelStepsBorrowWithoutGrowing) {
  for (const char* coupling : {"bridge", "self", "cross", "none"}) {
    SCOPED_TRACE(coupling);
    const ModelConfig cfg = testing::tiny_model(coupling, "unet");
    CovarModel<float> model(cfg);
    model.init_parameters(1);
    testing::TinyBatch batch(cfg, 2, 100);
    FlowConfig flow;
    flow_train_shard(model, flow, batch.samples, 2, 5, 1, 0);
    const size_t warm = model.arena().workspace().capacity();
    const int blocks = model.arena().workspace().blocks();
    EXPECT_GT(warm, 0u);
    EXPECT_EQ(blocks, 1);
    for (uint64_t step = 1; step < 4; ++step) flow_train_shard(model, flow, batch.samples, 2, 5, 1, step);
    EXPECT_EQ(model.arena().workspace().capacity(), warm);
    EXPECT_EQ(model.arena().workspace().blocks(), blocks);
  }
}

}  // namespace
}  // namespace covar
