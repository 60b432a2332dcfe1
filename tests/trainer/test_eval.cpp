// Evaluation through the `covar` binary: the oracle's table (the expert's actions through the
// action path), both phrasing sets in one table, and closed-loop evaluation that is the same for
// any worker count. Every process is reaped by its PID (tests/testing/process.h).
#include <gtest/gtest.h>

#include <unistd.h>
#include <cmath>
#include <fstream>
#include <map>
#include <nlohmann/json.hpp>

#include <filesystem>
#include <regex>
#include <string>
#include <vector>

#include "testing/process.h"

namespace {
namespace fs = std::filesystem;

const std::string kCovar = COVAR_BINARY;
const std::string kTiny = std::string(COVAR_SOURCE_DIR) + "/configs/tiny.toml";

using covar::testing::temp_dir;

int run(const std::vector<std::string>& args, const fs::path& out) {
  return covar::testing::wait_process(covar::testing::spawn_process(kCovar, args, out, {}), 180, "covar");
}
std::string read(const fs::path& p) {
  return covar::testing::read_file(p);
}

int count(const std::string& text, const std::string& what) {
  int n = 0;
  for (size_t p = text.find(what); p != std::string::npos; p = text.find(what, p + 1)) ++n;
  return n;
}

class Eval : public ::testing::Test {
 protected:
  static void SetUpTestSuite() { covar::testing::become_subreaper(); }
  void TearDown() override { covar::testing::reap_children(); }
};

TEST_F(Eval, OracleTableOnTheTinyConfig) {
  const fs::path dir = temp_dir("oracle");
  // Closed loop at stride 2: the action path loses nothing, every scene succeeds.
  ASSERT_EQ(run({"eval", "--oracle", kTiny, "--episodes", "1", "data.clip.action_stride=2", "eval.replan_every=4"},
                dir / "o.txt"),
            0)
      << read(dir / "o.txt");
  const std::string t = read(dir / "o.txt");
  EXPECT_NE(t.find("Oracle"), std::string::npos) << t;
  EXPECT_NE(t.find("closed loop, replanning every 4 frames"), std::string::npos) << t;
  EXPECT_EQ(count(t, "| task group | training phrasings | held-out phrasings |"), 1) << t;
  for (const char* g : {"| drawer |", "| cabinet |", "| light |", "| pick |", "| push |"})
    EXPECT_EQ(count(t, g), 1) << g;
  EXPECT_EQ(count(t, "| 1.00 (2/2) | 1.00 (2/2) |"), 3) << t;  // drawer, cabinet, light: 2 tasks each
  EXPECT_NE(t.find("| **all** | **1.00** (15/15) | **1.00** (15/15) |"), std::string::npos) << t;
  // End-effector actions through the same path: every scene too.
  ASSERT_EQ(run({"eval", "--oracle", kTiny, "--episodes", "1", "data.clip.action_stride=2", "eval.replan_every=4",
                 "data.generate.action_space=ee", "model.action_dim=3"},
                dir / "oe.txt"),
            0)
      << read(dir / "oe.txt");
  EXPECT_NE(read(dir / "oe.txt").find("| **all** | **1.00** (15/15) | **1.00** (15/15) |"), std::string::npos)
      << read(dir / "oe.txt");
  // The tiny config's own path (stride 6, open loop) is coarser: the oracle shows what it costs,
  // and the table has the same rows.
  ASSERT_EQ(run({"eval", "--oracle", kTiny, "--episodes", "1", "--phrasings", "train"}, dir / "o2.txt"), 0)
      << read(dir / "o2.txt");
  const std::string t2 = read(dir / "o2.txt");
  EXPECT_NE(t2.find("(open loop)"), std::string::npos) << t2;
  EXPECT_EQ(count(t2, "held-out"), 0) << t2;
  std::smatch m;
  ASSERT_TRUE(std::regex_search(t2, m, std::regex(R"(\| \*\*all\*\* \| \*\*[0-9.]+\*\* \((\d+)/15\) \|)"))) << t2;
  // Bad input: one line, non-zero exit.
  EXPECT_NE(run({"eval", "--oracle", (dir / "missing.toml").string()}, dir / "o3.txt"), 0);
  EXPECT_NE(read(dir / "o3.txt").find("missing"), std::string::npos) << read(dir / "o3.txt");
  EXPECT_NE(run({"eval", "--oracle", kTiny, "eval.no_such_key=1"}, dir / "o4.txt"), 0);
  EXPECT_NE(read(dir / "o4.txt").find("no_such_key"), std::string::npos) << read(dir / "o4.txt");
  fs::remove_all(dir);
}

// Closed-loop evaluation replans in the coordinator from the run's weights: the same success
// tables whatever the worker count; and the table shows both phrasing sets once.
TEST_F(Eval, ClosedLoopEvaluationIsTheSameForAnyWorkerCount) {
  const fs::path dir = temp_dir("closed-loop");
  auto train = [&](const std::string& w) {
    return run({"train", kTiny, "--workers", w, "--run-dir", (dir / ("w" + w)).string(), "eval.replan_every=4",
                "eval.max_frames=24"},
               dir / ("w" + w + ".txt"));
  };
  ASSERT_EQ(train("0"), 0) << read(dir / "w0.txt");
  ASSERT_EQ(train("2"), 0) << read(dir / "w2.txt");
  const auto a = nlohmann::json::parse(read(dir / "w0" / "eval" / "latest.json"));
  const auto b = nlohmann::json::parse(read(dir / "w2" / "eval" / "latest.json"));
  EXPECT_EQ(a["mode"], "closed loop, replanning every 4 frames");
  ASSERT_TRUE(a["success"].contains("train") && a["success"].contains("held_out")) << a.dump();
  EXPECT_EQ(a["success"], b["success"]);
  EXPECT_EQ(a["success_refined"], b["success_refined"]);
  EXPECT_EQ(a["success"]["train"]["all"]["trials"], 15);
  // The image-sensitivity probe ran on the validation clips: the same for both worker counts, and
  // positive (even the tiny model's actions move when its condition frame is another clip's).
  ASSERT_TRUE(a.contains("image_sensitivity")) << a.dump();
  EXPECT_EQ(a["image_sensitivity"], b["image_sensitivity"]);
  EXPECT_GT(a["image_sensitivity"].get<double>(), 0.0);
  EXPECT_TRUE(std::isfinite(a["image_sensitivity"].get<double>()));
  // And the instruction probe: the same for both, finite, and not negative.
  ASSERT_TRUE(a.contains("instruction_sensitivity")) << a.dump();
  EXPECT_EQ(a["instruction_sensitivity"], b["instruction_sensitivity"]);
  EXPECT_GE(a["instruction_sensitivity"].get<double>(), 0.0);
  EXPECT_TRUE(std::isfinite(a["instruction_sensitivity"].get<double>()));
  const std::string md = read(dir / "w0" / "eval" / "latest.md");
  EXPECT_EQ(count(md,
                  "| task group | training phrasings | held-out phrasings | training phrasings, refined | "
                  "held-out phrasings, refined |"),
            1)
      << md;
  // Per-rollout records beside the table: one per scene, phrasing set and model, adding up to it;
  // each executed closed loop from its scene's initial state, at most max_frames frames.
  const int64_t step = a["step"].get<int64_t>();
  char name[64];
  std::snprintf(name, sizeof name, "step-%08lld-episodes.jsonl", static_cast<long long>(step));
  std::ifstream in(dir / "w0" / "eval" / name);
  ASSERT_TRUE(in) << "no episodes file";
  std::map<std::string, int> ok;
  int lines = 0;
  for (std::string line; std::getline(in, line); ++lines) {
    const auto e = nlohmann::json::parse(line);
    const std::string key = e["set"].get<std::string>() + (e["refined"].get<bool>() ? "+refined" : "");
    ok[key] += e["success"].get<bool>();
    EXPECT_LE(e["frames"].get<int>(), 24);
    EXPECT_GE(e["plans"].get<int>(), 1);
    const size_t L = 4;
    EXPECT_EQ(e["controls"].size(), (e["frames"].get<size_t>() + 1) * L);
    EXPECT_EQ(e["controls"][0], e["init_state"][0]);  // row 0 = a0: the scene's first joint
  }
  EXPECT_EQ(lines, 60);  // 15 scenes x 2 phrasing sets x (model, refined)
  EXPECT_EQ(ok["train"], a["success"]["train"]["all"]["successes"].get<int>());
  EXPECT_EQ(ok["held_out+refined"], a["success_refined"]["held_out"]["all"]["successes"].get<int>());
  fs::remove_all(dir);
}

}  // namespace
