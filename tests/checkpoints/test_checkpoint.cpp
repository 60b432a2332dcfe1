// Checkpoint directories: round trip, write order, latest, retention, resume guards, init.from,
// and every fault of issue 5 (truncated, flipped byte, missing DONE, missing file, failed write).
#include <gtest/gtest.h>

#include <spdlog/sinks/ringbuffer_sink.h>
#include <spdlog/spdlog.h>
#include <toml++/toml.h>

#include <algorithm>

#include "checkpoints/checkpoint.h"
#include "checkpoints/init_from.h"
#include "checkpoints/safetensors.h"
#include "checkpoints/weights_hash.h"
#include "core/config.h"
#include "core/error.h"
#include "core/file_io.h"
#include "optim/adamw.h"
#include "optim/ema.h"
#include "testing/faulty_fs.h"
#include "tests/checkpoints/test_util.h"

namespace covar {
namespace {

namespace fs = std::filesystem;
using testing::TempDir;

// Captures log lines so a test can check that a fault was reported.
class LogCapture {
 public:
  LogCapture() : sink_(std::make_shared<spdlog::sinks::ringbuffer_sink_mt>(256)) {
    prev_ = spdlog::default_logger();
    auto l = std::make_shared<spdlog::logger>("test", sink_);
    l->set_level(spdlog::level::debug);
    l->set_pattern("%l: %v");
    spdlog::set_default_logger(l);
  }
  ~LogCapture() { spdlog::set_default_logger(prev_); }
  std::string all() const {
    std::string s;
    for (const auto& l : sink_->last_formatted()) s += l;
    return s;
  }
  size_t count(const std::string& part) const {
    size_t n = 0;
    for (const auto& l : sink_->last_formatted()) n += l.find(part) != std::string::npos;
    return n;
  }

