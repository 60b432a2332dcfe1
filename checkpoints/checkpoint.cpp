#include "checkpoints/checkpoint.h"

#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <ctime>
#include <functional>
#include <map>
#include <set>

#include <spdlog/spdlog.h>

#include "checkpoints/safetensors.h"
#include "core/config.h"
#include "core/error.h"
#include "core/file_io.h"
#include "optim/adamw.h"
#include "optim/ema.h"

namespace covar {
namespace fs = std::filesystem;
using nlohmann::json;

namespace {

constexpr const char* kFormat = "covar-checkpoint-1";
constexpr const char* kModel = "model.safetensors";
constexpr const char* kEma = "ema.safetensors";
constexpr const char* kOptim = "optimizer.safetensors";
constexpr const char* kTables = "tables.safetensors";
constexpr const char* kState = "state.json";
constexpr const char* kDone = "DONE";

struct Written {
  uint64_t size = 0, xxh3 = 0;
};

Written write_file(FileSystem& fsys, const fs::path& path, const std::function<void(FileSink&)>& body) {
  HashingSink s(fsys.create(path));
  body(s);
  s.sync();
  s.close();
  return {s.size(), s.hash()};
}

Written write_text(FileSystem& fsys, const fs::path& path, const std::string& text) {
  return write_file(fsys, path, [&](FileSink& s) { s.write(text.data(), text.size()); });
}

std::vector<TensorData> arena_tensors(const std::vector<TensorEntry>& entries, std::span<const float> buf,
                                      const std::string& prefix = "") {
  std::vector<TensorData> out;
  out.reserve(entries.size());
  for (const auto& e : entries) {
    COVAR_ASSERT(e.offset + e.numel <= buf.size());
    out.push_back({prefix + e.name, DType::F32, e.shape, buf.data() + e.offset, e.numel * sizeof(float)});
  }
  return out;
}

json file_entry(const Written& w) {
  return {{"size", w.size}, {"xxh3", hex64(w.xxh3)}};
}

// Checks `dir/name` against {"size", "xxh3"}; returns the problem or "".
std::string check_digest(const fs::path& path, const json& want, const uint8_t* data = nullptr, size_t size = 0) {
  if (!want.is_object() || !want.contains("size") || !want.contains("xxh3") || !want["size"].is_number_unsigned() ||
      !want["xxh3"].is_string())
    return fmt::format("{}: malformed checksum entry", path.filename().string());
  FileDigest d;
  if (data) {
    d.size = size, d.xxh3 = xxh3_64(data, size);
  } else {
    std::error_code ec;
    if (!fs::exists(path, ec)) return fmt::format("{} is missing", path.filename().string());
    try {
      d = digest_file(path);
    } catch (const Error& e) {
      return e.what();
    }
  }
  if (d.size != want["size"].get<uint64_t>())
    return fmt::format("{} has {} bytes, expected {} (truncated?)", path.filename().string(), d.size,
                       want["size"].get<uint64_t>());
  if (hex64(d.xxh3) != want["xxh3"].get<std::string>())
    return fmt::format("{} checksum {} does not match {} (corrupt)", path.filename().string(), hex64(d.xxh3),
                       want["xxh3"].get<std::string>());
  return "";
}

// DONE and state.json; returns the parsed state.json or sets problem.
std::optional<json> read_verified_state(const fs::path& dir, std::string& problem) {
  std::error_code ec;
  if (!fs::exists(dir / kDone, ec)) {
    problem = "no DONE marker (incomplete write)";
    return std::nullopt;
  }
  json done;
  try {
    const auto b = read_file_bytes(dir / kDone);
    done = json::parse(b.begin(), b.end());
  } catch (const std::exception& e) {
    problem = fmt::format("DONE is unreadable: {}", e.what());
    return std::nullopt;
  }
  if (!done.is_object() || !done.contains(kState)) {
    problem = "DONE does not name state.json's checksum";
    return std::nullopt;
  }
  if (!fs::exists(dir / kState, ec)) {
    problem = "state.json is missing";
    return std::nullopt;
  }
  std::vector<uint8_t> sb;
  try {
    sb = read_file_bytes(dir / kState);
  } catch (const Error& e) {
    problem = e.what();
    return std::nullopt;
  }
  problem = check_digest(dir / kState, done[kState], sb.data(), sb.size());
  if (!problem.empty()) return std::nullopt;
  json state;
  try {
    state = json::parse(sb.begin(), sb.end());
  } catch (const std::exception& e) {
    problem = fmt::format("state.json is not valid JSON: {}", e.what());
    return std::nullopt;
  }
  if (!state.is_object() || state.value("format", "") != kFormat || !state.contains("files") ||
      !state["files"].is_object() || !state["files"].contains(kModel)) {
    problem = fmt::format("state.json is not a {} state (format, files, model.safetensors)", kFormat);
    return std::nullopt;
  }
  return state;
}

void load_strict(const SafetensorsFile& f, const std::vector<TensorEntry>& entries, std::span<float> dst,
                 const std::string& prefix) {
  for (const auto& e : entries) {
    const std::string name = prefix + e.name;
    const auto* t = f.find(name);
    if (!t) fail("{}: tensor '{}' is missing (expected shape {})", f.name(), name, shape_str(e.shape));
    if (t->shape != e.shape)
      fail("{}: tensor '{}' has shape {}, expected {}", f.name(), name, shape_str(t->shape), shape_str(e.shape));
    f.to_float(*t, dst.subspan(e.offset, e.numel));
  }
}

void reject_unexpected(const SafetensorsFile& f, const std::set<std::string>& expected) {
  for (const auto& t : f.tensors())
    if (!expected.contains(t.name))
      fail("{}: unexpected tensor '{}' (shape {}): the model has no such parameter", f.name(), t.name,
           shape_str(t.shape));
}

}  // namespace

void read_config(const ConfigNode& n, CheckpointConfig& c) {
  n.read_in_range<int64_t>("every", c.every, 0, INT64_MAX);
  n.read_in_range<int64_t>("keep_last", c.keep_last, 0, INT64_MAX);
  n.read_in_range<int64_t>("keep_every", c.keep_every, 0, INT64_MAX);
  n.read("best_metric", c.best_metric);
  n.read_choice("best_mode", c.best_mode, {"min", "max"});
  n.read_choice("on_failure", c.on_failure, {"stop", "continue"});
  n.check_unknown();
}

json state_to_json(const TrainState& s) {
  return {{"step", s.step},
          {"stage", s.stage},
          {"stage_step", s.stage_step},
          {"seed", s.seed},
          {"rng", s.rng},
          {"data_cursor", s.data_cursor},
          {"schedule", s.schedule},
          {"skipped_steps", s.skipped_steps},
          {"config_hash", s.config_hash},
          {"metrics", s.metrics},
          {"extra", s.extra}};
}

TrainState state_from_json(const json& j, const std::string& where) {
  TrainState s;
  auto get = [&](const char* key, auto& out, bool (json::*is)() const noexcept) {
    if (!j.contains(key)) fail("{}: state field '{}' is missing", where, key);
    if (!(j[key].*is)()) fail("{}: state field '{}' has the wrong type ({})", where, key, j[key].type_name());
    out = j[key].get<std::remove_reference_t<decltype(out)>>();
  };
  get("step", s.step, &json::is_number_integer);
  get("stage", s.stage, &json::is_string);
  get("stage_step", s.stage_step, &json::is_number_integer);
  get("seed", s.seed, &json::is_number_unsigned);
  get("rng", s.rng, &json::is_object);
  get("data_cursor", s.data_cursor, &json::is_object);
  get("schedule", s.schedule, &json::is_object);
  get("skipped_steps", s.skipped_steps, &json::is_number_integer);
  get("config_hash", s.config_hash, &json::is_string);
  get("metrics", s.metrics, &json::is_object);
  get("extra", s.extra, &json::is_object);
  return s;
}

std::string step_dir_name(int64_t step) {
  return fmt::format("step-{:08d}", step);
}

std::optional<int64_t> parse_step_dir_name(const std::string& name) {
  if (name.size() < 6 || name.compare(0, 5, "step-") != 0) return std::nullopt;
  int64_t v = 0;
  for (size_t i = 5; i < name.size(); ++i) {
    if (name[i] < '0' || name[i] > '9' || v > (INT64_MAX - 9) / 10) return std::nullopt;
    v = v * 10 + (name[i] - '0');
  }
  return v;
}

CheckpointStatus verify_checkpoint(const fs::path& dir) {
  CheckpointStatus st;
  st.dir = dir;
  st.step = parse_step_dir_name(dir.filename().string()).value_or(-1);
  std::error_code ec;
  st.complete = fs::exists(dir / kDone, ec);
  auto state = read_verified_state(dir, st.problem);
  if (!state) return st;
  for (auto it = (*state)["files"].begin(); it != (*state)["files"].end(); ++it) {
    st.problem = check_digest(dir / it.key(), it.value());
    if (!st.problem.empty()) return st;
  }
  if (!(*state).contains("step") || !(*state)["step"].is_number_integer() ||
      (*state)["step"].get<int64_t>() != st.step) {
    st.problem = fmt::format("state.json step does not match the directory name");
    return st;
  }
  st.valid = true;
  return st;
}

CheckpointManager::CheckpointManager(fs::path checkpoints_dir, CheckpointConfig config, FileSystem* fs)
    : dir_(std::move(checkpoints_dir)), config_(std::move(config)), fs_(fs ? fs : &default_file_system()) {}

fs::path CheckpointManager::save(const ParamArena<float>& model, const Ema* ema, const AdamW* optimizer,
                                 const TrainState& state) {
  COVAR_ASSERT(state.step >= 0);
  const std::string name = step_dir_name(state.step);
  const fs::path final_dir = dir_ / name;
  const std::string pid = std::to_string(::getpid());
  const fs::path tmp = dir_ / (".tmp-" + name + "." + pid);
  std::error_code ec;
  try {
    if (!fs::is_directory(dir_, ec)) {
      fs::create_directories(dir_, ec);
      if (ec) fail("{}: cannot create directory: {}", dir_.string(), ec.message());
      fs_->sync_dir(dir_.parent_path().empty() ? fs::path(".") : dir_.parent_path());
    }
    // Leftovers of crashed saves (never visible as step-* names).
    for (const auto& d : fs::directory_iterator(dir_, ec)) {
      const std::string n = d.path().filename().string();
      if (n.starts_with(".tmp-step-") || n.starts_with(".old-step-")) fs::remove_all(d.path(), ec);
    }
    fs_->make_dir(tmp);

    const std::map<std::string, std::string> meta = {{"format", "pt"}, {"covar.step", std::to_string(state.step)}};
    json files = json::object();
    auto write_st = [&](const char* file, const std::vector<TensorData>& tensors, const char* kind) {
      auto m = meta;
      m["covar.content"] = kind;
      files[file] = file_entry(write_file(*fs_, tmp / file, [&](FileSink& s) { write_safetensors(s, tensors, m); }));
    };
    write_st(kModel, arena_tensors(model.entries(), model.params()), "model");
    if (ema) write_st(kEma, arena_tensors(model.entries(), ema->weights()), "ema");
    if (optimizer) {
      const auto& ents = optimizer->entries();
      COVAR_ASSERT(ents.size() == model.entries().size());
      auto t = arena_tensors(ents, optimizer->exp_avg(), "exp_avg.");
      auto t2 = arena_tensors(ents, optimizer->exp_avg_sq(), "exp_avg_sq.");
      t.insert(t.end(), t2.begin(), t2.end());
      for (size_t i = 0; i < ents.size(); ++i)
        t.push_back({"step." + ents[i].name, DType::I64, {}, &optimizer->tensor_steps()[i], sizeof(int64_t)});
      write_st(kOptim, t, "optimizer");
    }
    if (!state.tables.empty()) {
      std::vector<TensorData> t;
      for (const auto& tab : state.tables) {
        size_t n = 1;
        for (int64_t d : tab.shape) n *= size_t(d);
        COVAR_ASSERT(n == tab.data.size(), "table '{}' does not match its shape", tab.name);
        t.push_back({tab.name, DType::F32, tab.shape, tab.data.data(), tab.data.size() * sizeof(float)});
      }
      write_st(kTables, t, "tables");
    }
    json sj = state_to_json(state);
    if (optimizer) sj["skipped_steps"] = optimizer->skipped_steps();  // the optimizer counts them
    sj["format"] = kFormat;
    sj["files"] = files;
    const Written sw = write_text(*fs_, tmp / kState, sj.dump(2) + "\n");
    write_text(*fs_, tmp / kDone, json{{kState, file_entry(sw)}}.dump(2) + "\n");
    fs_->sync_dir(tmp);

    fs::path old;
    if (fs::exists(final_dir, ec)) {  // e.g. a broken step-N left behind, resumed from N-k
      old = dir_ / (".old-" + name + "." + pid);
      fs_->rename(final_dir, old);
    }
    try {
      fs_->rename(tmp, final_dir);
    } catch (...) {
      if (!old.empty()) std::rename(old.c_str(), final_dir.c_str());
      throw;
    }
    fs_->sync_dir(dir_);
    if (!old.empty()) fs::remove_all(old, ec);
  } catch (const Error& e) {
    fs::remove_all(tmp, ec);
    fail("checkpoint {}: save failed: {} (previous checkpoints are intact)", final_dir.string(), e.what());
  } catch (const std::filesystem::filesystem_error& e) {
    fs::remove_all(tmp, ec);
    fail("checkpoint {}: save failed: {} (previous checkpoints are intact)", final_dir.string(), e.what());
  }

  // `latest` symlink: a convenience for people; readers scan and verify instead.
  try {
    const fs::path link_tmp = dir_ / (".latest." + pid);
    fs::remove(link_tmp, ec);
    fs::create_directory_symlink(name, link_tmp);
    fs_->rename(link_tmp, dir_ / "latest");
    fs_->sync_dir(dir_);
  } catch (const std::exception& e) {
    spdlog::warn("checkpoint {}: could not update the 'latest' link: {}", final_dir.string(), e.what());
  }
  spdlog::info("checkpoint saved: {}", final_dir.string());
  apply_retention(state.step);
  return final_dir;
}

std::optional<fs::path> CheckpointManager::save_or_report(const ParamArena<float>& model, const Ema* ema,
                                                          const AdamW* optimizer, const TrainState& state) {
  try {
    return save(model, ema, optimizer, state);
  } catch (const Error& e) {
    if (config_.on_failure == "stop") throw;
    spdlog::error("{}; continuing (checkpoint.on_failure = \"continue\")", e.what());
    return std::nullopt;
  }
}

std::vector<CheckpointStatus> CheckpointManager::scan(bool verify) const {
  std::vector<CheckpointStatus> out;
  std::error_code ec;
  if (!fs::is_directory(dir_, ec)) return out;
  for (const auto& d : fs::directory_iterator(dir_, ec)) {
    const std::string n = d.path().filename().string();
    const auto step = parse_step_dir_name(n);
    if (!step || d.is_symlink(ec) || !d.is_directory(ec)) continue;
    if (verify) {
      out.push_back(verify_checkpoint(d.path()));
    } else {
      CheckpointStatus st;
      st.dir = d.path(), st.step = *step, st.complete = fs::exists(d.path() / kDone, ec);
      out.push_back(std::move(st));
    }
  }
  std::sort(out.begin(), out.end(), [](const auto& a, const auto& b) { return a.step < b.step; });
  return out;
}

std::optional<fs::path> CheckpointManager::find_latest_valid() const {
  auto all = scan(false);
  for (auto it = all.rbegin(); it != all.rend(); ++it) {
    const CheckpointStatus st = verify_checkpoint(it->dir);
    if (st.valid) return st.dir;
    spdlog::warn("checkpoint {} is not usable: {}; trying the previous one", st.dir.string(), st.problem);
  }
  return std::nullopt;
}

void CheckpointManager::apply_retention(std::optional<int64_t> protect) {
  if (config_.keep_last == 0) return;
  std::vector<CheckpointStatus> done;
  for (auto& s : scan(false))
    if (s.complete) done.push_back(std::move(s));
  if (done.empty()) return;
  std::set<int64_t> keep;
  for (size_t i = 0; i < done.size(); ++i)
    if (i + static_cast<size_t>(config_.keep_last) >= done.size()) keep.insert(done[i].step);
  if (config_.keep_every > 0)
    for (const auto& s : done)
      if (s.step % config_.keep_every == 0) keep.insert(s.step);
  // The newest complete one may be damaged: also protect the latest that verifies.
  if (protect)
    keep.insert(*protect);
  else if (const auto latest = find_latest_valid())
    keep.insert(parse_step_dir_name(latest->filename().string()).value());
  if (!config_.best_metric.empty()) {
    std::optional<int64_t> best;
    double best_v = 0;
    for (const auto& s : done) {
      std::string problem;
      const auto st = read_verified_state(s.dir, problem);
      if (!st || !(*st).contains("metrics") || !(*st)["metrics"].contains(config_.best_metric)) continue;
      const json& v = (*st)["metrics"][config_.best_metric];
      if (!v.is_number() || !std::isfinite(v.get<double>())) continue;
      const double x = v.get<double>();
      if (!best || (config_.best_mode == "min" ? x < best_v : x > best_v)) best = s.step, best_v = x;
    }
    if (best) keep.insert(*best);
  }
  for (const auto& s : done) {
    if (keep.contains(s.step)) continue;
    std::error_code ec;
    fs::remove_all(s.dir, ec);
    if (ec)
      spdlog::warn("retention: cannot delete {}: {}", s.dir.string(), ec.message());
    else
      spdlog::info("retention: deleted {}", s.dir.string());
  }
}

std::optional<fs::path> CheckpointManager::abandon_after(int64_t step) {
  std::vector<CheckpointStatus> later;
  for (auto& s : scan(false))
    if (s.step > step) later.push_back(std::move(s));
  if (later.empty()) return std::nullopt;
  const std::time_t now = std::time(nullptr);
  std::tm tm{};
  ::gmtime_r(&now, &tm);
  char stamp[32];
  std::strftime(stamp, sizeof stamp, "%Y%m%dT%H%M%SZ", &tm);
  fs::path aside = dir_ / (std::string("abandoned-") + stamp);
  for (int i = 2; fs::exists(aside); ++i) aside = dir_ / fmt::format("abandoned-{}-{}", stamp, i);
  std::error_code ec;
  fs::create_directory(aside, ec);
  if (ec) fail("{}: cannot create ({})", aside.string(), ec.message());
  for (const auto& s : later) {
    fs_->rename(s.dir, aside / s.dir.filename());
    spdlog::info("timeline: moved {} to {}", s.dir.string(), aside.string());
  }
  fs_->sync_dir(aside);
  // `latest` names the head again (when the head is one of ours; else the next save sets it).
  if (fs::exists(dir_ / step_dir_name(step))) {
    const fs::path link_tmp = dir_ / (".latest." + std::to_string(::getpid()));
    fs::remove(link_tmp, ec);
    fs::create_directory_symlink(step_dir_name(step), link_tmp, ec);
    if (!ec) fs_->rename(link_tmp, dir_ / "latest");
  }
  fs_->sync_dir(dir_);
  return aside;
}

TrainState read_checkpoint_state(const fs::path& step_dir) {
  const CheckpointStatus st = verify_checkpoint(step_dir);
  if (!st.valid) fail("{}: not a valid checkpoint: {}", step_dir.string(), st.problem);
  const auto b = read_file_bytes(step_dir / kState);
  return state_from_json(json::parse(b.begin(), b.end()), (step_dir / kState).string());
}

TrainState load_checkpoint(const fs::path& dir, const LoadTargets& targets) {
  std::string problem;
  const auto state = read_verified_state(dir, problem);
  if (!state) fail("{}: not a valid checkpoint: {}", dir.string(), problem);
  const json& files = (*state)["files"];
  // Each file is read once: checksum of the bytes in memory, then parsed.
  auto open = [&](const char* name) {
    std::error_code ec;
    if (!fs::exists(dir / name, ec)) fail("{}: not a valid checkpoint: {} is missing", dir.string(), name);
    auto bytes = read_file_bytes(dir / name);
    const std::string p = check_digest(dir / name, files[name], bytes.data(), bytes.size());
    if (!p.empty()) fail("{}: not a valid checkpoint: {}", dir.string(), p);
    return SafetensorsFile::parse(std::move(bytes), (dir / name).string());
  };
  TrainState s = state_from_json(*state, (dir / kState).string());
  if (targets.model) {
    const auto f = open(kModel);
    auto& m = *targets.model;
    std::set<std::string> names;
    for (const auto& e : m.entries()) names.insert(e.name);
    reject_unexpected(f, names);
    load_strict(f, m.entries(), m.params(), "");
  }
  if (targets.ema) {
    COVAR_ASSERT(targets.model, "loading EMA needs the model's tensor table");
    if (files.contains(kEma)) {
      const auto f = open(kEma);
      load_strict(f, targets.model->entries(), targets.ema->weights(), "");
    } else {
      spdlog::warn("{}: no ema.safetensors; EMA starts from the model weights", dir.string());
      const auto p = targets.model->params();
      std::copy(p.begin(), p.end(), targets.ema->weights().begin());
    }
  }
  if (targets.optimizer) {
    if (!files.contains(kOptim)) fail("{}: no optimizer.safetensors to resume the optimizer from", dir.string());
    const auto f = open(kOptim);
    AdamW& o = *targets.optimizer;
    std::set<std::string> names;
    for (const auto& e : o.entries())
      for (const char* p : {"exp_avg.", "exp_avg_sq.", "step."}) names.insert(p + e.name);
    reject_unexpected(f, names);
    load_strict(f, o.entries(), o.exp_avg(), "exp_avg.");
    load_strict(f, o.entries(), o.exp_avg_sq(), "exp_avg_sq.");
    for (size_t i = 0; i < o.entries().size(); ++i) {
      const std::string n = "step." + o.entries()[i].name;
      const auto* t = f.find(n);
      if (!t) fail("{}: tensor '{}' is missing", f.name(), n);
      if (t->numel != 1 || t->dtype != DType::I64) fail("{}: tensor '{}' must be an I64 scalar", f.name(), n);
      o.tensor_steps()[i] = f.to_int64(*t)[0];
    }
    o.set_skipped_steps(s.skipped_steps);
  }
  if (files.contains(kTables)) {
    const auto f = open(kTables);
    for (const auto& t : f.tensors()) {
      if (t.dtype != DType::F32) fail("{}: tensor '{}' must be F32", f.name(), t.name);
      s.tables.push_back({t.name, t.shape, f.to_float(t)});
    }
  }
  spdlog::info("resumed from {} (step {})", dir.string(), s.step);
  return s;
}

fs::path resolve_checkpoint(const fs::path& path_in) {
  std::error_code ec;
  if (!fs::exists(path_in, ec)) fail("{}: no such checkpoint, checkpoints or run directory", path_in.string());
  // `checkpoints/latest` (a symlink to step-N) is the step directory it names.
  const fs::path path = fs::is_symlink(path_in, ec) ? path_in.parent_path() / fs::read_symlink(path_in, ec) : path_in;
  if (parse_step_dir_name(path.filename().string()) || fs::exists(path / kDone, ec) || fs::exists(path / kState, ec)) {
    const CheckpointStatus st = verify_checkpoint(path);
    if (!st.valid) fail("{}: not a valid checkpoint: {}", path.string(), st.problem);
    return path;
  }
  const fs::path ckdir = fs::is_directory(path / "checkpoints", ec) ? path / "checkpoints" : path;
  if (const auto latest = CheckpointManager(ckdir).find_latest_valid()) return *latest;
  fail("{}: no valid checkpoint (looked for step-* directories with DONE in {})", path.string(), ckdir.string());
}

void ensure_fresh_start(const fs::path& run_dir) {
  const auto all = CheckpointManager(run_dir / "checkpoints").scan(false);
  if (all.empty()) return;
  fail(
      "run directory {} already has checkpoints (newest: {}); pass --resume to continue from the "
      "latest "
      "valid one (or --resume PATH), or choose a new --run-dir",
      run_dir.string(), all.back().dir.filename().string());
}

const TrainState::Table* TrainState::table(std::string_view name) const {
  for (const auto& t : tables)
    if (t.name == name) return &t;
  return nullptr;
}

}  // namespace covar
