#include <gtest/gtest.h>
#include <hdf5.h>
#include <spdlog/sinks/ostream_sink.h>
#include <spdlog/spdlog.h>
#include <opencv2/core.hpp>

#include <algorithm>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <set>
#include <sstream>

#include "core/config.h"
#include "core/error.h"
#include "data/calvin.h"
#include "data/clip.h"
#include "data/dataset.h"
#include "data/embeddings.h"
#include "data/generate.h"
#include "data/libero.h"
#include "data/numpy_io.h"
#include "data/preview.h"
#include "data/video.h"
#include "fixtures.h"
#include "testing/fixture_writers.h"

namespace covar::data {
namespace {

using testing_util::TempDir;

class Generated : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new TempDir("generated");
    opt_ = testing_util::small_options(*dir_ / "sim");
    generate_dataset(opt_);
  }
  static void TearDownTestSuite() {
    delete dir_;
    dir_ = nullptr;
  }
  static TempDir* dir_;
  static GenerateOptions opt_;
};
TempDir* Generated::dir_ = nullptr;
GenerateOptions Generated::opt_;

// Acceptance: generate -> LIBERO reader gives back the same frames, actions and instructions.
TEST_F(Generated, LiberoRoundTripMatchesTheSimulator) {
  const Dataset ds = open_dataset(opt_.out);
  ASSERT_EQ(ds.episodes.size(), 9u);
  EXPECT_EQ(ds.format, "libero");
  EXPECT_EQ(ds.sim_joints, 3);
  EXPECT_EQ(ds.action_dim, 4);
  EXPECT_EQ(ds.manifest["format_version"], kManifestVersion);
  EXPECT_EQ(ds.manifest["seed"], 11);
  EXPECT_EQ(ds.manifest["expert_failures"], 0);
  const Sim sim;
  cv::Mat img;
  for (size_t k = 0; k < ds.episodes.size(); ++k) {
    const Episode& ep = ds.episodes[k];
    const TaskSpec& task = find_task(opt_.tasks[k / 3]);
    const int e = static_cast<int>(k % 3);
    EXPECT_EQ(ep.id, task.name + "/demo_" + std::to_string(e));
    EXPECT_EQ(ep.task, task.name);
    EXPECT_EQ(ep.task_group, group_name(task.group));
    EXPECT_EQ(ep.instruction, demo_instruction(task, 11, e));
    const Demo d = run_expert(sim, task, sim.reset(task, 11, e, 0));
    ASSERT_EQ(ep.frames, static_cast<int>(d.states.size()));
    ASSERT_EQ(ep.height, 40);
    for (int t = 0; t < ep.frames; ++t) {
      for (int j = 0; j < 4; ++j) ASSERT_EQ(ep.action(t)[j], static_cast<float>(d.actions[t][j]));
      sim.render(d.states[t], 40, 40, img);
      ASSERT_EQ(0, std::memcmp(img.data, ep.frame(t), 40 * 40 * 3)) << ep.id << " frame " << t;
      const std::vector<double> sv = d.states[t].to_vector();
      for (size_t i = 0; i < sv.size(); ++i) ASSERT_EQ(ep.states[t * ep.state_dim + i], sv[i]);
    }
  }
  // Manifest statistics equal the statistics of what was read back.
  const ActionStats s = compute_action_stats(ds.episodes);
  for (int d = 0; d < 4; ++d) {
    EXPECT_NEAR(ds.stats.mean[d], s.mean[d], 1e-6);
    EXPECT_NEAR(ds.stats.std[d], s.std[d], 1e-6);
    EXPECT_NEAR(ds.stats.min[d], s.min[d], 1e-6);
    EXPECT_NEAR(ds.stats.max[d], s.max[d], 1e-6);
  }
}