 private:
  std::shared_ptr<spdlog::sinks::ringbuffer_sink_mt> sink_;
  std::shared_ptr<spdlog::logger> prev_;
};

struct Model {
  Model() {
    arena.add("video.blocks.0.attn.qkv.weight", {6, 4});
    arena.add("video.blocks.0.attn.qkv.bias", {6});
    arena.add("action.head.weight", {3, 5});
    arena.allocate();
    for (size_t i = 0; i < arena.size(); ++i) arena.params()[i] = 0.01f * static_cast<float>(i % 37) - 0.1f;
    opt = std::make_unique<AdamW>(OptimConfig{}, arena);
    ema = std::make_unique<Ema>(EmaConfig{.decay = 0.9}, arena.params());
  }
  void train(int64_t from, int64_t to) {
    for (int64_t s = from; s < to; ++s) {
      for (size_t i = 0; i < arena.size(); ++i) arena.grads()[i] = std::sin(0.1f * static_cast<float>(i + s));
      opt->step(arena, 1e-2, s);
      ema->update(arena.params(), s + 1, s + 1);
    }
  }
  TrainState state(int64_t step, double loss = 1.0) const {
    TrainState st;
    st.step = step, st.stage = "cotrain", st.stage_step = step - 2, st.seed = 42;
    st.data_cursor = {{"epoch", 1}, {"index", step * 8}};
    st.rng = {{"counter", step}};
    st.schedule = {{"kind", "constant"}};
    st.skipped_steps = opt->skipped_steps();
    st.config_hash = "abc123";
    st.metrics = {{"loss", loss}};
    st.extra = {{"action_stats", {{"mean", {0.5, -0.5}}, {"std", {1.0, 2.0}}}}};
    return st;
  }
  ParamArena<float> arena;
  std::unique_ptr<AdamW> opt;
  std::unique_ptr<Ema> ema;
};

std::vector<float> vec(std::span<const float> s) {
  return {s.begin(), s.end()};
}

TEST(Checkpoint, SaveLoadRestoresEverything) {
  TempDir d;
  Model a;
  a.train(0, 5);
  a.opt->set_skipped_steps(2);
  CheckpointManager mgr(d / "checkpoints");
  const fs::path dir = mgr.save(a.arena, a.ema.get(), a.opt.get(), a.state(5, 0.25));
  EXPECT_EQ(dir, d / "checkpoints" / "step-00000005");
  for (const char* f : {"model.safetensors", "ema.safetensors", "optimizer.safetensors", "state.json", "DONE"})
    EXPECT_TRUE(fs::exists(dir / f)) << f;
  EXPECT_EQ(fs::read_symlink(d / "checkpoints" / "latest"), "step-00000005");
  EXPECT_TRUE(verify_checkpoint(dir).valid);
  // `checkpoints/latest` names the step directory it points at (covar sample RUN/checkpoints/latest).
  EXPECT_EQ(resolve_checkpoint(d / "checkpoints" / "latest"), dir);

  const auto opt_file = SafetensorsFile::read(dir / "optimizer.safetensors");
  EXPECT_NE(opt_file.find("exp_avg.action.head.weight"), nullptr);
  EXPECT_NE(opt_file.find("exp_avg_sq.video.blocks.0.attn.qkv.bias"), nullptr);
  EXPECT_EQ(opt_file.to_int64(*opt_file.find("step.action.head.weight"))[0], 5);

  Model b;
  const TrainState s = load_checkpoint(dir, {&b.arena, b.ema.get(), b.opt.get()});
  EXPECT_EQ(vec(b.arena.params()), vec(a.arena.params()));
  EXPECT_EQ(vec(b.ema->weights()), vec(a.ema->weights()));
  EXPECT_EQ(vec(b.opt->exp_avg()), vec(a.opt->exp_avg()));
  EXPECT_EQ(vec(b.opt->exp_avg_sq()), vec(a.opt->exp_avg_sq()));
  EXPECT_EQ(b.opt->tensor_steps(), a.opt->tensor_steps());
  EXPECT_EQ(b.opt->skipped_steps(), 2);
  EXPECT_EQ(weights_hash(b.arena), weights_hash(a.arena));
  EXPECT_EQ(state_to_json(s), state_to_json(a.state(5, 0.25)));
  // Continuing both gives the same bits.
  a.train(5, 8), b.train(5, 8);
  EXPECT_EQ(weights_hash(b.arena), weights_hash(a.arena));
}

// The refine stage's coarse-action table is a tensor in tables.safetensors (not a JSON array in
// state.json), checksummed and verified like the weights.
TEST(Checkpoint, TablesRoundTripAndAreVerifiedLikeTheWeights) {
  TempDir d;
  Model a;
  a.train(0, 2);
  CheckpointManager mgr(d / "checkpoints");
  TrainState st = a.state(2);
  std::vector<float> table(2 * 3 * 2);
  for (size_t i = 0; i < table.size(); ++i) table[i] = 0.25f * float(i) - 1.0f;
  st.tables.push_back({"coarse_actions", {2, 3, 2}, table});
  const fs::path dir = mgr.save(a.arena, a.ema.get(), a.opt.get(), st);
  ASSERT_TRUE(fs::exists(dir / "tables.safetensors"));
  EXPECT_TRUE(testing::slurp(dir / "state.json").find("tables.safetensors") != std::string::npos);
  Model b;
  const TrainState s = load_checkpoint(dir, {&b.arena, b.ema.get(), b.opt.get()});
  const auto* t = s.table("coarse_actions");
  ASSERT_NE(t, nullptr);
  EXPECT_EQ(t->shape, (std::vector<int64_t>{2, 3, 2}));
  EXPECT_EQ(t->data, table);
  EXPECT_EQ(s.table("other"), nullptr);
  // A checkpoint without tables has no file for them.
  const fs::path plain = mgr.save(a.arena, a.ema.get(), a.opt.get(), a.state(3));
  EXPECT_FALSE(fs::exists(plain / "tables.safetensors"));
  EXPECT_TRUE(load_checkpoint(plain, {&b.arena, b.ema.get(), b.opt.get()}).tables.empty());
  std::string bytes = testing::slurp(dir / "tables.safetensors");
  bytes[bytes.size() - 3] ^= 0x01;
  testing::spit(dir / "tables.safetensors", bytes);
  const CheckpointStatus v = verify_checkpoint(dir);
  EXPECT_FALSE(v.valid);
  EXPECT_NE(v.problem.find("tables.safetensors"), std::string::npos) << v.problem;
}

using covar::testing::FaultyFileSystem;

TEST(Checkpoint, WritesEveryFileSyncedThenDoneThenRenames) {
  TempDir d;
  Model a;
  FaultyFileSystem f;
  CheckpointManager mgr(d / "checkpoints", {}, &f);
  mgr.save(a.arena, a.ema.get(), a.opt.get(), a.state(3));
  const std::string tmp = ".tmp-step-00000003." + std::to_string(::getpid());
  const std::vector<std::string> want = {"sync_dir " + d.path().filename().string(),  // checkpoints/ was created
                                         "create model.safetensors",
                                         "fsync model.safetensors",
                                         "create ema.safetensors",
                                         "fsync ema.safetensors",
                                         "create optimizer.safetensors",
                                         "fsync optimizer.safetensors",
                                         "create state.json",
                                         "fsync state.json",
                                         "create DONE",
                                         "fsync DONE",
                                         "sync_dir " + tmp,
                                         "rename " + tmp + " step-00000003",
                                         "sync_dir checkpoints"};
  ASSERT_GE(f.log.size(), want.size());
  EXPECT_EQ(std::vector<std::string>(f.log.begin(), f.log.begin() + want.size()), want);
}

// Three checkpoints, keep all.
struct ThreeCheckpoints {
  ThreeCheckpoints() : mgr(d / "checkpoints", CheckpointConfig{.keep_last = 0}) {
    for (int64_t s : {10, 20, 30}) {
      m.train(s == 10 ? 0 : s - 10, s);
      mgr.save(m.arena, m.ema.get(), m.opt.get(), m.state(s));
    }
  }
  fs::path step(int64_t s) const { return d / "checkpoints" / step_dir_name(s); }
  TempDir d;
  Model m;
  CheckpointManager mgr;
};

void expect_fallback(const std::function<void(const fs::path&)>& damage, const std::string& reason) {
  ThreeCheckpoints c;
  damage(c.step(30));
  LogCapture logs;
  const auto latest = c.mgr.find_latest_valid();
  ASSERT_TRUE(latest);
  EXPECT_EQ(*latest, c.step(20));
  EXPECT_EQ(logs.count("step-00000030 is not usable"), 1u) << logs.all();
  EXPECT_NE(logs.all().find(reason), std::string::npos) << logs.all();
  EXPECT_EQ(resolve_checkpoint(c.d.path()), c.step(20));  // the run dir resolves the same way
  try {
    Model b;
    load_checkpoint(c.step(30), {&b.arena, b.ema.get(), b.opt.get()});
    ADD_FAILURE() << "loaded a damaged checkpoint";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("not a valid checkpoint"), std::string::npos) << e.what();
  }
  Model b;
  EXPECT_EQ(load_checkpoint(*latest, {&b.arena, b.ema.get(), b.opt.get()}).step, 20);
}

TEST(CheckpointFaults, TruncatedFile) {
  expect_fallback(
      [](const fs::path& d) { fs::resize_file(d / "model.safetensors", fs::file_size(d / "model.safetensors") / 2); },
      "truncated");
}
TEST(CheckpointFaults, FlippedByte) {
  expect_fallback(
      [](const fs::path& d) {
        std::string b = testing::slurp(d / "optimizer.safetensors");
        b[b.size() / 2] ^= 0x01;
        testing::spit(d / "optimizer.safetensors", b);
      },
      "optimizer.safetensors checksum");
}
TEST(CheckpointFaults, FlippedByteInState) {
  expect_fallback(
      [](const fs::path& d) {
        std::string b = testing::slurp(d / "state.json");
        b[b.find("cotrain")] = 'C';
        testing::spit(d / "state.json", b);
      },
      "state.json checksum");
}
TEST(CheckpointFaults, MissingDone) {
  expect_fallback([](const fs::path& d) { fs::remove(d / "DONE"); }, "no DONE marker");
}
TEST(CheckpointFaults, MissingFile) {
  expect_fallback([](const fs::path& d) { fs::remove(d / "ema.safetensors"); }, "ema.safetensors is missing");
}

TEST(CheckpointFaults, FailedWriteLeavesThePreviousIntact) {
  // Fail at several points: in the first file, mid optimizer, in state.json, in DONE, at rename.
  const size_t model_bytes = [] {
    TempDir d;
    Model m;
    return fs::file_size(CheckpointManager(d / "c").save(m.arena, m.ema.get(), m.opt.get(), m.state(1)) /
                         "model.safetensors");
  }();
  for (size_t budget :
       {size_t(0), size_t(100), 2 * model_bytes + 500, 3 * model_bytes + 2 * model_bytes + 100, SIZE_MAX}) {
    SCOPED_TRACE(budget);
    TempDir d;
    Model m;
    CheckpointManager good(d / "checkpoints");
    good.save(m.arena, m.ema.get(), m.opt.get(), m.state(10));
    const std::string before = testing::slurp(d / "checkpoints/step-00000010/model.safetensors");
    m.train(10, 12);
    FaultyFileSystem f;
    f.budget = budget;
    f.fail_rename = budget == SIZE_MAX;
    CheckpointManager bad(d / "checkpoints", {}, &f);
    try {
      bad.save(m.arena, m.ema.get(), m.opt.get(), m.state(20));
      ADD_FAILURE() << "save did not fail";
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find("previous checkpoints are intact"), std::string::npos) << e.what();
    }
    EXPECT_FALSE(fs::exists(d / "checkpoints/step-00000020"));
    for (const auto& e : fs::directory_iterator(d / "checkpoints"))
      EXPECT_FALSE(e.path().filename().string().starts_with(".tmp")) << e.path();
    EXPECT_EQ(fs::read_symlink(d / "checkpoints/latest"), "step-00000010");
    EXPECT_EQ(good.find_latest_valid(), d / "checkpoints/step-00000010");
    EXPECT_EQ(testing::slurp(d / "checkpoints/step-00000010/model.safetensors"), before);

    // The caller chooses: continue logs one line and goes on, stop throws.
    f.budget = 0, f.fail_rename = false;
    LogCapture logs;
    CheckpointManager cont(d / "checkpoints", CheckpointConfig{.on_failure = "continue"}, &f);
    EXPECT_FALSE(cont.save_or_report(m.arena, m.ema.get(), m.opt.get(), m.state(20)));
    EXPECT_EQ(logs.count("continuing (checkpoint.on_failure"), 1u);
    EXPECT_THROW(bad.save_or_report(m.arena, m.ema.get(), m.opt.get(), m.state(20)), Error);
    // Once the device recovers, saving works again.
    EXPECT_TRUE(good.save_or_report(m.arena, m.ema.get(), m.opt.get(), m.state(20)));
    EXPECT_EQ(good.find_latest_valid(), d / "checkpoints/step-00000020");
  }
}

