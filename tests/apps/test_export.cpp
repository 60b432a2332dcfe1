// Policy bundles (issue 19, docs/export.md): `covar export` of a tiny trained run, then `covar
// sample` and `covar eval` of the bundle with the dataset moved away give what the run gives,
// bitwise; bad bundles and bad starts are one-line errors; a failed export leaves nothing.
// Every process is reaped by its PID (tests/testing/process.h).
#include <gtest/gtest.h>

#include <nlohmann/json.hpp>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <map>
#include <set>
#include <sstream>
#include <string>
#include <vector>

#include "core/error.h"
#include "core/file_io.h"
#include "data/embeddings.h"
#include "data/sim.h"
#include "testing/faulty_fs.h"
#include "testing/process.h"
#include "testing/text_embeddings.h"
#include "trainer/bundle.h"

namespace {
namespace fs = std::filesystem;

const std::string kCovar = COVAR_BINARY;
const std::string kTiny = std::string(COVAR_SOURCE_DIR) + "/configs/tiny.toml";

int run(const std::vector<std::string>& args, const fs::path& out) {
  return covar::testing::wait_process(covar::testing::spawn_process(kCovar, args, out, {}), 180, "covar");
}
std::string read(const fs::path& p) {
  return covar::testing::read_file(p);
}

// The last line of a command's output (its error, for a failure).
std::string last_line(const fs::path& p) {
  std::string t = read(p);
  while (!t.empty() && t.back() == '\n') t.pop_back();
  const size_t nl = t.rfind('\n');
  return nl == std::string::npos ? t : t.substr(nl + 1);
}

// The success table of an evaluation's Markdown (the lines starting with "| ").
std::string table(const std::string& md) {
  std::string out;
  std::stringstream ss(md);
  for (std::string line; std::getline(ss, line);)
    if (line.starts_with("| ") || line.starts_with("## ")) out += line + "\n";
  return out;
}

std::vector<std::string> leftovers(const fs::path& dir) {
  std::vector<std::string> out;
  for (const auto& e : fs::directory_iterator(dir))
    if (e.path().filename().string().find(".tmp-") != std::string::npos) out.push_back(e.path().string());
  return out;
}

class Export : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    covar::testing::become_subreaper();
    dir_ = covar::testing::temp_dir("export");
    ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", (dir_ / "run").string()}, dir_ / "train.txt"), 0)
        << read(dir_ / "train.txt");
  }
  static void TearDownTestSuite() { fs::remove_all(dir_); }
  void TearDown() override { covar::testing::reap_children(); }
  static fs::path dir_;
};
fs::path Export::dir_;