TEST_F(Generated, ImagesAreStoredUpsideDownWithProblemInfo) {
  const std::string file = opt_.out + "/open_drawer_demo.hdf5";
  const Dataset ds = open_dataset(file);
  const Episode& ep = ds.episodes[0];
  hid_t f = H5Fopen(file.c_str(), H5F_ACC_RDONLY, H5P_DEFAULT);
  ASSERT_GE(f, 0);
  hid_t d = H5Dopen2(f, "data/demo_0/obs/agentview_rgb", H5P_DEFAULT);
  std::vector<uint8_t> raw(static_cast<size_t>(ep.frames) * 40 * 40 * 3);
  ASSERT_GE(H5Dread(d, H5T_NATIVE_UINT8, H5S_ALL, H5S_ALL, H5P_DEFAULT, raw.data()), 0);
  for (int r = 0; r < 40; ++r)
    ASSERT_EQ(0, std::memcmp(&raw[r * 120], ep.frame(0) + (39 - r) * 120, 120)) << "row " << r;
  H5Dclose(d);
  // problem_info is a JSON string attribute on data, LIBERO-style.
  hid_t g = H5Gopen2(f, "data", H5P_DEFAULT);
  hid_t a = H5Aopen(g, "problem_info", H5P_DEFAULT);
  hid_t t = H5Aget_type(a);
  char* s = nullptr;
  ASSERT_GE(H5Aread(a, t, &s), 0);
  const auto j = nlohmann::json::parse(s);
  EXPECT_EQ(j["language_instruction"], "open the drawer");
  H5free_memory(s);
  H5Tclose(t);
  H5Aclose(a);
  H5Gclose(g);
  H5Fclose(f);
}

TEST_F(Generated, GenerationIsAPureFunctionOfTheSeed) {
  TempDir other("generated_again");
  GenerateOptions o = opt_;
  o.out = other / "sim";
  o.tasks = {"open_drawer"};
  generate_dataset(o);
  const Dataset a = open_dataset(opt_.out + "/open_drawer_demo.hdf5");
  const Dataset b = open_dataset(o.out);
  ASSERT_EQ(a.episodes.size(), b.episodes.size());
  for (size_t k = 0; k < a.episodes.size(); ++k) {
    EXPECT_EQ(a.episodes[k].rgb, b.episodes[k].rgb);
    EXPECT_EQ(a.episodes[k].actions, b.episodes[k].actions);
  }
}

// An end-effector dataset ([data.generate] action_space = "ee") stores (x, y, gripper) rows that
// are the end effector's position at each frame; it reads back as such, the manifest says so, and
// the drawn action path is those positions.
TEST_F(Generated, EndEffectorDatasetStoresTheEndEffectorPath) {
  TempDir other("generated_ee");
  GenerateOptions o = opt_;
  o.out = other / "sim";
  o.tasks = {"push_red_block_left"};
  o.sim.action_space = "ee";
  generate_dataset(o);
  const Dataset ds = open_dataset(o.out);
  EXPECT_EQ(ds.action_dim, 3);
  EXPECT_EQ(ds.manifest["sim"]["action_space"], "ee");
  EXPECT_EQ(ds.sim_config().action_space, "ee");
  EXPECT_NE(describe(ds).find("end effector x, y + gripper"), std::string::npos);
  const Sim sim(ds.sim_config());
  const Episode& ep = ds.episodes[0];
  std::vector<double> q(3);
  for (int t = 0; t < ep.frames; ++t) {
    for (int j = 0; j < 3; ++j) q[j] = ep.states[size_t(t) * ep.state_dim + j];
    const Vec2 e = sim.fk(q);
    ASSERT_EQ(ep.action(t)[0], static_cast<float>(e.x)) << t;
    ASSERT_EQ(ep.action(t)[1], static_cast<float>(e.y)) << t;
  }
  const auto path = action_path(ep.actions.data(), ep.frames, 3, ds, 40, 40);
  const Vec2 p = world_to_pixel({ep.action(5)[0], ep.action(5)[1]}, 40, 40);
  EXPECT_FLOAT_EQ(path[5].x, static_cast<float>(p.x));
  EXPECT_FLOAT_EQ(path[5].y, static_cast<float>(p.y));
  // The joint-space dataset of the same scenes is a different, 4-dim one.
  EXPECT_EQ(open_dataset(opt_.out + "/push_red_block_left_demo.hdf5").sim_config().action_space, "joint");
}

