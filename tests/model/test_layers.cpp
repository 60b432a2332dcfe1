#include <gtest/gtest.h>
#include "model/layers.h"
TEST(Build, Compiles) { EXPECT_EQ(1, 1); }