TEST_F(Export, BundleSamplesAndEvaluatesAsTheRunWithoutTheDataset) {
  const fs::path d = dir_, rund = d / "run", b = d / "bundle";
  ASSERT_EQ(run({"export", rund.string(), "--out", b.string()}, d / "x.txt"), 0) << read(d / "x.txt");
  EXPECT_NE(read(d / "x.txt").find("exported step 10 (refine, ema weights"), std::string::npos) << read(d / "x.txt");
  // The manifest lists every file with its size and XXH3-64; nothing else is in the bundle.
  const auto m = nlohmann::json::parse(read(b / "manifest.json"));
  EXPECT_EQ(m["format"], "covar-bundle");
  EXPECT_EQ(m["step"], 10);
  EXPECT_EQ(m["weights"], "ema");  // the tiny run has EMA and ema.use_for_inference (default)
  std::set<std::string> listed;
  for (const auto& [name, want] : m["files"].items()) {
    const covar::FileDigest dg = covar::digest_file(b / name);
    EXPECT_EQ(want["size"].get<uint64_t>(), dg.size) << name;
    EXPECT_EQ(want["xxh3"].get<std::string>(), covar::hex64(dg.xxh3)) << name;
    listed.insert(name);
  }
  EXPECT_EQ(listed, (std::set<std::string>{"config.toml", "policy.json", "model.safetensors", "refine.safetensors"}));
  size_t files = 0;
  for (const auto& e : fs::directory_iterator(b)) files += e.is_regular_file();
  EXPECT_EQ(files, listed.size() + 1);  // + manifest.json
  // The weights are those `covar eval` uses: the EMA of the final co-training and refine stages.
  ASSERT_EQ(run({"ckpt", "inspect", (rund / "stages" / "cotrain").string()}, d / "ci.txt"), 0);
  EXPECT_NE(read(d / "ci.txt").find("ema_weights_hash: " + m["weights_hash"].get<std::string>()), std::string::npos)
      << read(d / "ci.txt") << m.dump();
  ASSERT_EQ(run({"ckpt", "inspect", (rund / "stages" / "refine").string()}, d / "cr.txt"), 0);
  EXPECT_NE(read(d / "cr.txt").find("ema_weights_hash: " + m["refine_weights_hash"].get<std::string>()),
            std::string::npos)
      << read(d / "cr.txt");
  // The run's sample and evaluation, with its dataset.
  const std::vector<std::string> args = {"--scene", "3", "--seed", "5", "--control-rate", "10"};
  auto sample = [&](const fs::path& src, const std::string& out, std::vector<std::string> more) {
    std::vector<std::string> a = {"sample", src.string(), "--out", (d / out).string()};
    a.insert(a.end(), more.begin(), more.end());
    return run(a, d / (out + ".txt"));
  };
  ASSERT_EQ(sample(rund, "s_run", args), 0) << read(d / "s_run.txt");
  ASSERT_EQ(run({"eval", rund.string(), "--clips", "0", "--episodes", "1"}, d / "e_run.txt"), 0)
      << read(d / "e_run.txt");
  // Without the dataset: the run cannot sample, the bundle can, and gives the same bits.
  fs::rename(rund / "data", d / "data.moved");
  EXPECT_NE(sample(rund, "s_run2", args), 0);
  EXPECT_NE(last_line(d / "s_run2.txt").find("no such file or directory"), std::string::npos) << read(d / "s_run2.txt");
  ASSERT_EQ(sample(b, "s_b", args), 0) << read(d / "s_b.txt");
  for (const char* f : {"actions.npy", "actions_refined.npy", "actions_control.csv", "state.csv", "clip.txt"}) {
    ASSERT_TRUE(fs::exists(d / "s_b" / f)) << f;
    EXPECT_EQ(read(d / "s_run" / f), read(d / "s_b" / f)) << f;
  }
  EXPECT_EQ(read(d / "s_b" / "clip.txt"),
            "slide the door to the right\n");  // scene 3's own instruction
  // The same frame and state given as an image file and a joint state: the same bits again.
  ASSERT_EQ(sample(b, "s_img",
                   {"--image", (d / "s_b" / "observation.png").string(), "--state", last_line(d / "s_b" / "state.csv"),
                    "--instruction", "slide the door to the right", "--seed", "5"}),
            0)
      << read(d / "s_img.txt");
  EXPECT_EQ(read(d / "s_img" / "actions.npy"), read(d / "s_b" / "actions.npy"));
  EXPECT_EQ(read(d / "s_img" / "actions_refined.npy"), read(d / "s_b" / "actions_refined.npy"));
  // Another seed gives other actions (the comparison above can fail).
  ASSERT_EQ(sample(b, "s_b6", {"--scene", "3", "--seed", "6"}), 0) << read(d / "s_b6.txt");
  EXPECT_NE(read(d / "s_b6" / "actions.npy"), read(d / "s_b" / "actions.npy"));
  // Rollout success of the bundle on its own simulator scenes: the run's table.
  ASSERT_EQ(run({"eval", b.string(), "--episodes", "1"}, d / "e_b.txt"), 0) << read(d / "e_b.txt");
  const std::string tb = table(read(d / "e_b.txt"));
  EXPECT_NE(tb.find("| **all** |"), std::string::npos) << read(d / "e_b.txt");
  EXPECT_EQ(tb, table(read(d / "e_run.txt")));
  EXPECT_NE(read(d / "e_b.txt").find("Weights: ema (weights_hash " + m["weights_hash"].get<std::string>() + ")"),
            std::string::npos)
      << read(d / "e_b.txt");
  fs::rename(d / "data.moved", rund / "data");
}