// The manifest records how scenes were drawn (sim.scenes); the reader passes it on to the
// simulator that evaluation builds from the dataset, and a manifest without it (every dataset
// made before the key) reads as per_task.
TEST_F(Generated, ManifestRecordsTheScenesAndOlderManifestsReadAsPerTask) {
  EXPECT_EQ(open_dataset(opt_.out).manifest["sim"]["scenes"], "per_task");  // the default
  TempDir shared_dir("generated_shared");
  GenerateOptions o = opt_;
  o.out = shared_dir / "sim";
  o.sim.scenes = "shared";
  generate_dataset(o);
  const Dataset ds = open_dataset(o.out);
  EXPECT_EQ(ds.manifest["sim"]["scenes"], "shared");
  EXPECT_EQ(ds.sim_config().scenes, "shared");
  // Shared scenes: episode 0 of open_drawer and of turn_on_light start with the same blocks.
  const auto& a = ds.episodes[0];
  const auto& b = ds.episodes[3];
  ASSERT_EQ(a.task, "open_drawer");
  ASSERT_EQ(b.task, "turn_on_light");
  const int j = ds.sim_joints;
  for (int k = 0; k < 6; ++k) EXPECT_EQ(a.states[size_t(j + 2 + k)], b.states[size_t(j + 2 + k)]) << k;

  TempDir other("generated_old");
  std::filesystem::copy(o.out, other / "sim", std::filesystem::copy_options::recursive);
  nlohmann::json m;
  {
    std::ifstream in(other / "sim/manifest.json");
    m = nlohmann::json::parse(in);
  }
  m["sim"].erase("scenes");
  std::ofstream(other / "sim/manifest.json") << m.dump();
  EXPECT_EQ(open_dataset(other / "sim").sim_config().scenes, "per_task");
}

TEST(Generate, FailureLeavesNothingBehind) {
  TempDir dir("atomic");
  GenerateOptions o = testing_util::small_options(dir / "sim");
  o.max_attempts = 0;  // the first episode "fails": after files were started
  EXPECT_THROW(generate_dataset(o), Error);
  EXPECT_TRUE(std::filesystem::is_empty(dir.str())) << "a half-written dataset was left";
  // An existing output is refused, untouched.
  std::filesystem::create_directories(dir / "exists");
  o.out = dir / "exists";
  o.max_attempts = 10;
  try {
    generate_dataset(o);
    FAIL();
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("already exists"), std::string::npos);
  }
}

TEST_F(Generated, ClipLayoutAlignmentAndNormalisation) {
  const Dataset ds = open_dataset(opt_.out);
  ClipConfig cfg;
  cfg.frames = 4;
  cfg.frame_stride = 3;
  cfg.action_steps = 10;
  cfg.height = cfg.width = 16;
  cfg.val_fraction = 0;
  const ClipSampler s(ds, cfg, Split::kTrain);
  for (uint64_t i = 0; i < 20; ++i) {
    const Clip c = s.sample(3, 1, 7, i);
    const Episode& ep = ds.episodes[c.episode];
    ASSERT_EQ(c.video.size(), 4u * 3 * 16 * 16);
    ASSERT_EQ(c.actions.size(), 10u * 4);
    for (float v : c.video) ASSERT_TRUE(v >= -1.0f && v <= 1.0f);
    for (int f = 0; f < 4; ++f) EXPECT_EQ(c.frame_index[f], std::min(c.start + 3 * f, ep.frames - 1));
    for (int k = 0; k < 10; ++k) EXPECT_EQ(c.action_index[k], std::min(c.start + k, ep.frames - 1));
    // Row 0 is the joint state a0 at the first video frame; the init state is that frame's state.
    for (int j = 0; j < 3; ++j) {
      EXPECT_EQ(c.raw_actions[j], ep.action(c.start)[j]);
      EXPECT_FLOAT_EQ(c.raw_actions[j], static_cast<float>(c.init_state[j]));
    }
    // min-max normalisation puts the data in [-1, 1]; denormalise inverts it.
    for (float v : c.actions) ASSERT_TRUE(v >= -1.0001f && v <= 1.0001f);
    std::vector<float> back(c.actions.size());
    s.normalizer().denormalize(c.actions.data(), back.data(), 10);
    for (size_t k = 0; k < back.size(); ++k) EXPECT_NEAR(back[k], c.raw_actions[k], 1e-5);
  }
  // Full-resolution clips are the stored pixels, scaled to [-1, 1], CHW.
  cfg.height = cfg.width = 40;
  const Clip c = ClipSampler(ds, cfg).clip_at(2, 1);
  const Episode& ep = ds.episodes[2];
  EXPECT_FLOAT_EQ(c.video[1 * 1600 + 5 * 40 + 7],
                  std::min(ep.frame(1)[(5 * 40 + 7) * 3 + 1] * (2.0f / 255.0f) - 1.0f, 1.0f));
}