TEST(Checkpoint, ResavingOverABrokenStepDirectory) {
  ThreeCheckpoints c;
  fs::remove(c.step(30) / "DONE");
  c.mgr.save(c.m.arena, c.m.ema.get(), c.m.opt.get(), c.m.state(30));
  EXPECT_TRUE(verify_checkpoint(c.step(30)).valid);
}

TEST(Checkpoint, RetentionKeepsLastEveryAndBest) {
  TempDir d;
  Model m;
  CheckpointManager mgr(d / "checkpoints", CheckpointConfig{.keep_last = 2, .keep_every = 30, .best_metric = "loss"});
  for (int64_t s = 10; s <= 80; s += 10) mgr.save(m.arena, nullptr, nullptr, m.state(s, s == 20 ? 0.1 : 1.0 + s));
  std::vector<int64_t> left;
  for (const auto& st : mgr.scan(true)) {
    EXPECT_TRUE(st.valid) << st.problem;
    left.push_back(st.step);
  }
  EXPECT_EQ(left, (std::vector<int64_t>{20, 30, 60, 70, 80}));
  // max mode keeps the highest instead; the latest valid survives even if newer ones are broken.
  CheckpointManager max(d / "checkpoints", CheckpointConfig{.keep_last = 1, .best_metric = "loss", .best_mode = "max"});
  std::string b = testing::slurp(d / "checkpoints/step-00000080/model.safetensors");
  b[b.size() - 3] ^= 0x40;  // 80 is complete but corrupt: 70 is the latest valid
  testing::spit(d / "checkpoints/step-00000080/model.safetensors", b);
  max.apply_retention();
  left.clear();
  for (const auto& st : max.scan(false)) left.push_back(st.step);
  EXPECT_EQ(left, (std::vector<int64_t>{70, 80}));  // 80: newest and best (max); 70: latest valid
}