TEST_F(Export, BadInputIsOneLine) {
  const fs::path d = dir_ / "bad", rund = dir_ / "run", b = d / "bundle";
  fs::create_directories(d);
  ASSERT_EQ(run({"export", rund.string(), "--out", b.string()}, d / "x.txt"), 0) << read(d / "x.txt");
  struct Case {
    std::vector<std::string> args;
    std::string want;  // in the last line
  };
  const std::vector<Case> cases = {
      {{"export", rund.string(), "--out", b.string()}, "already exists"},
      {{"export", (d / "nope").string(), "--out", (d / "b2").string()}, "not a run directory"},
      {{"export", rund.string(), "--out", (d / "no" / "b3").string()}, "no such directory"},
      {{"sample", b.string(), "--instruction", "open the drawer", "--out", (d / "o1").string()},
       "a bundle has no dataset"},
      {{"sample", b.string(), "--scene", "3"}, "--out DIR is needed with a bundle"},
      {{"sample", b.string(), "--scene", "30", "--out", (d / "o2").string()}, "has 30 evaluation scenes (0..29)"},
      {{"sample", b.string(), "--image", (d / "missing.png").string(), "--state", "0,0,0,0", "--instruction", "x",
        "--out", (d / "o3").string()},
       "missing.png: cannot read the image"},
      {{"sample", b.string(), "--scene", "1", "--episode", "0", "--out", (d / "o4").string()}, "alternatives"},
      {{"sample", b.string(), "--image", (d / "x.png").string(), "--out", (d / "o5").string()}, "go together"},
  };
  for (size_t i = 0; i < cases.size(); ++i) {
    const fs::path out = d / ("c" + std::to_string(i) + ".txt");
    EXPECT_NE(run(cases[i].args, out), 0) << i;
    EXPECT_NE(last_line(out).find(cases[i].want), std::string::npos) << i << ": " << read(out);
    EXPECT_TRUE(last_line(out).starts_with("covar: ")) << read(out);
  }
  // A state of the wrong length, and a word for a number, name the option.
  ASSERT_EQ(run({"sample", b.string(), "--scene", "0", "--out", (d / "s0").string()}, d / "s0.txt"), 0);
  const std::string png = (d / "s0" / "observation.png").string();
  EXPECT_NE(
      run({"sample", b.string(), "--image", png, "--state", "1,2", "--instruction", "x", "--out", (d / "o6").string()},
          d / "c6.txt"),
      0);
  EXPECT_NE(last_line(d / "c6.txt").find("joint state of 2 values: the policy's actions have 4 dims"),
            std::string::npos)
      << read(d / "c6.txt");
  EXPECT_NE(run({"sample", b.string(), "--image", png, "--state", "1,2,x,4", "--instruction", "x", "--out",
                 (d / "o7").string()},
                d / "c7.txt"),
            0);
  EXPECT_NE(last_line(d / "c7.txt").find("--state: 'x' is not a number"), std::string::npos) << read(d / "c7.txt");
  // A damaged file is found by its hash, before anything is loaded from it.
  const fs::path damaged = d / "damaged";
  fs::copy(b, damaged);
  {
    std::fstream f(damaged / "refine.safetensors", std::ios::in | std::ios::out | std::ios::binary);
    f.seekp(-5, std::ios::end);
    f.put('\x7f');
  }
  EXPECT_NE(run({"sample", damaged.string(), "--scene", "0", "--out", (d / "o8").string()}, d / "c8.txt"), 0);
  EXPECT_NE(last_line(d / "c8.txt").find("refine.safetensors: "), std::string::npos) << read(d / "c8.txt");
  EXPECT_NE(last_line(d / "c8.txt").find("(the bundle is damaged)"), std::string::npos) << read(d / "c8.txt");
  // A file the manifest lists but the bundle lacks.
  fs::remove(damaged / "refine.safetensors");
  EXPECT_NE(run({"eval", damaged.string()}, d / "c9.txt"), 0);
  EXPECT_NE(last_line(d / "c9.txt").find("refine.safetensors: missing (listed in manifest.json)"), std::string::npos)
      << read(d / "c9.txt");
  // A policy.json key of the wrong type names the file and the key.
  const fs::path edited = d / "edited";
  fs::copy(b, edited);
  {
    auto p = nlohmann::json::parse(read(edited / "policy.json"));
    p["normalizer"]["offset"] = "zero";
    const std::string text = p.dump(2) + "\n";
    covar::write_file_atomic(edited / "policy.json", text);
    auto mf = nlohmann::json::parse(read(edited / "manifest.json"));
    mf["files"]["policy.json"] = {{"size", text.size()},
                                  {"xxh3", covar::hex64(covar::xxh3_64(text.data(), text.size()))}};
    covar::write_file_atomic(edited / "manifest.json", mf.dump(2) + "\n");
  }
  EXPECT_NE(run({"sample", edited.string(), "--scene", "0", "--out", (d / "o10").string()}, d / "c10.txt"), 0);
  EXPECT_NE(last_line(d / "c10.txt").find("policy.json: key 'normalizer.offset': wrong type"), std::string::npos)
      << read(d / "c10.txt");
  // The manifest's weights_hash: not hex, and not the weights' (the file then loads but is not
  // the one exported).
  for (const auto& [hash, want] : std::vector<std::pair<std::string, std::string>>{
           {"xyz", "manifest.json: key 'weights_hash': 'xyz' is not 16 hex digits"},
           {"0123456789abcdef", "differs from manifest.json's 0123456789abcdef"}}) {
    const fs::path h = d / ("hash-" + hash);
    fs::copy(b, h);
    auto mf = nlohmann::json::parse(read(h / "manifest.json"));
    mf["weights_hash"] = hash;
    covar::write_file_atomic(h / "manifest.json", mf.dump(2) + "\n");
    EXPECT_NE(run({"eval", h.string()}, d / "c11.txt"), 0);
    EXPECT_NE(last_line(d / "c11.txt").find(want), std::string::npos) << read(d / "c11.txt");
  }
  // The oracle through a bundle's normaliser and simulator.
  ASSERT_EQ(run({"eval", "--oracle", b.string(), "--episodes", "1", "--phrasings", "train"}, d / "or.txt"), 0)
      << read(d / "or.txt");
  EXPECT_NE(read(d / "or.txt").find("| **all** | **"), std::string::npos) << read(d / "or.txt");
  EXPECT_TRUE(leftovers(d).empty());
}

