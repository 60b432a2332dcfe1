// `covar ckpt inspect PATH` as a user runs it: a step dir, a run dir, a .safetensors file.
#include <gtest/gtest.h>

#include "checkpoints/checkpoint.h"
#include "checkpoints/weights_hash.h"
#include "core/file_io.h"
#include "tests/checkpoints/test_util.h"

namespace covar {
namespace {

using testing::slurp;
using testing::TempDir;

TEST(CkptInspect, PrintsStateTensorsAndWeightsHash) {
  TempDir d;
  ParamArena<float> a;
  a.add("video.blocks.0.mlp.fc1.weight", {8, 4});
  a.add("action.head.bias", {7});
  a.allocate();
  for (size_t i = 0; i < a.size(); ++i) a.params()[i] = 0.125f * static_cast<float>(i);
  TrainState st;
  st.step = 1000, st.stage = "cotrain", st.metrics = {{"loss", 0.5}};
  CheckpointManager(d / "run/checkpoints").save(a, nullptr, nullptr, st);
  const std::string hash = "weights_hash: " + hex64(weights_hash(a)) + "\n";

  for (const std::string& path : {(d / "run/checkpoints/step-00001000").string(), (d / "run").string(),
                                  (d / "run/checkpoints/step-00001000/model.safetensors").string()}) {
    SCOPED_TRACE(path);
    ASSERT_EQ(testing::run_process({COVAR_PATH, "ckpt", "inspect", path}, (d / "out").string(), (d / "err").string()),
              0)
        << slurp(d / "err");
    const std::string out = slurp(d / "out");
    EXPECT_NE(out.find(hash), std::string::npos) << out;
    EXPECT_NE(out.find("  video.blocks.0.mlp.fc1.weight  [8, 4]  F32\n"), std::string::npos) << out;
    EXPECT_NE(out.find("  action.head.bias  [7]  F32\n"), std::string::npos) << out;
    if (!path.ends_with(".safetensors")) {
      EXPECT_NE(out.find("step: 1000\n"), std::string::npos) << out;
      EXPECT_NE(out.find("stage: cotrain\n"), std::string::npos) << out;
      EXPECT_NE(out.find("metrics: loss=0.5\n"), std::string::npos) << out;
    }
  }
  std::filesystem::remove(d / "run/checkpoints/step-00001000/DONE");
  EXPECT_EQ(testing::run_process({COVAR_PATH, "ckpt", "inspect", (d / "run").string()}, (d / "out").string(),
                                 (d / "err").string()),
            1);
  const std::string err = slurp(d / "err");
  EXPECT_NE(err.find("no valid checkpoint"), std::string::npos) << err;
}

}  // namespace
}  // namespace covar