// actions = "delta": rows k >= 1 of the joints are a_k - a_0, normalised per (row, dim), into
// [-1, 1], and the round trip gives the raw actions back; the gripper and row 0 stay absolute.
TEST_F(Generated, DeltaActionsAreRelativeToTheFirstRowAndRoundTrip) {
  const Dataset ds = open_dataset(opt_.out);
  ClipConfig cfg;
  cfg.frames = 2;
  cfg.action_steps = 8;
  cfg.action_stride = 2;
  cfg.height = cfg.width = 16;
  cfg.val_fraction = 0;
  cfg.actions = ClipActions::kDelta;
  const ClipSampler s(ds, cfg, Split::kTrain);
  cfg.actions = ClipActions::kAbsolute;
  const ClipSampler abs(ds, cfg, Split::kTrain);
  const ActionNormalizer& n = s.normalizer();
  ASSERT_EQ(n.delta_rows, 8);
  const int l = ds.action_dim;
  for (uint64_t i = 0; i < 50; ++i) {
    const Clip c = s.sample(3, 1, 2, i), a = abs.sample(3, 1, 2, i);
    ASSERT_EQ(c.raw_actions, a.raw_actions);
    for (int d = 0; d < l; ++d) EXPECT_EQ(c.actions[d], a.actions[d]);                          // row 0 absolute
    for (int k = 1; k < 8; ++k) EXPECT_EQ(c.actions[k * l + l - 1], a.actions[k * l + l - 1]);  // gripper
    for (float v : c.actions) ASSERT_TRUE(v >= -1.0001f && v <= 1.0001f);
    std::vector<float> back(c.actions.size());
    n.denormalize(c.actions.data(), back.data(), 8);
    for (size_t k = 0; k < back.size(); ++k) EXPECT_NEAR(back[k], c.raw_actions[k], 1e-5);
    // Moving every row's joints by the same amount moves row 0 only.
    std::vector<float> moved = c.raw_actions, out(moved.size());
    for (int k = 0; k < 8; ++k) moved[k * l] += 0.25f;
    n.normalize(moved.data(), out.data(), 8);
    EXPECT_NE(out[0], c.actions[0]);
    for (int k = 1; k < 8; ++k) EXPECT_NEAR(out[k * l], c.actions[k * l], 1e-5) << k;
  }
}

