#include "data/calvin.h"

#include "data/dataset.h"

#include <cstring>
#include <filesystem>

#include "core/error.h"
#include "data/numpy_io.h"
#include "data/sim.h"

namespace covar::data {

namespace fs = std::filesystem;

namespace {

std::string frame_file(const fs::path& dir, int64_t id) {
  return (dir / fmt::format("episode_{:07d}.npz", id)).string();
}

const NpyArray& member(const std::map<std::string, NpyArray>& m, const std::string& file, const std::string& key) {
  auto it = m.find(key);
  if (it == m.end()) fail("{}: key '{}': missing", file, key);
  return it->second;
}

std::string shape_str(const std::vector<int64_t>& s) {
  std::string out = "(";
  for (size_t i = 0; i < s.size(); ++i) out += (i ? ", " : "") + std::to_string(s[i]);
  return out + (s.size() == 1 ? ",)" : ")");
}

std::vector<std::string> str_list(const PyRef& o, const std::string& file, const std::string& key) {
  if (!o) fail("{}: key '{}': missing", file, key);
  if (o->kind != PyObj::Kind::kList && o->kind != PyObj::Kind::kTuple)
    fail("{}: key '{}': expected a list, got {}", file, key, o->kind_name());
  std::vector<std::string> out;
  for (const PyRef& i : o->items) {
    if (i->kind != PyObj::Kind::kStr) fail("{}: key '{}': expected strings, got {}", file, key, i->kind_name());
    out.push_back(i->s);
  }
  return out;
}

}  // namespace

std::vector<Episode> read_calvin_dir(const std::string& dir_s, const std::string& action_key, bool load_images) {
  const fs::path dir(dir_s);
  const std::string ids_file = (dir / "ep_start_end_ids.npy").string();
  const NpyArray ids_arr = parse_npy(read_file(ids_file), ids_file + ": key 'ep_start_end_ids'");
  if (ids_arr.shape.size() != 2 || ids_arr.shape[1] != 2)
    fail("{}: key 'ep_start_end_ids': expected shape (K, 2), got {}", ids_file, shape_str(ids_arr.shape));
  if (ids_arr.descr.size() < 2 || (ids_arr.descr[1] != 'i' && ids_arr.descr[1] != 'u'))
    fail("{}: key 'ep_start_end_ids': expected an integer dtype, got '{}'", ids_file, ids_arr.descr);
  const std::vector<double> ids = npy_to_double(ids_arr, ids_file);
  if (ids.empty()) fail("{}: key 'ep_start_end_ids': empty dataset (no episodes)", ids_file);

  struct Window {
    int64_t start, end;
    std::string instruction, task;
  };
  std::vector<Window> windows;
  const fs::path ann_path = dir / "lang_annotations" / "auto_lang_ann.npy";
  std::string src = ids_file + ": key 'ep_start_end_ids'";  // where the windows come from
  if (fs::exists(ann_path)) {
    const std::string af = ann_path.string();
    src = af + ": key 'info.indx'";
    const PyRef root = read_npy_object(af);
    if (root->kind != PyObj::Kind::kDict) fail("{}: key '/': expected a pickled dict, got {}", af, root->kind_name());
    const PyRef lang = root->get("language");
    const PyRef info = root->get("info");
    if (!lang || lang->kind != PyObj::Kind::kDict) fail("{}: key 'language': missing or not a dict", af);
    if (!info || info->kind != PyObj::Kind::kDict) fail("{}: key 'info': missing or not a dict", af);
    const std::vector<std::string> ann = str_list(lang->get("ann"), af, "language.ann");
    const std::vector<std::string> task = str_list(lang->get("task"), af, "language.task");
    const PyRef indx = info->get("indx");
    if (!indx || (indx->kind != PyObj::Kind::kList && indx->kind != PyObj::Kind::kTuple))
      fail("{}: key 'info.indx': missing or not a list", af);
    if (ann.size() != indx->items.size() || task.size() != indx->items.size())
      fail("{}: key 'info.indx': {} windows but {} 'language.ann' and {} 'language.task' entries", af,
           indx->items.size(), ann.size(), task.size());
    for (size_t k = 0; k < ann.size(); ++k) {
      const PyRef w = indx->items[k];
      if ((w->kind != PyObj::Kind::kTuple && w->kind != PyObj::Kind::kList) || w->items.size() != 2 ||
          w->items[0]->kind != PyObj::Kind::kInt || w->items[1]->kind != PyObj::Kind::kInt)
        fail("{}: key 'info.indx[{}]': expected a (start, end) pair of ints", af, k);
      windows.push_back({w->items[0]->i, w->items[1]->i, ann[k], task[k]});
    }
    if (windows.empty()) fail("{}: key 'info.indx': empty dataset (no annotations)", af);
  } else {
    for (size_t k = 0; k + 1 < ids.size(); k += 2) {
      // Doubles from any integer dtype: range-checked before the cast back to int64.
      for (size_t j : {k, k + 1})
        if (!(ids[j] >= 0 && ids[j] <= 1e15))
          fail("{}: key 'ep_start_end_ids': window {} has frame id {} outside 0..1e15", ids_file, k / 2, ids[j]);
      windows.push_back({static_cast<int64_t>(ids[k]), static_cast<int64_t>(ids[k + 1]), "", ""});
    }
  }

  std::vector<Episode> out;
  for (size_t w = 0; w < windows.size(); ++w) {
    const Window& win = windows[w];
    if (win.start < 0) fail("{}: window {} starts at negative frame {}", src, w, win.start);
    if (win.end < win.start) fail("{}: window {} has end {} before start {}", src, w, win.end, win.start);
    if (win.end - win.start >= kMaxEpisodeFrames)
      fail("{}: window {} spans {} frames (at most {} are read)", src, w, win.end - win.start, kMaxEpisodeFrames);
    Episode ep;
    ep.id = fmt::format("calvin/{:07d}-{:07d}", win.start, win.end);
    ep.file = dir_s;
    ep.task = win.task;
    ep.task_group = win.task.empty() ? "other" : group_of_task_name(win.task);
    ep.instruction = win.instruction;
    ep.frames = static_cast<int>(win.end - win.start + 1);
    for (int64_t id = win.start; id <= win.end; ++id) {
      const std::string f = frame_file(dir, id);
      const std::map<std::string, NpyArray> m = read_npz(f);
      const NpyArray& rgb = member(m, f, "rgb_static");
      const NpyArray& act = member(m, f, action_key);
      member(m, f, "robot_obs");
      if (rgb.descr != "|u1") fail("{}: key 'rgb_static': expected uint8, got dtype '{}'", f, rgb.descr);
      if (rgb.shape.size() != 3 || rgb.shape[2] != 3)
        fail("{}: key 'rgb_static': expected shape (H, W, 3), got {}", f, shape_str(rgb.shape));
      if (rgb.shape[0] < 1 || rgb.shape[1] < 1 || rgb.shape[0] > kMaxImageSide || rgb.shape[1] > kMaxImageSide)
        fail("{}: key 'rgb_static': image size {}x{} outside 1..{}", f, rgb.shape[0], rgb.shape[1], kMaxImageSide);
      if (act.shape.size() != 1 || act.shape[0] < 1 || act.shape[0] > kMaxActionDims)
        fail("{}: key '{}': expected shape (L,) with 1 <= L <= {}, got {}", f, action_key, kMaxActionDims,
             shape_str(act.shape));
      if (act.descr.size() < 2 || act.descr[1] != 'f')
        fail("{}: key '{}': expected a float dtype, got '{}'", f, action_key, act.descr);
      if (id == win.start) {
        ep.height = static_cast<int>(rgb.shape[0]);
        ep.width = static_cast<int>(rgb.shape[1]);
        ep.action_dim = static_cast<int>(act.shape[0]);
      } else if (rgb.shape[0] != ep.height || rgb.shape[1] != ep.width) {
        fail("{}: key 'rgb_static': shape {} differs from the episode's first frame ({}, {}, 3)", f,
             shape_str(rgb.shape), ep.height, ep.width);
      } else if (act.shape[0] != ep.action_dim) {
        fail("{}: key '{}': {} dims, the episode's first frame has {}", f, action_key, act.shape[0], ep.action_dim);
      }
      if (load_images) ep.rgb.insert(ep.rgb.end(), rgb.data.begin(), rgb.data.end());
      for (double v : npy_to_double(act, f + ": key '" + action_key + "'")) ep.actions.push_back(static_cast<float>(v));
    }
    out.push_back(std::move(ep));
  }
  return out;
}

}  // namespace covar::data
