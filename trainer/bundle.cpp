#include "trainer/bundle.h"

#include <fmt/format.h>

#include <algorithm>
#include <charconv>
#include <sstream>

#include <unistd.h>

#include "checkpoints/init_from.h"
#include "checkpoints/safetensors.h"
#include "checkpoints/weights_hash.h"
#include "core/config_file.h"
#include "core/error.h"

namespace covar {
namespace fs = std::filesystem;
using nlohmann::json;

namespace {

constexpr const char* kManifest = "manifest.json";
constexpr const char* kConfig = "config.toml";
constexpr const char* kPolicy = "policy.json";
constexpr const char* kModel = "model.safetensors";
constexpr const char* kRefine = "refine.safetensors";
constexpr const char* kTextEmbeddings = "text_embeddings.safetensors";

// Bytes written by write_safetensors, kept for write_file_atomic.
class StringSink : public FileSink {
 public:
  std::string bytes;
  void write(const void* data, size_t n) override { bytes.append(static_cast<const char*>(data), n); }
  void sync() override {}
  void close() override {}
};

std::string arena_safetensors(const ParamArena<float>& a, const std::string& content) {
  std::vector<TensorData> t;
  for (const auto& e : a.entries())
    t.push_back({e.name, DType::F32, e.shape, a.params().data() + e.offset, e.numel * sizeof(float)});
  StringSink s;
  write_safetensors(s, t, {{"format", "pt"}, {"covar.content", content}});
  return std::move(s.bytes);
}

// The sections of a resolved run config that inference reads (trainer/bundle.h).
toml::table inference_config(const RunConfig& rc) {
  const toml::table& r = rc.resolved;
  toml::table t;
  auto copy = [](toml::table& to, const char* key, const toml::node* n) {
    if (n) n->visit([&](const auto& v) { to.insert(key, v); });
  };
  for (const char* key : {"name", "seed", "model", "flow", "sample", "refine", "eval"}) copy(t, key, r.get(key));
  toml::table data;
  if (const toml::table* d = r["data"].as_table()) copy(data, "clip", d->get("clip"));
  if (rc.model.text.encoder == TextSource::kPrecomputed) data.insert("text_embeddings", kTextEmbeddings);
  if (!data.empty()) t.insert("data", std::move(data));
  toml::table train;
  train.insert("eval_episodes", rc.train.eval_episodes);
  t.insert("train", std::move(train));
  return t;
}

json sim_json(const data::SimConfig& s) {
  return {{"joints", s.joints},
          {"reach", s.reach},
          {"substeps", s.substeps},
          {"max_frames", s.max_frames},
          {"action_space", s.action_space},
          {"scenes", s.scenes}};
}

json normalizer_json(const data::ActionNormalizer& n) {
  return {{"mode", n.mode},
          {"offset", n.offset},
          {"scale", n.scale},
          {"delta_rows", n.delta_rows},
          {"delta_offset", n.delta_offset},
          {"delta_scale", n.delta_scale}};
}

// policy.json: everything inference needs that is neither weights nor config.
json policy_json(OpenedRun& run) {
  const RunConfig& rc = run.config;
  const ModelConfig& m = rc.model;
  const data::Dataset& ds = *run.dataset;
  const data::ClipConfig& clip = rc.clip;
  json j;
  j["tokenizer"] = {{"pad", Tokenizer::kPad}, {"unk", Tokenizer::kUnk}, {"words", run.runner->tokenizer().words()}};
  j["normalizer"] = normalizer_json(run.runner->train_sampler().normalizer());
  j["action_stats"] = ds.stats.to_json();
  const int rh = ds.episodes.empty() ? m.height : ds.episodes[0].height;
  const int rw = ds.episodes.empty() ? m.width : ds.episodes[0].width;
  j["image"] = {{"height", m.height},
                {"width", m.width},
                {"channels", m.channels},
                {"source_height", rh},
                {"source_width", rw},
                {"input",
                 "RGB uint8 (height, width, 3), upright; resized as training clips were to the "
                 "model's (3, height, width) in [-1, 1]"}};
  j["actions"] = {{"steps", m.action_steps},
                  {"dims", m.action_dim},
                  {"action_stride", clip.action_stride},
                  {"frame_stride", clip.frame_stride},
                  {"frames", m.frames},
                  {"mode", kind_name(clip.actions, data::kClipActionsNames)},
                  {"space", ds.sim_joints > 0 ? ds.sim_config().action_space : std::string("dataset")},
                  {"row0", "the joint state a0 the plan starts from"}};
  j["dataset"] = {{"format", ds.format}, {"sim_joints", ds.sim_joints}, {"sim_scenes", ds.sim_scenes}};
  if (ds.sim_joints > 0) {
    const SimSetup s = sim_setup(ds, clip);
    j["sim"] = sim_json(s.sim);
    j["eval"] = {{"seed", rc.seed},
                 {"episodes_per_task", rc.train.eval_episodes},
                 {"tasks", s.tasks},
                 {"render_height", s.render_height},
                 {"render_width", s.render_width}};
  } else {
    j["sim"] = nullptr;
  }
  return j;
}

// Checked reads of policy.json / manifest.json: every failure names the file and the key.
struct JsonReader {
  std::string file;
  const json& at(const json& obj, const std::string& key, const std::string& path) const {
    if (!obj.is_object() || !obj.contains(key)) fail("{}: key '{}': missing", file, path);
    return obj[key];
  }
  template <class T>
  T get(const json& obj, const std::string& key, const std::string& path) const {
    const json& v = at(obj, key, path);
    try {
      return v.get<T>();
    } catch (const json::exception&) {
      fail("{}: key '{}': wrong type ({})", file, path, v.type_name());
    }
  }
};

json read_json_file(const fs::path& p) {
  const std::vector<uint8_t> b = read_file_bytes(p);
  try {
    return json::parse(b.begin(), b.end());
  } catch (const json::parse_error& e) {
    fail("{}: not valid JSON ({})", p.string(), e.what());
  }
}

// Verifies the manifest's files: each present with its size and XXH3-64; no file left out.
json verify_manifest(const fs::path& dir) {
  const fs::path mf = dir / kManifest;
  if (!fs::exists(mf)) fail("{}: not a bundle (no manifest.json)", dir.string());
  const json m = read_json_file(mf);
  const JsonReader r{mf.string()};
  if (r.get<std::string>(m, "format", "format") != kBundleFormat)
    fail("{}: key 'format': not \"{}\"", mf.string(), kBundleFormat);
  const int version = r.get<int>(m, "version", "version");
  if (version != kBundleVersion)
    fail("{}: key 'version': {} (this covar reads version {})", mf.string(), version, kBundleVersion);
  const json& files = r.at(m, "files", "files");
  if (!files.is_object()) fail("{}: key 'files': expected an object", mf.string());
  for (const char* need : {kConfig, kPolicy, kModel})
    if (!files.contains(need)) fail("{}: key 'files.{}': missing", mf.string(), need);
  for (const auto& [name, want] : files.items()) {
    if (name.find('/') != std::string::npos || name == kManifest || name.starts_with("."))
      fail("{}: key 'files.{}': not a file name of the bundle", mf.string(), name);
    const fs::path p = dir / name;
    if (!fs::is_regular_file(p)) fail("{}: missing (listed in manifest.json)", p.string());
    const uint64_t size = r.get<uint64_t>(want, "size", "files." + name + ".size");
    const std::string xxh3 = r.get<std::string>(want, "xxh3", "files." + name + ".xxh3");
    const FileDigest d = digest_file(p);
    if (d.size != size || hex64(d.xxh3) != xxh3)
      fail(
          "{}: {} bytes with xxh3 {}, manifest.json says {} bytes with xxh3 {} (the bundle is "
          "damaged)",
          p.string(), d.size, hex64(d.xxh3), size, xxh3);
  }
  return m;
}

std::vector<double> doubles(const JsonReader& r, const json& obj, const std::string& key, const std::string& path,
                            size_t want) {
  const auto v = r.get<std::vector<double>>(obj, key, path);
  if (v.size() != want) fail("{}: key '{}': {} values, expected {}", r.file, path, v.size(), want);
  return v;
}

}  // namespace

bool is_bundle(const fs::path& p) {
  std::error_code ec;
  if (!fs::is_regular_file(p / kManifest, ec)) return false;
  try {
    const json m = read_json_file(p / kManifest);
    return m.is_object() && m.value("format", "") == kBundleFormat;
  } catch (const Error&) {
    return false;
  }
}

ExportSummary export_bundle(const std::string& src, const fs::path& out_in, FileSystem& fsys) {
  const fs::path out = fs::absolute(out_in).lexically_normal();
  std::error_code ec;
  if (fs::exists(fs::symlink_status(out, ec)))
    fail("{}: already exists (export writes a new directory: remove it or choose another --out)", out.string());
  const fs::path parent = out.parent_path();
  if (!fs::is_directory(parent, ec)) fail("{}: no such directory (the parent of --out)", parent.string());

  OpenedRun run = open_run(src);
  std::vector<std::pair<std::string, std::string>> files;  // written in this order, manifest last
  const toml::table cfg = inference_config(run.config);
  files.emplace_back(
      kConfig, "# covar policy bundle: the inference sections of the run's resolved config\n" + to_toml_string(cfg));
  files.emplace_back(kPolicy, policy_json(run).dump(2) + "\n");
  files.emplace_back(kModel, arena_safetensors(run.cotrain->arena(), run.weights.weights));
  if (run.refine) files.emplace_back(kRefine, arena_safetensors(run.refine->arena(), run.weights.refine_weights));
  if (run.config.model.text.encoder == TextSource::kPrecomputed) {
    const std::vector<uint8_t> b = read_file_bytes(run.config.text_embeddings);
    files.emplace_back(kTextEmbeddings, std::string(b.begin(), b.end()));
  }
  json manifest = {{"format", kBundleFormat}, {"version", kBundleVersion},
                   {"name", run.config.name}, {"step", run.step},
                   {"stage", run.stage},      {"source", fs::absolute(src).lexically_normal().string()}};
  manifest.update(run.weights.to_json());
  json listed = json::object();
  ExportSummary summary{{}, run.step, run.stage, run.weights};
  for (const auto& [name, bytes] : files) {
    listed[name] = {{"size", bytes.size()}, {"xxh3", hex64(xxh3_64(bytes.data(), bytes.size()))}};
    summary.files.emplace_back(name, bytes.size());
  }
  manifest["files"] = listed;
  files.emplace_back(kManifest, manifest.dump(2) + "\n");

  const fs::path tmp = parent / fmt::format(".{}.tmp-{}", out.filename().string(), ::getpid());
  fs::remove_all(tmp, ec);  // a crashed export of this PID's
  try {
    fsys.make_dir(tmp);
    for (const auto& [name, bytes] : files) write_file_atomic(tmp / name, bytes, 0644, fsys);
    fsys.sync_dir(tmp);
    if (fs::exists(fs::symlink_status(out, ec))) fail("{}: appeared during the export", out.string());
    fsys.rename(tmp, out);
    fsys.sync_dir(parent);
  } catch (const Error& e) {
    fs::remove_all(tmp, ec);
    fail("export {}: {} (nothing was written)", out.string(), e.what());
  } catch (const fs::filesystem_error& e) {
    fs::remove_all(tmp, ec);
    fail("export {}: {} (nothing was written)", out.string(), e.what());
  }
  return summary;
}

Policy::~Policy() = default;

std::unique_ptr<Policy> Policy::open(const std::string& path) {
  if (covar::is_bundle(path)) return open_bundle(path);
  if (fs::exists(fs::path(path) / kManifest) && !fs::exists(fs::path(path) / "config.toml"))
    verify_manifest(path);  // a damaged bundle: say what is wrong with it
  std::unique_ptr<Policy> p(new Policy);
  p->path_ = path;
  p->run_ = std::make_unique<OpenedRun>(open_run(path));
  OpenedRun& r = *p->run_;
  p->config_ = r.config;
  p->norm_ = &r.runner->train_sampler().normalizer();
  p->layout_ = r.dataset.get();
  p->cotrain_ = r.cotrain;
  p->refine_ = r.refine.get();
  if (r.dataset->sim_joints > 0) p->sim_ = sim_setup(*r.dataset, r.config.clip);
  p->step_ = r.step;
  p->stage_ = r.stage;
  p->weights_ = r.weights;
  return p;
}

std::unique_ptr<Policy> Policy::open_bundle(const fs::path& dir) {
  const json manifest = verify_manifest(dir);
  std::unique_ptr<Policy> p(new Policy);
  p->path_ = dir;
  const std::string cfg_file = (dir / kConfig).string();
  p->config_ = parse_run_config(load_config_file(cfg_file), cfg_file, /*require_stages=*/false);
  RunConfig& rc = p->config_;
  const ModelConfig& m = rc.model;
  const int L = m.action_dim;

  const fs::path pj = dir / kPolicy;
  const json j = read_json_file(pj);
  const JsonReader r{pj.string()};
  const JsonReader mr{(dir / kManifest).string()};
  p->step_ = mr.get<int64_t>(manifest, "step", "step");
  p->stage_ = mr.get<std::string>(manifest, "stage", "stage");
  p->weights_.weights = mr.get<std::string>(manifest, "weights", "weights");
  {
    const std::string h = mr.get<std::string>(manifest, "weights_hash", "weights_hash");
    const auto [end, ec] = std::from_chars(h.data(), h.data() + h.size(), p->weights_.hash, 16);
    if (ec != std::errc() || end != h.data() + h.size() || h.size() != 16)
      fail("{}: key 'weights_hash': '{}' is not 16 hex digits", mr.file, h);
  }

  const json& tok = r.at(j, "tokenizer", "tokenizer");
  auto words = r.get<std::vector<std::string>>(tok, "words", "tokenizer.words");
  if (!std::is_sorted(words.begin(), words.end()) || std::adjacent_find(words.begin(), words.end()) != words.end())
    fail("{}: key 'tokenizer.words': not sorted and unique (ids follow the sorted words)", pj.string());
  if (int(words.size()) + 2 > m.text.vocab_size)
    fail("{}: key 'tokenizer.words': {} words do not fit model.text.vocab_size {}", pj.string(), words.size(),
         m.text.vocab_size);
  p->tokenizer_ = Tokenizer(std::move(words));

  const json& nj = r.at(j, "normalizer", "normalizer");
  data::ActionNormalizer& n = p->bundle_norm_;
  n.mode = r.get<std::string>(nj, "mode", "normalizer.mode");
  n.offset = doubles(r, nj, "offset", "normalizer.offset", size_t(L));
  n.scale = doubles(r, nj, "scale", "normalizer.scale", size_t(L));
  n.delta_rows = r.get<int>(nj, "delta_rows", "normalizer.delta_rows");
  if (n.delta_rows < 0 || n.delta_rows > m.action_steps)
    fail("{}: key 'normalizer.delta_rows': {} (0..{})", pj.string(), n.delta_rows, m.action_steps);
  n.delta_offset = doubles(r, nj, "delta_offset", "normalizer.delta_offset", size_t(n.delta_rows) * L);
  n.delta_scale = doubles(r, nj, "delta_scale", "normalizer.delta_scale", size_t(n.delta_rows) * L);
  p->norm_ = &p->bundle_norm_;

  data::Dataset& lay = p->bundle_layout_;
  lay.path = dir.string();
  lay.format = "bundle";
  lay.action_dim = L;
  lay.stats = data::ActionStats::from_json(r.at(j, "action_stats", "action_stats"), pj.string(), L);
  const json& dj = r.at(j, "dataset", "dataset");
  lay.sim_joints = r.get<int>(dj, "sim_joints", "dataset.sim_joints");
  lay.sim_scenes = r.get<std::string>(dj, "sim_scenes", "dataset.sim_scenes");
  p->layout_ = &lay;
  const json& img = r.at(j, "image", "image");
  if (r.get<int>(img, "height", "image.height") != m.height || r.get<int>(img, "width", "image.width") != m.width)
    fail("{}: key 'image': {}x{} differs from config.toml's model {}x{}", pj.string(), img.value("height", 0),
         img.value("width", 0), m.height, m.width);

  const json& sj = r.at(j, "sim", "sim");
  if (!sj.is_null()) {
    SimSetup s;
    s.sim.joints = r.get<int>(sj, "joints", "sim.joints");
    s.sim.reach = r.get<double>(sj, "reach", "sim.reach");
    s.sim.substeps = r.get<int>(sj, "substeps", "sim.substeps");
    s.sim.max_frames = r.get<int>(sj, "max_frames", "sim.max_frames");
    s.sim.action_space = r.get<std::string>(sj, "action_space", "sim.action_space");
    s.sim.scenes = r.get<std::string>(sj, "scenes", "sim.scenes");
    const json& ej = r.at(j, "eval", "eval");
    s.tasks = r.get<std::vector<std::string>>(ej, "tasks", "eval.tasks");
    for (const std::string& t : s.tasks) data::find_task(t);  // fails naming an unknown task
    s.render_height = r.get<int>(ej, "render_height", "eval.render_height");
    s.render_width = r.get<int>(ej, "render_width", "eval.render_width");
    if (s.render_height < 1 || s.render_width < 1 || s.render_height > data::kMaxImageSide ||
        s.render_width > data::kMaxImageSide)
      fail("{}: key 'eval.render_height': {}x{} is not an image size", pj.string(), s.render_height, s.render_width);
    if (s.sim.joints < 3 || s.sim.joints > 8) fail("{}: key 'sim.joints': {} (3..8)", pj.string(), s.sim.joints);
    const int sim_l = s.sim.action_space == "ee" ? 3 : s.sim.joints + 1;
    if (sim_l != L)
      fail("{}: key 'sim': the simulator's actions have {} dims, model.action_dim is {}", pj.string(), sim_l, L);
    p->sim_ = std::move(s);
  }

  if (m.text.encoder == TextSource::kPrecomputed) {
    rc.text_embeddings = (dir / kTextEmbeddings).string();
    p->text_ = std::make_unique<data::TextEmbeddings>(rc.text_embeddings);
  }

  p->bundle_cotrain_ = std::make_unique<CovarModel<float>>(rc.model_for(StageKind::kCotrain));
  InitFromConfig ic;
  ic.from = (dir / kModel).string();
  init_from(ic, p->bundle_cotrain_->arena());
  p->cotrain_ = p->bundle_cotrain_.get();
  if (weights_hash(p->cotrain_->arena()) != p->weights_.hash)
    fail("{}: weights_hash {} differs from manifest.json's {}", ic.from, hex64(weights_hash(p->cotrain_->arena())),
         hex64(p->weights_.hash));
  if (fs::exists(dir / kRefine)) {
    p->bundle_refine_ = std::make_unique<RefineModel<float>>(rc.refine, rc.model);
    ic.from = (dir / kRefine).string();
    init_from(ic, p->bundle_refine_->arena());
    p->refine_ = p->bundle_refine_.get();
    p->weights_.refine_weights = manifest.value("refine_weights", "model");
    p->weights_.refine_hash = weights_hash(p->refine_->arena());
  }
  return p;
}

SamplingContext Policy::context() const {
  if (run_) return sampling_context(*run_->runner);
  return {config_.job(), tokenizer_, bundle_norm_, text_.get(), config_.text_embeddings};
}

int Policy::scene_count() const {
  if (!sim_) return 0;
  return 2 * int(sim_->tasks.size()) * std::max(0, config_.train.eval_episodes);
}

data::EvalEpisode Policy::scene(int k) const {
  if (!sim_) fail("{}: no simulator (the policy was not trained on simulator data): no scenes", path_.string());
  const data::Sim sim(sim_->sim);
  EvalScenes sc = eval_scenes(sim, sim_->tasks, config_.seed, config_.train.eval_episodes, "both");
  if (k < 0 || k >= int(sc.episodes.size()))
    fail("scene {}: {} has {} evaluation scenes (0..{})", k, path_.string(), sc.episodes.size(),
         int(sc.episodes.size()) - 1);
  return sc.episodes[size_t(k)];
}

std::vector<float> Policy::normalised_state(const std::vector<float>& raw) const {
  const int L = config_.model.action_dim;
  if (int(raw.size()) != L)
    fail("joint state of {} values: the policy's actions have {} dims (model.action_dim)", raw.size(), L);
  std::vector<float> out(static_cast<size_t>(L), 0.0f);
  norm_->normalize(raw.data(), out.data(), 1);
  return out;
}

}  // namespace covar