// A clip may start anywhere (start = "random"); past the episode's end it is padded with the
// final frame and the final action (docs/datasets.md, "Clips").
TEST_F(Generated, ClipNearTheEndIsPaddedWithTheFinalState) {
  const Dataset ds = open_dataset(opt_.out);
  ClipConfig cfg;
  cfg.frames = 4;
  cfg.frame_stride = 3;
  cfg.action_steps = 8;
  cfg.action_stride = 2;
  cfg.height = cfg.width = 16;
  cfg.val_fraction = 0;
  const ClipSampler s(ds, cfg, Split::kTrain);
  const Episode& ep = ds.episodes[1];
  const int n = ep.frames, l = ep.action_dim;
  const Clip c = s.clip_at(1, n - 2);
  const Clip last = s.clip_at(1, n - 1);
  for (int k = 0; k < 8; ++k) {
    const int t = std::min(n - 2 + 2 * k, n - 1);
    EXPECT_EQ(c.action_index[k], t);
    for (int d = 0; d < l; ++d) EXPECT_EQ(c.raw_actions[size_t(k) * l + d], ep.action(t)[d]) << k;
  }
  for (int k = 1; k < 8; ++k)
    for (int d = 0; d < l; ++d) EXPECT_EQ(c.raw_actions[size_t(k) * l + d], ep.action(n - 1)[d]);
  const size_t frame = size_t(3) * 16 * 16;
  for (int f = 1; f < 4; ++f) {
    EXPECT_EQ(c.frame_index[f], n - 1);
    EXPECT_TRUE(std::equal(c.video.begin() + f * frame, c.video.begin() + (f + 1) * frame, last.video.begin()));
  }
  // Random starts reach every frame of an episode, the last ones included.
  std::set<int> starts;
  for (uint64_t i = 0; i < 4000; ++i) {
    const Clip r = s.sample(5, 1, i / 8, i % 8);
    if (r.episode == 1) starts.insert(r.start);
  }
  EXPECT_EQ(int(starts.size()), n);
  EXPECT_EQ(*starts.rbegin(), n - 1);
}

TEST_F(Generated, SamplingIsPureAndSplitsAreDisjoint) {
  const Dataset ds = open_dataset(opt_.out);
  ClipConfig cfg;
  cfg.val_fraction = 0.3;
  const ClipSampler train(ds, cfg, Split::kTrain), val(ds, cfg, Split::kVal);
  std::set<int> tr(train.episodes().begin(), train.episodes().end()), va(val.episodes().begin(), val.episodes().end());
  EXPECT_EQ(va.size(), 3u);  // ceil(0.3 * 9)
  EXPECT_EQ(tr.size() + va.size(), ds.episodes.size());
  for (int e : va) EXPECT_EQ(tr.count(e), 0u);
  std::set<std::pair<int, int>> seen;
  for (uint64_t i = 0; i < 32; ++i) {
    const Clip a = train.sample(5, 0, 12, i), b = sample_clip(ds, cfg, 5, 0, 12, i);
    EXPECT_EQ(a.video, b.video);
    EXPECT_EQ(a.actions, b.actions);
    EXPECT_EQ(tr.count(a.episode), 1u);
    seen.insert({a.episode, a.start});
  }
  EXPECT_GT(seen.size(), 10u);  // different indices draw different clips
  // Shards of a global batch stack the same clips whatever the shard count.
  const int64_t batch = 10;
  std::vector<float> one = train.batch(5, 0, 12, shard_range(batch, 1, 0)).video, joined;
  for (int s = 0; s < 3; ++s) {
    const ClipBatch b = train.batch(5, 0, 12, shard_range(batch, 3, s));
    EXPECT_EQ(b.size, shard_range(batch, 3, s).size());
    joined.insert(joined.end(), b.video.begin(), b.video.end());
  }
  EXPECT_EQ(one, joined);
  EXPECT_EQ(one.size(), static_cast<size_t>(batch) * 8 * 3 * 32 * 32);
  // The task filter accepts group names.
  cfg.tasks = {"light"};
  const ClipSampler light(ds, cfg, Split::kAll);
  EXPECT_EQ(light.episodes().size(), 3u);
  // An empty split constructs; sampling it is a one-line error.
  cfg.val_fraction = 0;
  const ClipSampler none(ds, cfg, Split::kVal);
  EXPECT_TRUE(none.episodes().empty());
  EXPECT_THROW(none.sample(1, 0, 0, 0), Error);
  for (int e : light.episodes()) EXPECT_EQ(ds.episodes[e].task_group, "light");
}

