// Exact resume, single process: 2K steps uninterrupted vs K steps, checkpoint, a NEW process
// resumes for K more -> identical weights_hash (model, EMA), optimizer file and losses.
#include <gtest/gtest.h>

#include <cstdlib>

#include "checkpoints/safetensors.h"
#include "checkpoints/weights_hash.h"
#include "core/file_io.h"
#include "tests/checkpoints/test_util.h"

namespace covar {
namespace {

using testing::run_process;
using testing::slurp;
using testing::TempDir;

constexpr int kK = 20;

int toy(const TempDir& run, int stop, const char* mode, const std::string& losses, const std::string& out,
        const std::string& err = "") {
  return run_process({TOY_TRAIN_PATH, run.path().string(), std::to_string(2 * kK), std::to_string(stop), mode, losses},
                     out, err);
}

TEST(Resume, NewProcessContinuesBitForBit) {
  TempDir a, b, logs;
  ASSERT_EQ(toy(a, 2 * kK, "fresh", (logs / "a.losses").string(), (logs / "a.out").string()), 0);
  ASSERT_EQ(toy(b, kK, "fresh", (logs / "b.losses").string(), (logs / "b1.out").string()), 0);
  ASSERT_EQ(toy(b, 2 * kK, "resume", (logs / "b.losses").string(), (logs / "b2.out").string()), 0);

  const std::string la = slurp(logs / "a.losses"), lb = slurp(logs / "b.losses");
  EXPECT_EQ(std::count(la.begin(), la.end(), '\n'), 2 * kK);
  EXPECT_EQ(la, lb);  // every step's loss, grad norm and lr, as exact hex floats
  const std::string oa = slurp(logs / "a.out"), ob = slurp(logs / "b2.out");
  EXPECT_NE(oa.find("weights_hash: "), std::string::npos);
  EXPECT_NE(oa.find("skipped: 1"), std::string::npos) << oa;  // the NaN step, also after resume
  EXPECT_EQ(oa, ob);

  // The final checkpoints agree file for file (optimizer moments and step counts included),
  // and weights_hash of model.safetensors equals the in-memory hash the program printed.
  for (const char* f : {"model.safetensors", "ema.safetensors", "optimizer.safetensors"}) {
    const auto fa = SafetensorsFile::read(a / ("checkpoints/step-00000040/" + std::string(f)));
    const auto fb = SafetensorsFile::read(b / ("checkpoints/step-00000040/" + std::string(f)));
    EXPECT_EQ(weights_hash(fa), weights_hash(fb)) << f;
  }
  const auto model = SafetensorsFile::read(a / "checkpoints/step-00000040/model.safetensors");
  EXPECT_NE(oa.find("weights_hash: " + hex64(weights_hash(model))), std::string::npos);
  // And it actually trained: the mean loss of the last 5 steps is below that of the first 5.
  std::vector<double> loss;
  for (size_t pos = 0; pos < la.size(); pos = la.find('\n', pos) + 1)
    loss.push_back(std::strtod(la.c_str() + la.find(' ', pos) + 1, nullptr));
  ASSERT_EQ(loss.size(), 2u * kK);
  double first = 0, last = 0;
  for (int i = 0; i < 5; ++i) first += loss[i], last += loss[loss.size() - 1 - i];
  EXPECT_LT(last, first);
}

TEST(Resume, FreshStartInARunWithCheckpointsIsRefused) {
  TempDir a, logs;
  ASSERT_EQ(toy(a, 10, "fresh", (logs / "l").string(), (logs / "o").string()), 0);
  EXPECT_EQ(toy(a, 20, "fresh", (logs / "l").string(), (logs / "o").string(), (logs / "e").string()), 1);
  const std::string err = slurp(logs / "e");
  EXPECT_NE(err.find("--resume"), std::string::npos) << err;
  EXPECT_EQ(std::count(err.begin(), err.end(), '\n'), 1) << err;
}

}  // namespace
}  // namespace covar