// With model.text.encoder = "precomputed" the embeddings travel in the bundle: sampling needs
// neither the dataset nor the run's embeddings file.
TEST_F(Export, PrecomputedTextEmbeddingsTravelWithTheBundle) {
  const fs::path d = dir_ / "text";
  fs::create_directories(d);
  // One (3..6, 24) embedding per instruction the simulator uses, training and held-out.
  covar::testing::write_sim_text_embeddings((d / "text.safetensors").string(), 24);
  ASSERT_EQ(run({"train", kTiny, "--workers", "0", "--run-dir", (d / "run").string(), "model.text.encoder=precomputed",
                 "model.text.input_width=24", "data.text_embeddings=" + (d / "text.safetensors").string()},
                d / "train.txt"),
            0)
      << read(d / "train.txt");
  ASSERT_EQ(run({"export", (d / "run").string(), "--out", (d / "bundle").string()}, d / "x.txt"), 0)
      << read(d / "x.txt");
  EXPECT_EQ(read(d / "bundle" / "text_embeddings.safetensors"), read(d / "text.safetensors"));
  const std::vector<std::string> a = {"--scene", "17", "--seed", "3"};
  auto sample = [&](const std::string& src, const std::string& out) {
    std::vector<std::string> v = {"sample", (d / src).string(), "--out", (d / out).string()};
    v.insert(v.end(), a.begin(), a.end());
    return run(v, d / (out + ".txt"));
  };
  ASSERT_EQ(sample("run", "s_run"), 0) << read(d / "s_run.txt");
  fs::remove(d / "text.safetensors");
  fs::remove_all(d / "run" / "data");
  ASSERT_EQ(sample("bundle", "s_b"), 0) << read(d / "s_b.txt");
  EXPECT_EQ(read(d / "s_b" / "actions.npy"), read(d / "s_run" / "actions.npy"));
  EXPECT_EQ(read(d / "s_b" / "actions_refined.npy"), read(d / "s_run" / "actions_refined.npy"));
  // An instruction the file has no embedding for is one line naming the bundle's file.
  EXPECT_NE(
      run({"sample", (d / "bundle").string(), "--scene", "0", "--instruction", "dance", "--out", (d / "o").string()},
          d / "o.txt"),
      0);
  EXPECT_NE(last_line(d / "o.txt").find("text_embeddings.safetensors"), std::string::npos) << read(d / "o.txt");
}

// A write that fails part-way (a full disk) leaves neither the bundle nor its temporary.
TEST_F(Export, FailedExportLeavesNothing) {
  const fs::path d = dir_ / "faulty";
  fs::create_directories(d);
  for (size_t budget : {size_t(0), size_t(700), size_t(100000)}) {
    covar::testing::FaultyFileSystem ffs;
    ffs.budget = budget;
    try {
      covar::export_bundle((dir_ / "run").string(), d / "bundle", ffs);
      ADD_FAILURE() << "export succeeded with a budget of " << budget << " bytes";
    } catch (const covar::Error& e) {
      const std::string msg = e.what();
      EXPECT_NE(msg.find("(nothing was written)"), std::string::npos) << msg;
      EXPECT_EQ(msg.find('\n'), std::string::npos) << msg;
    }
    EXPECT_FALSE(fs::exists(d / "bundle")) << budget;
    EXPECT_TRUE(leftovers(d).empty()) << budget;
  }
  // A failed rename (of a file's temporary) too.
  covar::testing::FaultyFileSystem ffs;
  ffs.fail_rename = true;
  EXPECT_THROW(covar::export_bundle((dir_ / "run").string(), d / "bundle", ffs), covar::Error);
  EXPECT_FALSE(fs::exists(d / "bundle"));
  EXPECT_TRUE(leftovers(d).empty());
  // And with room, the same call writes it.
  covar::testing::FaultyFileSystem ok;
  const covar::ExportSummary s = covar::export_bundle((dir_ / "run").string(), d / "bundle", ok);
  EXPECT_EQ(s.step, 10);
  EXPECT_TRUE(covar::is_bundle(d / "bundle"));
  EXPECT_TRUE(leftovers(d).empty());
}

}  // namespace