TEST(ClipConfig, ReadsFromToml) {
  const toml::table t = toml::parse(R"(
frames = 4
frame_stride = 1
action_steps = 8
resolution = 16
normalize = "meanstd"
tasks = ["drawer", "pick_red_block"]
)");
  ClipConfig c;
  read_config(ConfigNode(&t, "data.clip", "run.toml"), c);
  EXPECT_EQ(c.frames, 4);
  EXPECT_EQ(c.height, 16);
  EXPECT_EQ(c.width, 16);
  EXPECT_EQ(c.normalize, ActionNorm::kMeanstd);
  EXPECT_EQ(c.tasks.size(), 2u);
  const toml::table bad = toml::parse("frame = 4\n");
  try {
    read_config(ConfigNode(&bad, "data.clip", "run.toml"), c);
    FAIL();
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("frames"), std::string::npos) << e.what();
  }
  const toml::table bad_task = toml::parse("tasks = [\"opn_drawer\"]\n");
  EXPECT_THROW(read_config(ConfigNode(&bad_task, "data.clip", "run.toml"), c), Error);
}

TEST(Shards, RangesCoverTheBatchWhateverTheShardCount) {
  for (int64_t batch : {0, 1, 7, 16, 33})
    for (int shards : {1, 2, 3, 4, 8}) {
      int64_t next = 0;
      for (int s = 0; s < shards; ++s) {
        const ShardRange r = shard_range(batch, shards, s);
        EXPECT_EQ(r.begin, next);
        EXPECT_LE(r.size(), batch / shards + 1);
        EXPECT_GE(r.size(), batch / shards);
        next = r.end;
      }
      EXPECT_EQ(next, batch);
    }
  EXPECT_EQ(shard_range(10, 4, 0).size(), 3);
  EXPECT_EQ(shard_range(10, 4, 3).begin, 8);
}

// Acceptance: the CALVIN fixture reads to the same clips as its source.
TEST_F(Generated, CalvinFixtureReadsToTheSameClips) {
  Dataset src = open_dataset(opt_.out);
  TempDir dir("calvin");
  for (bool deflate : {false, true}) {
    const std::string split = dir / (deflate ? "compressed" : "stored");
    write_calvin_fixture(split, src.episodes, 358482, true, deflate);
    const Dataset cal = open_dataset(split);
    EXPECT_EQ(cal.format, "calvin");
    ASSERT_EQ(cal.episodes.size(), src.episodes.size());
    src.stats = compute_action_stats(src.episodes);
    for (size_t k = 0; k < cal.episodes.size(); ++k) {
      EXPECT_EQ(cal.episodes[k].rgb, src.episodes[k].rgb);
      EXPECT_EQ(cal.episodes[k].actions, src.episodes[k].actions);
      EXPECT_EQ(cal.episodes[k].instruction, src.episodes[k].instruction);
      EXPECT_EQ(cal.episodes[k].task_group, src.episodes[k].task_group);
    }
    ClipConfig cfg;
    cfg.val_fraction = 0;  // ids differ between the formats; compare the same episode draws
    const ClipSampler a(src, cfg), b(cal, cfg);
    for (uint64_t i = 0; i < 8; ++i) {
      const Clip ca = a.sample(1, 0, 3, i), cb = b.sample(1, 0, 3, i);
      EXPECT_EQ(ca.video, cb.video);
      EXPECT_EQ(ca.actions, cb.actions);
      EXPECT_EQ(ca.instruction, cb.instruction);
    }
  }
  // Without annotations each ep_start_end_ids range is one unannotated episode.
  const std::string plain = dir / "plain";
  write_calvin_fixture(plain, {src.episodes[0], src.episodes[1]}, 0, false, true);
  const Dataset p = open_dataset(plain);
  ASSERT_EQ(p.episodes.size(), 2u);
  EXPECT_EQ(p.episodes[1].frames, src.episodes[1].frames);
  EXPECT_EQ(p.episodes[1].instruction, "");
}