TEST(Checkpoint, FreshStartWithCheckpointsNamesResume) {
  TempDir d;
  EXPECT_NO_THROW(ensure_fresh_start(d.path()));
  Model m;
  CheckpointManager(d / "checkpoints").save(m.arena, nullptr, nullptr, m.state(7));
  try {
    ensure_fresh_start(d.path());
    ADD_FAILURE();
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("--resume"), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find("step-00000007"), std::string::npos) << e.what();
  }
  EXPECT_EQ(resolve_checkpoint(d.path()), d / "checkpoints/step-00000007");
  EXPECT_EQ(resolve_checkpoint(d / "checkpoints"), d / "checkpoints/step-00000007");
  TempDir empty;
  EXPECT_THROW(resolve_checkpoint(empty.path()), Error);
}

TEST(Checkpoint, LoadIsStrict) {
  TempDir d;
  Model m;
  const auto dir = CheckpointManager(d / "c").save(m.arena, nullptr, nullptr, m.state(1));
  auto expect = [&](ParamArena<float>& a, const std::string& part) {
    try {
      load_checkpoint(dir, {&a, nullptr, nullptr});
      ADD_FAILURE();
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find(part), std::string::npos) << e.what();
    }
  };
  ParamArena<float> shape;
  shape.add("video.blocks.0.attn.qkv.weight", {4, 6});
  shape.add("video.blocks.0.attn.qkv.bias", {6});
  shape.add("action.head.weight", {3, 5});
  shape.allocate();
  expect(shape, "tensor 'video.blocks.0.attn.qkv.weight' has shape [6, 4], expected [4, 6]");
  ParamArena<float> fewer;
  fewer.add("video.blocks.0.attn.qkv.weight", {6, 4});
  fewer.add("action.head.weight", {3, 5});
  fewer.allocate();
  expect(fewer, "unexpected tensor 'video.blocks.0.attn.qkv.bias'");
  ParamArena<float> more;
  more.add("video.blocks.0.attn.qkv.weight", {6, 4});
  more.add("video.blocks.0.attn.qkv.bias", {6});
  more.add("action.head.weight", {3, 5});
  more.add("action.head.bias", {3});
  more.allocate();
  expect(more, "tensor 'action.head.bias' is missing");
}

