// The run config: base inheritance, overrides, and a table of bad configs, each with its
// one-line message naming file, line and column (and the nearest valid key where there is one).
#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>
#include <set>
#include <sstream>

#include "core/config_file.h"
#include "core/error.h"
#include "model/plan.h"
#include "trainer/run_config.h"

namespace covar {
namespace {
namespace fs = std::filesystem;

const std::string kTiny = std::string(COVAR_SOURCE_DIR) + "/configs/tiny.toml";

// This process's scratch folder, removed when the process exits (each test runs in its own).
const fs::path& scratch() {
  static const struct Scratch {
    fs::path dir = fs::temp_directory_path() / ("covar-cfg-" + std::to_string(::getpid()));
    ~Scratch() {
      std::error_code ec;
      fs::remove_all(dir, ec);
    }
  } s;
  return s.dir;
}

fs::path write(const std::string& name, const std::string& text) {
  const fs::path dir = scratch();
  fs::create_directories(dir);
  const fs::path p = dir / name;
  std::ofstream(p) << text;
  return p;
}

std::string error_of(const fs::path& p, const std::vector<std::string>& overrides = {}) {
  try {
    load_run_config(p.string(), overrides);
  } catch (const Error& e) {
    return e.what();
  }
  return "(no error)";
}

TEST(RunConfig, BaseInheritanceAndOverrides) {
  const RunConfig rc = load_run_config(
      kTiny, {"model.hidden=64", "model.action_hidden=64", "train.global_batch=8", "model.coupling=self"});
  EXPECT_EQ(rc.model.hidden, 64);                 // override
  EXPECT_EQ(rc.model.depth, 2);                   // from configs/model/tiny.toml through base
  EXPECT_EQ(rc.model.coupling, Coupling::kSelf);  // a bare word is a string
  EXPECT_EQ(rc.global_batch, 8);
  EXPECT_EQ(rc.stages.size(), 3u);
  EXPECT_EQ(rc.total_steps(), 10);
  EXPECT_EQ(rc.stage_start(2), 7);
  EXPECT_EQ(rc.clip.frames, rc.model.frames);  // the clip follows the model
}

struct BadCase {
  const char* name;
  const char* toml;
  const char* message;  // expected substring, after the file name
};

class BadConfig : public ::testing::TestWithParam<BadCase> {};

TEST_P(BadConfig, OneLineNamingWhereAndWhat) {
  const BadCase& c = GetParam();
  const std::string base = "base = \"" + kTiny + "\"\n";
  const fs::path p = write(std::string(c.name) + ".toml", base + c.toml);
  const std::string err = error_of(p);
  EXPECT_NE(err.find(c.message), std::string::npos) << "got: " << err;
  EXPECT_EQ(err.find('\n'), std::string::npos) << err;
}

INSTANTIATE_TEST_SUITE_P(
    Table, BadConfig,
    ::testing::Values(
        BadCase{"unknown_top", "bogus = 1\n", ".toml:2:1: unknown key 'bogus'"},
        BadCase{"unknown_nested", "[model]\nhiden = 3\n",
                ":3:1: unknown key 'model.hiden' (did you mean 'model.hidden'?)"},
        BadCase{"wrong_type", "[model]\nhidden = \"big\"\n",
                ":3:10: key 'model.hidden': expected an integer, got a string"},
        BadCase{"out_of_range", "[model]\nheads = 0\n", ":3:9: key 'model.heads': 0 is out of range [1, 256]"},
        BadCase{
            "bad_choice", "[model]\ncoupling = \"brige\"\n",
            ":3:12: key 'model.coupling': 'brige' is not one of bridge, self, cross, none (did you mean 'bridge'?)"},
        BadCase{"duplicate_key", "[train]\nshards = 2\nshards = 4\n",
                ".toml:4:10: Error while parsing key-value pair: cannot redefine existing integer 'shards'"},
        BadCase{"shards_split", "[train]\nglobal_batch = 6\nshards = 4\n",
                "key 'train.shards': 4 shards do not split global_batch 6 evenly"},
        BadCase{"stage_name", "[[stages]]\nname = \"pretrain\"\nsteps = 1\n",
                "'pretrain' is not one of video_pretrain, cotrain, refine"},
        BadCase{"stage_order",
                "[[stages]]\nname = \"cotrain\"\nsteps = 1\n[[stages]]\nname = \"video_pretrain\"\nsteps = 1\n",
                "stage 'video_pretrain' must come before the stages above it"},
        BadCase{"patch", "[model]\npatch = 5\n", "key 'model.patch': 5 does not divide the 16x16 grid"},
        BadCase{"clip_frames", "[data.clip]\nframes = 9\n", "key 'data.clip.frames': 9 differs from the model's 4"},
        BadCase{"optim_type", "[[stages]]\nname = \"refine\"\nsteps = 1\n[stages.optim]\nlr = \"fast\"\n",
                "key 'stages[0].optim.lr': expected a number, got a string"},
        BadCase{"unknown_stage_key", "[[stages]]\nname = \"refine\"\nstep = 1\n",
                "unknown key 'stages[0].step' (did you mean 'stages[0].steps'?)"},
        BadCase{"lr_nan", "[[stages]]\nname = \"refine\"\nsteps = 1\n[stages.optim]\nlr = nan\n",
                "key 'stages[0].optim.lr': nan is not a finite number"},
        BadCase{"ema_decay_nan", "[ema]\ndecay = nan\n", "key 'ema.decay': nan is not a finite number"},
        BadCase{"text_dropout_nan", "[flow]\ntext_dropout = nan\n",
                "key 'flow.text_dropout': nan is not a finite number"},
        BadCase{"val_fraction_nan", "[data.clip]\nval_fraction = nan\n",
                "key 'data.clip.val_fraction': nan is not a finite number"},
        BadCase{"lease_inf", "[train]\nlease_seconds = inf\n", "key 'train.lease_seconds': inf is not a finite number"},
        // A write to a stopped worker must not time out before the worker's lease expires.
        BadCase{"lease_vs_blocking", "[train]\nlease_seconds = 6.0\n",
                "key 'dds.max_blocking_ms': 10000 ms is less than twice the worker lease (6000 ms, from "
                "train.lease_seconds): a write to a stopped worker would time out before its lease expires"},
        BadCase{"dds_lease_vs_blocking", "[dds]\nlease_ms = 4000\nmax_blocking_ms = 5000\n",
                ":4:19: key 'dds.max_blocking_ms': 5000 ms is less than twice the worker lease (4000 ms, from "
                "dds.lease_ms)"},
        // Issue 16: the run directory is runs/NAME, so the name is one safe path component.
        BadCase{"run_name_escapes", "name = \"../..\"\n",
                ":2:8: key 'name': '../..' must be one path component of letters, digits, '.', '_' and '-'"},
        BadCase{"run_name_dotdot", "name = \"..\"\n", "key 'name': '..' is not a directory name"},
        BadCase{"run_name_empty", "name = \"\"\n", "key 'name': expected a non-empty name"},
        BadCase{"run_name_absolute", "name = \"/etc\"\n", "key 'name': '/etc' must be one path component"},
        BadCase{"schedule_kind", "[[stages]]\nname = \"refine\"\nsteps = 1\n[stages.schedule]\nkind = \"cosin\"\n",
                "(did you mean 'cosine'?)"},
        BadCase{"reduce_kind", "[train]\nreduce = \"worker\"\n",
                "key 'train.reduce': 'worker' is not one of workers, coordinator (did you mean 'workers'?)"},
        BadCase{"dds_peer_not_ipv4", "[dds]\nlisten = \"lo\"\npeers = [\"10.0.0.300\"]\n",
                "key 'dds.peers': '10.0.0.300' is not an IPv4 address"},
        BadCase{"dds_peers_without_listen", "[dds]\npeers = [\"10.0.0.2\"]\n", "key 'dds.peers': needs dds.listen"}),
    [](const auto& info) { return std::string(info.param.name); });

// An override reaches a stage by name, index or `*` (the same setter as a sweep's params).
TEST(RunConfig, OverridesReachStagesByNameIndexOrAll) {
  const RunConfig by_name = load_run_config(kTiny, {"stages.cotrain.optim.lr=5e-4"});
  EXPECT_EQ(by_name.stages[1].optim.lr, 5e-4);
  EXPECT_EQ(by_name.stages[0].optim.lr, 1e-3);  // the others keep theirs
  EXPECT_EQ(by_name.stages[2].optim.lr, 1e-3);
  EXPECT_EQ(load_run_config(kTiny, {"stages.2.steps=7"}).stages[2].steps, 7);
  const RunConfig all = load_run_config(kTiny, {"stages.*.steps=2"});
  for (const auto& st : all.stages) EXPECT_EQ(st.steps, 2) << st.name;
  EXPECT_NE(error_of(kTiny, {"stages.pretrain.steps=1"})
                .find("override 'stages.pretrain.steps=1': no entry 'pretrain' in [[stages]] (use a stage name, an "
                      "index or *)"),
            std::string::npos);
  EXPECT_NE(error_of(kTiny, {"stages.cotrain=1"}).find("'cotrain' names an entry of [[stages]], not a key"),
            std::string::npos);
}

TEST(RunConfig, MissingBaseCycleAndOverrideErrors) {
  EXPECT_NE(error_of(write("missing_base.toml", "base = \"nope.toml\"\n")).find("nope.toml: config file not found"),
            std::string::npos);
  write("cycle_b.toml", "base = \"cycle_a.toml\"\n");
  EXPECT_NE(error_of(write("cycle_a.toml", "base = \"cycle_b.toml\"\n")).find("a cycle"), std::string::npos);
  EXPECT_NE(error_of(kTiny, {"model.hidden=abc"}).find("key 'model.hidden': expected an integer, got a string"),
            std::string::npos);
  EXPECT_NE(error_of(kTiny, {"model.hidden"}).find("expected key=value"), std::string::npos);
  EXPECT_NE(error_of(kTiny, {"ema.decay=nan"}).find("key 'ema.decay': nan is not a finite number"), std::string::npos);
  EXPECT_NE(error_of(kTiny, {"flow.text_dropout=-inf"}).find("is not a finite number"), std::string::npos);
  EXPECT_NE(error_of(kTiny, {"name=../escaped"}).find("key 'name': '../escaped' must be one path component"),
            std::string::npos);
  EXPECT_EQ(load_run_config(kTiny, {"name=run-2.b_c"}).name, "run-2.b_c");
  EXPECT_NE(error_of(write("no_stages.toml", "[model]\nhidden = 8\n")).find("no [[stages]]"), std::string::npos);
}

// Every shipped run config (what a user starts from).
std::vector<std::string> shipped_run_configs() {
  std::vector<std::string> out;
  for (const auto& e : fs::recursive_directory_iterator(fs::path(COVAR_SOURCE_DIR) / "configs")) {
    const std::string rel = fs::relative(e.path(), fs::path(COVAR_SOURCE_DIR) / "configs").string();
    if (e.path().extension() == ".toml" && rel.rfind("model/", 0) != 0 && rel.rfind("sweeps/", 0) != 0)
      out.push_back(e.path().string());
  }
  std::sort(out.begin(), out.end());
  return out;
}

std::string value_text(const ConfigKey& k) {
  return to_toml_string(k.value);
}

// Whether a dotted key of the log (`stages[1].optim.lr`) is in a table.
bool has_key(const toml::table& t, const std::string& key) {
  const toml::table* cur = &t;
  const auto parts = split_dotted_key(key);
  for (size_t i = 0; i < parts.size(); ++i) {
    std::string p = parts[i];
    size_t index = 0;
    const bool indexed = p.find('[') != std::string::npos;
    if (indexed) index = std::stoul(p.substr(p.find('[') + 1)), p.resize(p.find('['));
    const toml::node* n = cur->get(p);
    if (!n) return false;
    if (indexed) {
      const toml::array* a = n->as_array();
      n = a && index < a->size() ? a->get(index) : nullptr;
    }
    if (i + 1 == parts.size()) return n != nullptr;
    cur = n ? n->as_table() : nullptr;
    if (!cur) return false;
  }
  return false;
}

// The key log says where each value came from, with its type and range; keys that follow
// another section have no default of their own.
TEST(RunConfig, EveryKeyKnowsItsTypeRangeAndSource) {
  const RunConfig rc = load_run_config(kTiny, {"model.hidden=64"});
  const ConfigLog& k = rc.keys;
  ASSERT_TRUE(k.contains("model.hidden") && k.contains("model.depth") && k.contains("name"));
  EXPECT_EQ(k.at("model.hidden").source, "command line");
  EXPECT_EQ(value_text(k.at("model.hidden")), "v = 64\n");
  EXPECT_EQ(k.at("model.depth").source, "base");
  EXPECT_EQ(fs::path(k.at("model.depth").origin).filename(), "tiny.toml");
  EXPECT_NE(k.at("model.depth").origin.find("model"), std::string::npos);
  EXPECT_EQ(k.at("name").source, "file");
  EXPECT_EQ(k.at("name").origin, kTiny);
  ASSERT_TRUE(k.contains("ema.start_step"));
  EXPECT_EQ(k.at("ema.start_step").source, "default");
  EXPECT_EQ(k.at("ema.decay").type, "float");
  EXPECT_EQ(k.at("ema.decay").range, "in [0, 1]");
  EXPECT_EQ(k.at("model.coupling").range, "one of {bridge, self, cross, none}");
  EXPECT_EQ(k.at("data.clip.frames").unset, "follows [model]");
  ASSERT_TRUE(k.contains("stages[1].optim.lr"));
  EXPECT_EQ(k.at("stages[1].optim.lr").type, "float");
  EXPECT_EQ(k.at("stages[1].optim.betas").type, "array of floats");
  const toml::array* betas = k.at("stages[1].optim.betas").value.get("v")->as_array();
  ASSERT_TRUE(betas && betas->size() == 2);
  EXPECT_EQ(betas->get(0)->value<double>(), 0.9);
  EXPECT_EQ(betas->get(1)->value<double>(), 0.999);
}

// A run's resolved config holds every default, reads back to the same values (what a worker and a
// resumed run do), and filling it again changes nothing; derived keys stay out.
TEST(RunConfig, ResolvedConfigHoldsEveryDefaultAndReadsBackTheSame) {
  const auto configs = shipped_run_configs();
  ASSERT_GE(configs.size(), 8u);
  for (const std::string& path : configs) {
    SCOPED_TRACE(path);
    const RunConfig rc = load_run_config(path);
    const std::string text = to_toml_string(rc.resolved);
    for (const auto& [key, k] : rc.keys) {
      if (k.source != "default") continue;
      EXPECT_EQ(has_key(rc.resolved, key), k.unset.empty()) << key;
    }
    const toml::table reread = toml::parse(text, std::string("config.toml"));
    const RunConfig again = parse_run_config(reread, "config.toml");
    EXPECT_EQ(to_toml_string(again.resolved), text);
    ASSERT_EQ(again.keys.size(), rc.keys.size());
    for (const auto& [key, k] : rc.keys) {
      ASSERT_TRUE(again.keys.contains(key)) << key;
      EXPECT_EQ(value_text(again.keys.at(key)), value_text(k)) << key;
    }
  }
}

// One resolved config (issue 18 item 8): the coordinator's RunConfig is a JobConfig, and a worker
// reading the resolved config it is sent gets the same job, from the same reader.
TEST(RunConfig, WorkerReadsTheCoordinatorsJobFromTheResolvedConfig) {
  for (const std::string& path : shipped_run_configs()) {
    SCOPED_TRACE(path);
    const RunConfig rc = load_run_config(path, {"train.inject_nonfinite_steps=[3]"});
    const JobConfig w = read_job_config(toml::parse(to_toml_string(rc.resolved)), "coordinator config");
    EXPECT_EQ(w.seed, rc.seed);
    EXPECT_EQ(w.data_path, rc.data_path);
    EXPECT_EQ(w.text_embeddings, rc.text_embeddings);
    EXPECT_EQ(w.global_batch, rc.global_batch);
    EXPECT_EQ(w.shards, rc.shards);
    EXPECT_EQ(w.refine_clips, rc.refine_clips);
    EXPECT_EQ(w.precision, rc.precision);
    EXPECT_EQ(w.stage_kinds, rc.stage_kinds);
    EXPECT_EQ(w.inject_nonfinite_steps, std::vector<int64_t>{3});
    ASSERT_EQ(rc.stage_kinds.size(), rc.stages.size());
    for (size_t i = 0; i < rc.stages.size(); ++i) EXPECT_EQ(stage_name(rc.stage_kinds[i]), rc.stages[i].name);
    EXPECT_EQ(w.clip.frames, rc.clip.frames);
    EXPECT_EQ(w.clip.action_stride, rc.clip.action_stride);
    EXPECT_EQ(w.clip.height, rc.clip.height);
    EXPECT_EQ(w.clip.start, rc.clip.start);
    EXPECT_EQ(w.clip.tasks, rc.clip.tasks);
    EXPECT_EQ(w.flow.shift_scale, rc.flow.shift_scale);
    const ModelPlan a = plan_model(w.model, &w.refine), b = plan_model(rc.model, &rc.refine);
    EXPECT_EQ(a.total_params, b.total_params);
    EXPECT_EQ(a.train_flops_per_sample, b.train_flops_per_sample);
  }
  // The worker's read validates as the coordinator's does: one line naming the key.
  toml::table bad = load_run_config(kTiny).resolved;
  bad["train"].as_table()->insert_or_assign("shards", 3);
  try {
    read_job_config(bad, "coordinator config");
    ADD_FAILURE() << "3 shards of a batch of 8 were accepted";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("coordinator config: key 'train.shards': 3 shards do not split"),
              std::string::npos)
        << e.what();
  }
}

// docs/configs.md names every key a reader takes, in its section's row.
TEST(ConfigDocs, EveryKeyIsInConfigsMd) {
  std::ifstream in(fs::path(COVAR_SOURCE_DIR) / "docs" / "configs.md");
  std::vector<std::string> lines;
  for (std::string l; std::getline(in, l);) lines.push_back(l);
  ASSERT_FALSE(lines.empty());
  auto row_of = [&](const std::string& marker) -> const std::string* {
    for (const auto& l : lines)
      if (l.rfind("| " + marker, 0) == 0) return &l;
    return nullptr;
  };
  std::set<std::string> keys;
  for (const std::string& path : shipped_run_configs())
    for (const auto& [key, k] : load_run_config(path).keys) keys.insert(key);
  ASSERT_GE(keys.size(), 100u);
  for (const std::string& key : keys) {
    const auto parts = split_dotted_key(key);
    std::string leaf = parts.back();
    if (const size_t br = leaf.find('['); br != std::string::npos) leaf.resize(br);
    std::string marker = "top level";
    if (parts.size() > 1) marker = parts[0].rfind("stages[", 0) == 0 ? "`[[stages]]`" : "`[" + parts[0] + "]`";
    const std::string* row = row_of(marker);
    ASSERT_NE(row, nullptr) << "docs/configs.md has no row for " << marker << " (key " << key << ")";
    EXPECT_NE(row->find("`" + leaf + "`"), std::string::npos)
        << "docs/configs.md: key '" << key << "' is not in the " << marker << " row";
  }
}

}  // namespace
}  // namespace covar