TEST_F(Generated, PreviewWritesPngAndMp4) {
  const Dataset ds = open_dataset(opt_.out);
  TempDir dir("preview");
  write_preview(ds, 1, dir / "p.png");
  EXPECT_GT(std::filesystem::file_size(dir / "p.png"), 1000u);
  const cv::Mat sheet = preview_sheet(ds, 1, 4, 64);
  EXPECT_EQ(sheet.rows, 64);
  EXPECT_EQ(sheet.cols, 256);
  // The path starts at the forward kinematics of a0.
  const Episode& ep = ds.episodes[1];
  const auto path = action_path(ep.actions.data(), ep.frames, 4, ds, 40, 40);
  const Sim sim;
  const Vec2 p0 = world_to_pixel(sim.fk({ep.action(0)[0], ep.action(0)[1], ep.action(0)[2]}), 40, 40);
  EXPECT_NEAR(path[0].x, p0.x, 1e-3);
  EXPECT_NEAR(path[0].y, p0.y, 1e-3);
}

TEST(Numpy, NpyAndPickleRoundTrip) {
  TempDir dir("npy");
  NpyArray a;
  a.descr = "<f4";
  a.shape = {2, 3};
  std::vector<float> v = {1, 2, 3, 4, 5, 6.5f};
  a.data.resize(24);
  std::memcpy(a.data.data(), v.data(), 24);
  const Bytes b = make_npy(a);
  EXPECT_EQ((b.size()) % 64, 24u % 64);  // header padded to 64 bytes, then the data
  const NpyArray r = parse_npy(b, "x");
  EXPECT_EQ(r.shape, a.shape);
  EXPECT_EQ(npy_to_double(r, "x")[5], 6.5);
  const PyRef obj = py_dict(
      {{py_str("ann"), py_list({py_str("open"), py_str("close")})},
       {py_str("indx"), py_list({py_tuple({py_int(5), py_int(70000)}), py_tuple({py_int(-3), py_int(1LL << 40)})})},
       {py_str("x"), py_float(0.25)}});
  write_npy_object(dir / "o.npy", obj);
  const PyRef back = read_npy_object(dir / "o.npy");
  ASSERT_EQ(back->kind, PyObj::Kind::kDict);
  EXPECT_EQ(back->get("ann")->items[1]->s, "close");
  EXPECT_EQ(back->get("indx")->items[0]->items[1]->i, 70000);
  EXPECT_EQ(back->get("indx")->items[1]->items[0]->i, -3);
  EXPECT_EQ(back->get("indx")->items[1]->items[1]->i, 1LL << 40);
  EXPECT_EQ(back->get("x")->f, 0.25);
}

TEST(Numpy, ReadsCPythonPickleBytes) {
  // pickle.dumps({'a': [1, 2]}, protocol=2) from CPython.
  const Bytes p2 = {0x80, 0x02, '}', 'q',  0x00, 'X', 0x01, 0x00, 0x00, 0x00, 'a', 'q',
                    0x01, ']',  'q', 0x02, '(',  'K', 0x01, 'K',  0x02, 'e',  's', '.'};
  const PyRef o = unpickle(p2, "p2");
  ASSERT_EQ(o->kind, PyObj::Kind::kDict);
  EXPECT_EQ(o->get("a")->items[1]->i, 2);
  // pickle.dumps({'t': ('x', 300)}, protocol=4) from CPython (FRAME, SHORT_BINUNICODE, MEMOIZE).
  const Bytes p4 = {0x80, 0x04, 0x95, 0x12, 0,    0,   0,    0,   0,   0,    0,    '}',  0x94, 0x8c,
                    0x01, 't',  0x94, 0x8c, 0x01, 'x', 0x94, 'M', ',', 0x01, 0x86, 0x94, 's',  '.'};
  const PyRef q = unpickle(p4, "p4");
  EXPECT_EQ(q->get("t")->items[0]->s, "x");
  EXPECT_EQ(q->get("t")->items[1]->i, 300);
}