// A "pretrained video DiT" file with its own names, an extra tensor and an F16 tensor.
fs::path write_pretrained(const fs::path& dir, std::vector<int64_t> w_shape = {2, 2}) {
  const std::vector<float> w = {1, 2, 3, 4, 5, 6};
  const uint16_t b[] = {0x3c00, 0xc000};  // F16 1, -2
  const std::vector<float> extra = {9};
  auto sink = default_file_system().create(dir / "dit.safetensors");
  size_t n = 1;
  for (auto s : w_shape) n *= s;
  write_safetensors(*sink, {{"blocks.0.w", DType::F32, w_shape, w.data(), n * 4},
                            {"blocks.0.b", DType::F16, {2}, b, 4},
                            {"pos_embed", DType::F32, {1}, extra.data(), 4}});
  sink->close();
  return dir / "dit.safetensors";
}

ParamArena<float> cotrain_model() {
  ParamArena<float> a;
  a.add("video.blocks.0.w", {2, 2});
  a.add("video.blocks.0.b", {2});
  a.add("action.w", {3});
  a.allocate();
  for (auto& p : a.params()) p = 0.5f;
  return a;
}

TEST(InitFrom, RenamesAllowListsAndListsUnexpected) {
  TempDir d;
  InitFromConfig c{.from = write_pretrained(d.path()).string(),
                   .allow_missing = {"action.*"},
                   .rename = {{"blocks.", "video.blocks."}}};
  auto a = cotrain_model();
  LogCapture logs;
  const InitReport r = init_from(c, a);
  EXPECT_EQ(r.loaded, 2u);
  EXPECT_EQ(r.kept, (std::vector<std::string>{"action.w"}));
  EXPECT_EQ(r.unexpected, (std::vector<std::string>{"pos_embed"}));
  EXPECT_EQ(logs.count("pos_embed"), 1u);
  EXPECT_EQ(vec({a.param(0), 4}), (std::vector<float>{1, 2, 3, 4}));
  EXPECT_EQ(vec({a.param(1), 2}), (std::vector<float>{1, -2}));
  EXPECT_EQ(vec({a.param(2), 3}), (std::vector<float>{0.5f, 0.5f, 0.5f}));
}

