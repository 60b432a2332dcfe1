#include "data/dataset.h"

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <map>

#include <xxhash.h>

#include "core/error.h"
#include "data/calvin.h"
#include "data/generate.h"
#include "data/libero.h"
#include "data/sim.h"

namespace covar::data {

namespace fs = std::filesystem;

nlohmann::json ActionStats::to_json() const {
  return {{"mean", mean}, {"std", std}, {"min", min}, {"max", max}, {"count", count}};
}

ActionStats ActionStats::from_json(const nlohmann::json& j, const std::string& file, int dims) {
  if (!j.is_object()) fail("{}: key 'action_stats': expected an object", file);
  ActionStats s;
  auto vec = [&](const char* key, std::vector<double>& out) {
    if (!j.contains(key)) fail("{}: key 'action_stats.{}': missing", file, key);
    const auto& a = j[key];
    if (!a.is_array()) fail("{}: key 'action_stats.{}': expected an array of numbers", file, key);
    if (dims > 0 && static_cast<int>(a.size()) != dims)
      fail("{}: key 'action_stats.{}': expected {} values (action dims), got {}", file, key, dims, a.size());
    for (const auto& v : a) {
      if (!v.is_number()) fail("{}: key 'action_stats.{}': expected numbers", file, key);
      out.push_back(v.get<double>());
    }
  };
  vec("mean", s.mean);
  vec("std", s.std);
  vec("min", s.min);
  vec("max", s.max);
  if (j.contains("count") && j["count"].is_number_integer()) s.count = j["count"].get<int64_t>();
  return s;
}

ActionStats ActionStatsAccumulator::stats() const {
  ActionStats s;
  s.mean = mean_;
  s.min = min_;
  s.max = max_;
  s.count = n_;
  for (double v : m2_) s.std.push_back(n_ > 1 ? std::sqrt(v / double(n_ - 1)) : 0.0);
  return s;
}

ActionStats compute_action_stats(const std::vector<Episode>& episodes) {
  if (episodes.empty()) return {};
  const size_t l = size_t(episodes[0].action_dim);
  ActionStatsAccumulator acc;
  for (const Episode& ep : episodes)
    for (int t = 0; t < ep.frames; ++t) acc.add(ep.action(t), l);
  return acc.stats();
}

int64_t Dataset::total_frames() const {
  int64_t n = 0;
  for (const Episode& e : episodes) n += e.frames;
  return n;
}

namespace {

nlohmann::json read_manifest(const fs::path& file) {
  std::ifstream f(file);
  if (!f) fail("{}: cannot open", file.string());
  nlohmann::json j = nlohmann::json::parse(f, nullptr, false);
  if (j.is_discarded()) fail("{}: key '/': not valid JSON", file.string());
  if (!j.is_object()) fail("{}: key '/': expected a JSON object", file.string());
  if (!j.contains("format_version")) fail("{}: key 'format_version': missing", file.string());
  if (!j["format_version"].is_number_integer()) fail("{}: key 'format_version': expected an integer", file.string());
  if (j["format_version"].get<int>() != kManifestVersion)
    fail("{}: key 'format_version': version {} is not supported (this build reads {})", file.string(),
         j["format_version"].get<int>(), kManifestVersion);
  if (!j.contains("tasks") || !j["tasks"].is_array()) fail("{}: key 'tasks': missing or not an array", file.string());
  return j;
}

void check_consistent(Dataset& ds) {
  if (ds.episodes.empty()) fail("{}: key '/': empty dataset (no episodes)", ds.path);
  ds.action_dim = ds.episodes[0].action_dim;
  for (const Episode& e : ds.episodes) {
    if (e.action_dim != ds.action_dim)
      fail("{}: key '{}/actions': {} action dims, other episodes have {}", e.file, e.id, e.action_dim, ds.action_dim);
    if (e.frames < 1) fail("{}: key '{}': no frames", e.file, e.id);
  }
  if (ds.sim_joints > 0 && ds.action_dim != 3 && ds.action_dim != ds.sim_joints + 1)
    fail("{}: key 'actions': {} action dims fit neither {} joints + gripper nor x, y + gripper", ds.episodes[0].file,
         ds.action_dim, ds.sim_joints);
}

}  // namespace

SimConfig Dataset::sim_config() const {
  SimConfig c;
  c.joints = sim_joints;
  c.action_space = action_dim == 3 ? "ee" : "joint";
  c.scenes = sim_scenes;
  return c;
}

Dataset open_dataset(const std::string& path, const DatasetOptions& opt) {
  Dataset ds;
  ds.path = path;
  const fs::path p(path);
  if (!fs::exists(p)) fail("{}: no such file or directory", path);

  if (fs::is_directory(p) && fs::exists(p / "manifest.json")) {
    const fs::path mf = p / "manifest.json";
    const std::string mfs = mf.string();
    ds.manifest = read_manifest(mf);
    ds.format = "libero";
    if (ds.manifest.contains("sim") && ds.manifest["sim"].is_object() && ds.manifest["sim"].contains("joints"))
      ds.sim_joints = ds.manifest["sim"]["joints"].get<int>();
    if (ds.manifest.contains("sim") && ds.manifest["sim"].is_object() && ds.manifest["sim"].contains("scenes")) {
      const auto& sc = ds.manifest["sim"]["scenes"];
      if (!sc.is_string() || (sc != "shared" && sc != "per_task"))
        fail("{}: key 'sim.scenes': expected \"shared\" or \"per_task\"", mfs);
      ds.sim_scenes = sc.get<std::string>();
    }
    const auto& tasks = ds.manifest["tasks"];
    if (tasks.empty()) fail("{}: key 'tasks': empty dataset (no tasks)", mfs);
    for (size_t i = 0; i < tasks.size(); ++i) {
      const auto& t = tasks[i];
      const std::string key = fmt::format("tasks[{}]", i);
      if (!t.is_object()) fail("{}: key '{}': expected an object", mfs, key);
      for (const char* k : {"name", "file"})
        if (!t.contains(k) || !t[k].is_string()) fail("{}: key '{}.{}': missing or not a string", mfs, key, k);
      const std::string name = t["name"];
      if (ds.sim_joints > 0) {
        try {
          find_task(name);
        } catch (const Error& e) {
          fail("{}: key '{}.name': {}", mfs, key, e.what());
        }
      }
      // Confined to the dataset: a relative path that never climbs out of it.
      const fs::path rel = fs::path(t["file"].get<std::string>()).lexically_normal();
      if (rel.empty() || rel.is_absolute() || rel.has_root_name() || *rel.begin() == ".." || rel == ".")
        fail("{}: key '{}.file': '{}' is not a file inside the dataset directory", mfs, key,
             t["file"].get<std::string>());
      const fs::path file = p / rel;
      if (!fs::exists(file)) fail("{}: key '{}.file': {} does not exist", mfs, key, file.string());
      LiberoTaskInfo info;
      std::vector<Episode> eps = read_libero_file(file.string(), opt.load_images, &info);
      if (t.contains("group") && t["group"].is_string())
        for (Episode& e : eps) e.task_group = t["group"];
      for (Episode& e : eps) ds.episodes.push_back(std::move(e));
    }
    check_consistent(ds);
    if (!ds.manifest.contains("action_stats")) fail("{}: key 'action_stats': missing", mfs);
    ds.stats = ActionStats::from_json(ds.manifest["action_stats"], mfs, ds.action_dim);
    return ds;
  }

  if (fs::is_directory(p) && fs::exists(p / "ep_start_end_ids.npy")) {
    ds.format = "calvin";
    ds.episodes = read_calvin_dir(path, opt.calvin_action_key, opt.load_images);
    check_consistent(ds);
    ds.stats = compute_action_stats(ds.episodes);
    return ds;
  }

  std::vector<fs::path> files;
  if (fs::is_directory(p)) {
    for (const auto& e : fs::directory_iterator(p))
      if (e.path().extension() == ".hdf5" || e.path().extension() == ".h5") files.push_back(e.path());
    std::sort(files.begin(), files.end());
    if (files.empty())
      fail("{}: key '/': empty dataset (no manifest.json, no *.hdf5 files, no ep_start_end_ids.npy)", path);
  } else {
    files.push_back(p);
  }
  ds.format = "libero";
  for (const fs::path& f : files) {
    LiberoTaskInfo info;
    std::vector<Episode> eps = read_libero_file(f.string(), opt.load_images, &info);
    if (info.joints > 0) ds.sim_joints = info.joints;
    for (Episode& e : eps) ds.episodes.push_back(std::move(e));
  }
  check_consistent(ds);
  ds.stats = compute_action_stats(ds.episodes);
  return ds;
}

std::string describe(const Dataset& ds) {
  std::string s;
  s += fmt::format("path:        {}\n", ds.path);
  s += fmt::format("format:      {}{}\n", ds.format,
                   ds.manifest.is_null()
                       ? ""
                       : fmt::format(" (manifest v{}, seed {})", ds.manifest.value("format_version", 0),
                                     ds.manifest.value("seed", uint64_t{0})));
  s += fmt::format("episodes:    {}\n", ds.episodes.size());
  s += fmt::format("frames:      {}\n", ds.total_frames());
  if (!ds.episodes.empty()) {
    int lo = ds.episodes[0].frames, hi = lo;
    for (const Episode& e : ds.episodes) {
      lo = std::min(lo, e.frames);
      hi = std::max(hi, e.frames);
    }
    s += fmt::format("episode len: {}..{}\n", lo, hi);
    s += fmt::format("resolution:  {}x{}\n", ds.episodes[0].height, ds.episodes[0].width);
  }
  s += fmt::format("action dims: {}{}\n", ds.action_dim,
                   ds.sim_joints <= 0 ? std::string()
                   : ds.sim_config().action_space == "ee"
                       ? fmt::format(" (end effector x, y + gripper, absolute; {} joints)", ds.sim_joints)
                       : fmt::format(" ({} joints + gripper, absolute)", ds.sim_joints));
  std::map<std::string, std::pair<int, int64_t>> tasks;
  std::map<std::string, std::string> groups;
  for (const Episode& e : ds.episodes) {
    auto& t = tasks[e.task];
    ++t.first;
    t.second += e.frames;
    groups[e.task] = e.task_group;
  }
  s += fmt::format("tasks:       {}\n", tasks.size());
  for (const auto& [name, c] : tasks)
    s += fmt::format("  {:<28} {:<8} {:>5} episodes {:>7} frames\n", name.empty() ? "(none)" : name, groups[name],
                     c.first, c.second);
  s += "action statistics:\n";
  s += fmt::format("  {:>4} {:>10} {:>10} {:>10} {:>10}\n", "dim", "mean", "std", "min", "max");
  for (size_t d = 0; d < ds.stats.mean.size(); ++d)
    s += fmt::format("  {:>4} {:>10.4f} {:>10.4f} {:>10.4f} {:>10.4f}\n", d, ds.stats.mean[d], ds.stats.std[d],
                     ds.stats.min[d], ds.stats.max[d]);
  return s;
}

uint64_t content_hash(const Dataset& ds) {
  XXH3_state_t* st = XXH3_createState();
  COVAR_ASSERT(st);
  XXH3_64bits_reset(st);
  auto bytes = [&](const void* p, size_t n) { XXH3_64bits_update(st, p, n); };
  auto str = [&](const std::string& s) {
    const uint64_t n = s.size();
    bytes(&n, sizeof n);
    bytes(s.data(), s.size());
  };
  str(ds.format);
  const int32_t dims[2] = {ds.action_dim, ds.sim_joints};
  bytes(dims, sizeof dims);
  const uint64_t count = ds.episodes.size();
  bytes(&count, sizeof count);
  for (const Episode& e : ds.episodes) {
    str(e.id);
    str(e.task);
    str(e.task_group);
    str(e.instruction);
    const int32_t sz[5] = {e.frames, e.height, e.width, e.action_dim, e.state_dim};
    bytes(sz, sizeof sz);
    bytes(e.rgb.data(), e.rgb.size());
    bytes(e.actions.data(), e.actions.size() * sizeof(float));
    bytes(e.states.data(), e.states.size() * sizeof(double));
  }
  const uint64_t h = XXH3_64bits_digest(st);
  XXH3_freeState(st);
  return h;
}

}  // namespace covar::data