TEST(Embeddings, SafetensorsTextEmbeddingsAndLatents) {
  TempDir dir("st");
  std::map<std::string, FloatTensor> t;
  t["open the drawer"] = {{2, 3}, {1, 2, 3, 4, 5, 6}};
  t["turn on the light"] = {{1, 3}, {7, 8, 9}};
  write_safetensors(dir / "text.safetensors", t, {{"model", "t5-small"}});
  const TextEmbeddings e(dir / "text.safetensors");
  EXPECT_EQ(e.size(), 2u);
  EXPECT_EQ(e.get("open the drawer").data[5], 6.0f);
  EXPECT_EQ(e.get("turn on the light").shape, (std::vector<int64_t>{1, 3}));
  try {
    e.get("dance");
    FAIL();
  } catch (const Error& err) {
    EXPECT_NE(std::string(err.what()).find("key 'dance'"), std::string::npos);
  }
  std::map<std::string, FloatTensor> lat;
  lat["task/demo_0"] = {{3, 1, 1, 2}, {0, 1, 10, 11, 20, 21}};
  write_safetensors(dir / "lat.safetensors", lat);
  Clip c;
  c.episode_id = "task/demo_0";
  c.frame_index = {0, 2, 2};
  const FloatTensor f = VideoLatents(dir / "lat.safetensors").for_clip(c);
  EXPECT_EQ(f.shape, (std::vector<int64_t>{3, 1, 1, 2}));
  EXPECT_EQ(f.data, (std::vector<float>{0, 1, 20, 21, 20, 21}));
}

// Writes 8 frames with the codecs given, the warnings logged to a string; returns the file's bytes.
std::string write_clip(const std::filesystem::path& path, const std::vector<std::string>& fourccs, std::string& used,
                       std::string& log) {
  std::ostringstream sink_text;
  auto previous = spdlog::default_logger();
  auto logger =
      std::make_shared<spdlog::logger>("video-test", std::make_shared<spdlog::sinks::ostream_sink_mt>(sink_text));
  logger->set_pattern("%l %v");
  spdlog::set_default_logger(logger);
  cv::VideoWriter vw = open_mp4(path, 4.0, cv::Size(96, 96), fourccs, &used);
  for (int f = 0; vw.isOpened() && f < 8; ++f) vw.write(cv::Mat(96, 96, CV_8UC3, cv::Scalar(30 * f, 100, 200)));
  vw.release();
  spdlog::set_default_logger(previous);
  log = sink_text.str();
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

// Sample clips are H.264, which browsers play (the run report embeds them); when the first codec
// cannot be opened the writer falls back to the next and says so in one warning, never silently.
TEST(Video, H264ByDefaultAndAFallbackIsOneWarning) {
  TempDir dir("video");
  std::string used, log;
  const std::string h264 = write_clip(dir / "a.mp4", kMp4Codecs, used, log);
  EXPECT_EQ(used, "avc1") << "this OpenCV/FFmpeg build cannot write H.264: " << log;
  EXPECT_TRUE(log.empty()) << log;
  EXPECT_NE(h264.find("avc1"), std::string::npos);  // the sample description's fourcc
  EXPECT_GT(h264.size(), 500u);

  const std::string fallback = write_clip(dir / "b.mp4", {"zzzz", "mp4v"}, used, log);
  EXPECT_EQ(used, "mp4v");
  EXPECT_EQ(std::count(log.begin(), log.end(), '\n'), 1) << log;
  EXPECT_EQ(log.rfind("warning ", 0), 0u) << log;
  for (const char* part : {"b.mp4", "'mp4v'", "'zzzz'", "browsers play only H.264"})
    EXPECT_NE(log.find(part), std::string::npos) << part << " in " << log;
  EXPECT_NE(fallback.find("mp4v"), std::string::npos);

  write_clip(dir / "c.mp4", {"zzzz"}, used, log);
  EXPECT_EQ(used, "");
  EXPECT_EQ(std::count(log.begin(), log.end(), '\n'), 1) << log;
  EXPECT_NE(log.find("not written"), std::string::npos) << log;
}

}  // namespace
}  // namespace covar::data
