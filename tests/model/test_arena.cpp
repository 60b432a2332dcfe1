// ParamArena::borrow_params (model/arena.h): a model reads a lender's parameters where they lie,
// and anything that takes the arena's parameters to write ends the borrow.
#include <gtest/gtest.h>

#include <numeric>
#include <vector>

#include "model/arena.h"

namespace covar {
namespace {

TEST(ParamArena, BorrowedParametersAreReadWhereTheyLieUntilAWriterTakesThem) {
  ParamArena<float> a;
  const int w = a.add("w", {3, 5});
  const int b = a.add("b", {5});
  a.allocate();
  std::iota(a.params().begin(), a.params().end(), 1.0f);  // the arena's own values: 1, 2, ...
  std::vector<float> lent(a.size());
  std::iota(lent.begin(), lent.end(), 100.0f);
  ASSERT_FALSE(a.borrowed());

  a.borrow_params(lent.data());
  EXPECT_TRUE(a.borrowed());
  EXPECT_EQ(a.param(w), lent.data());  // no copy
  EXPECT_EQ(a.param(b), lent.data() + a.entry(b).offset);
  const ParamArena<float>& ca = a;
  EXPECT_EQ(ca.params().data(), lent.data());
  EXPECT_EQ(ca.params().size(), a.size());
  lent[a.entry(b).offset] = -7.0f;  // the lender's memory, as it is now
  EXPECT_EQ(a.param(b)[0], -7.0f);

  // A writer gets the arena's own buffer, with its values from before the borrow.
  const std::span<float> own = a.params();
  EXPECT_FALSE(a.borrowed());
  EXPECT_NE(own.data(), lent.data());
  EXPECT_EQ(own[0], 1.0f);
  EXPECT_EQ(a.param(b)[0], 1.0f + float(a.entry(b).offset));
}

TEST(ParamArenaDeathTest, BorrowingMemoryLessAlignedThanItsOwnBufferIsAnError) {
  ParamArena<float> a;
  a.add("w", {8});
  a.allocate();
  std::vector<float> lent(a.size() + 1);
  EXPECT_DEATH(a.borrow_params(lent.data() + 1), "borrow_params");
}

}  // namespace
}  // namespace covar