TEST(InitFrom, StrictErrorsNameTensorAndShapes) {
  TempDir d;
  auto expect = [](const InitFromConfig& c, const std::string& part) {
    auto a = cotrain_model();
    try {
      init_from(c, a);
      ADD_FAILURE();
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find(part), std::string::npos) << e.what();
    }
  };
  const std::string file = write_pretrained(d.path()).string();
  expect({.from = file, .rename = {{"blocks.", "video.blocks."}}}, "tensor 'action.w' (shape [3]) is missing");
  TempDir d2;
  const std::string wrong = write_pretrained(d2.path(), {3, 2}).string();
  expect({.from = wrong, .allow_missing = {"action.*"}, .rename = {{"blocks.", "video.blocks."}}},
         "tensor 'video.blocks.0.w' (from 'blocks.0.w') has shape [3, 2], expected [2, 2]");
  // strict = false keeps what does not fit.
  auto a = cotrain_model();
  const auto r = init_from({.from = wrong, .strict = false, .rename = {{"blocks.", "video.blocks."}}}, a);
  EXPECT_EQ(r.loaded, 1u);
  EXPECT_EQ(r.kept.size(), 2u);
}

TEST(InitFrom, FromARunDirectoryModelOrEma) {
  TempDir d;
  Model m;
  m.train(0, 3);
  CheckpointManager(d / "checkpoints").save(m.arena, m.ema.get(), m.opt.get(), m.state(3));
  Model fresh;
  init_from({.from = d.path().string()}, fresh.arena);
  EXPECT_EQ(weights_hash(fresh.arena), weights_hash(m.arena));
  init_from({.from = d.path().string(), .weights = "ema"}, fresh.arena);
  EXPECT_EQ(weights_hash(fresh.arena), weights_hash(m.arena.entries(), m.ema->weights()));
}

TEST(CheckpointConfigs, ReadsCheckpointAndInit) {
  toml::table t = toml::parse(R"(
[checkpoint]
every = 500
keep_last = 2
keep_every = 5000
best_metric = "eval.success"
best_mode = "max"
on_failure = "continue"
[init]
from = "runs/pretrain"
allow_missing = ["action.*", "bridge.*"]
rename = [{from = "blocks.", to = "video.blocks."}]
)");
  ConfigNode root(&t, "", "x.toml");
  CheckpointConfig c;
  read_config(root.child("checkpoint"), c);
  EXPECT_EQ(c.every, 500);
  EXPECT_EQ(c.best_mode, "max");
  EXPECT_EQ(c.on_failure, "continue");
  InitFromConfig i;
  read_config(root.child("init"), i);
  EXPECT_EQ(i.allow_missing.size(), 2u);
  ASSERT_EQ(i.rename.size(), 1u);
  EXPECT_EQ(i.rename[0].to, "video.blocks.");
  EXPECT_EQ(apply_rename(i.rename, "blocks.3.mlp.w"), "video.blocks.3.mlp.w");
  EXPECT_EQ(apply_rename(i.rename, "head.w"), "head.w");
}

}  // namespace
}  // namespace covar
