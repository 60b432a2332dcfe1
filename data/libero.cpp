#include "data/libero.h"

#include <hdf5.h>

#include <algorithm>
#include <cstring>
#include <filesystem>
#include <mutex>

#include "core/deadline.h"
#include "core/error.h"
#include "data/dataset.h"
#include "data/sim.h"

namespace covar::data {

void silence_hdf5_errors() {
  static std::once_flag once;
  std::call_once(once, [] { H5Eset_auto2(H5E_DEFAULT, nullptr, nullptr); });
}

namespace {

// An HDF5 handle closed by its own close function.
class H5 {
 public:
  H5() = default;
  H5(hid_t id, herr_t (*close)(hid_t)) : id_(id), close_(close) {}
  H5(H5&& o) noexcept : id_(o.id_), close_(o.close_) { o.id_ = -1; }
  H5& operator=(H5&& o) noexcept {
    reset();
    id_ = o.id_;
    close_ = o.close_;
    o.id_ = -1;
    return *this;
  }
  ~H5() { reset(); }
  void reset() {
    if (id_ >= 0 && close_) close_(id_);
    id_ = -1;
  }
  hid_t get() const { return id_; }
  bool ok() const { return id_ >= 0; }

 private:
  hid_t id_ = -1;
  herr_t (*close_)(hid_t) = nullptr;
};

[[noreturn]] void fail_key(const std::string& file, const std::string& key, const std::string& msg) {
  fail("{}: key '{}': {}", file, key, msg);
}

// ---- writing

void write_string_attr(hid_t obj, const char* name, const std::string& value) {
  H5 type(H5Tcopy(H5T_C_S1), H5Tclose);
  H5Tset_size(type.get(), H5T_VARIABLE);
  H5Tset_cset(type.get(), H5T_CSET_UTF8);
  H5 space(H5Screate(H5S_SCALAR), H5Sclose);
  H5 attr(H5Acreate2(obj, name, type.get(), space.get(), H5P_DEFAULT, H5P_DEFAULT), H5Aclose);
  const char* p = value.c_str();
  if (!attr.ok() || H5Awrite(attr.get(), type.get(), &p) < 0) fail("cannot write attribute {}", name);
}

void write_int_attr(hid_t obj, const char* name, int64_t value) {
  H5 space(H5Screate(H5S_SCALAR), H5Sclose);
  H5 attr(H5Acreate2(obj, name, H5T_STD_I64LE, space.get(), H5P_DEFAULT, H5P_DEFAULT), H5Aclose);
  if (!attr.ok() || H5Awrite(attr.get(), H5T_NATIVE_INT64, &value) < 0) fail("cannot write attribute {}", name);
}

void write_dataset(const std::string& file, hid_t parent, const char* name, hid_t file_type, hid_t mem_type,
                   const std::vector<hsize_t>& dims, const void* data, bool compress = false) {
  H5 space(H5Screate_simple(static_cast<int>(dims.size()), dims.data(), nullptr), H5Sclose);
  H5 dcpl(H5Pcreate(H5P_DATASET_CREATE), H5Pclose);
  if (compress && dims[0] > 0 && H5Zfilter_avail(H5Z_FILTER_DEFLATE) > 0) {
    std::vector<hsize_t> chunk = dims;
    chunk[0] = 1;  // one frame per chunk
    H5Pset_chunk(dcpl.get(), static_cast<int>(chunk.size()), chunk.data());
    H5Pset_deflate(dcpl.get(), 1);
  }
  H5 ds(H5Dcreate2(parent, name, file_type, space.get(), H5P_DEFAULT, dcpl.get(), H5P_DEFAULT), H5Dclose);
  if (!ds.ok() || H5Dwrite(ds.get(), mem_type, H5S_ALL, H5S_ALL, H5P_DEFAULT, data) < 0)
    fail("{}: cannot write dataset '{}'", file, name);
}

// ---- reading

std::string read_string_attr(const std::string& file, hid_t obj, const char* name, const std::string& key) {
  // HDF5 1.10.8 never returns from H5Aread of some corrupt variable-length strings (it loops in
  // its global-heap code): past the deadline the process ends with this line instead of hanging.
  const auto limit = hdf5_deadline();
  const Deadline deadline(fmt::format("{}: {}: HDF5 did not return from reading the attribute in {} s (a corrupt "
                                      "file?); gave up",
                                      file, key, limit.count() / 1000.0),
                          limit);
  if (H5Aexists(obj, name) <= 0) fail_key(file, key, "missing attribute");
  H5 attr(H5Aopen(obj, name, H5P_DEFAULT), H5Aclose);
  H5 type(H5Aget_type(attr.get()), H5Tclose);
  if (H5Tget_class(type.get()) != H5T_STRING) fail_key(file, key, "expected a string attribute");
  H5 space(H5Aget_space(attr.get()), H5Sclose);
  if (H5Sget_simple_extent_npoints(space.get()) != 1) fail_key(file, key, "expected a scalar string");
  if (H5Tis_variable_str(type.get()) > 0) {
    H5 mem(H5Tcopy(H5T_C_S1), H5Tclose);
    H5Tset_size(mem.get(), H5T_VARIABLE);
    H5Tset_cset(mem.get(), H5Tget_cset(type.get()));
    char* p = nullptr;
    if (H5Aread(attr.get(), mem.get(), &p) < 0) fail_key(file, key, "cannot read attribute");
    std::string s = p ? p : "";
    H5free_memory(p);
    return s;
  }
  const size_t n = H5Tget_size(type.get());
  if (n > (size_t{1} << 24))
    fail_key(file, key, fmt::format("a string attribute of {} bytes (at most 16 MiB are read)", n));
  std::string s(n, '\0');
  H5 mem(H5Tcopy(H5T_C_S1), H5Tclose);
  H5Tset_size(mem.get(), n);
  if (H5Aread(attr.get(), mem.get(), s.data()) < 0) fail_key(file, key, "cannot read attribute");
  s.resize(std::strlen(s.c_str()));
  return s;
}

struct DsInfo {
  H5 ds;
  std::vector<hsize_t> dims;
  H5T_class_t cls;
  size_t size;
  H5T_sign_t sign;
};

const char* class_name(H5T_class_t c) {
  switch (c) {
    case H5T_INTEGER:
      return "integer";
    case H5T_FLOAT:
      return "float";
    case H5T_STRING:
      return "string";
    case H5T_COMPOUND:
      return "compound";
    default:
      return "other";
  }
}

bool exists(hid_t parent, const std::string& path) {
  // H5Lexists on each component (intermediate links must exist first).
  size_t pos = 0;
  while (true) {
    pos = path.find('/', pos + 1);
    const std::string part = path.substr(0, pos);
    if (H5Lexists(parent, part.c_str(), H5P_DEFAULT) <= 0) return false;
    if (pos == std::string::npos) return true;
  }
}

DsInfo open_ds(const std::string& file, hid_t root, const std::string& key) {
  if (!exists(root, key)) fail_key(file, key, "missing");
  DsInfo d;
  d.ds = H5(H5Dopen2(root, key.c_str(), H5P_DEFAULT), H5Dclose);
  if (!d.ds.ok()) fail_key(file, key, "not a dataset");
  H5 type(H5Dget_type(d.ds.get()), H5Tclose);
  d.cls = H5Tget_class(type.get());
  d.size = H5Tget_size(type.get());
  d.sign = d.cls == H5T_INTEGER ? H5Tget_sign(type.get()) : H5T_SGN_NONE;
  H5 space(H5Dget_space(d.ds.get()), H5Sclose);
  const int rank = H5Sget_simple_extent_ndims(space.get());
  d.dims.resize(std::max(rank, 0));
  H5Sget_simple_extent_dims(space.get(), d.dims.data(), nullptr);
  return d;
}

std::string shape_str(const std::vector<hsize_t>& dims) {
  std::string s = "(";
  for (size_t i = 0; i < dims.size(); ++i) s += (i ? ", " : "") + std::to_string(dims[i]);
  return s + (dims.size() == 1 ? ",)" : ")");
}

// HDF5 lets a dataset claim any dims and store nothing for them (unwritten chunks read as the
// fill value), so a 7 KB file could make a reader allocate and zero-fill gigabytes. Deflate
// inflates at most 1032:1; a dataset whose logical bytes exceed this many times what the file
// stores for it (plus a page, for tiny ones) is refused before anything is allocated.
constexpr uint64_t kMaxStoredInflation = 1100;

// The element count of d's dims when elements of elem_bytes fit in kMaxDatasetBytes and the
// file stores enough for them; fails naming the key otherwise (a file's dims are untrusted:
// checked before anything is allocated).
size_t checked_elements(const std::string& file, const std::string& key, const DsInfo& d, size_t elem_bytes) {
  uint64_t bytes = elem_bytes;
  for (hsize_t n : d.dims)
    if (__builtin_mul_overflow(bytes, n, &bytes) || bytes > kMaxDatasetBytes)
      fail_key(file, key,
               fmt::format("shape {} exceeds the limit of {} bytes per dataset", shape_str(d.dims), kMaxDatasetBytes));
  const uint64_t elements = bytes / elem_bytes, stored = H5Dget_storage_size(d.ds.get());
  uint64_t logical = 0, allowed = 0;
  if (__builtin_mul_overflow(elements, uint64_t(d.size), &logical) ||
      (!__builtin_mul_overflow(stored, kMaxStoredInflation, &allowed) && logical > allowed + 4096))
    fail_key(file, key,
             fmt::format("shape {} claims {} bytes but the file stores {} for it (more than {}:1: unwritten "
                         "data or a decompression bomb)",
                         shape_str(d.dims), logical, stored, kMaxStoredInflation));
  return static_cast<size_t>(elements);
}

// Reads the whole dataset into buf, through a memory dataspace of exactly dims (the dims the
// buffer was sized from), so HDF5 never writes past it.
void read_exact(const std::string& file, const std::string& key, const DsInfo& d, hid_t mem_type, void* buf) {
  H5 mem(H5Screate_simple(static_cast<int>(d.dims.size()), d.dims.data(), nullptr), H5Sclose);
  if (!mem.ok() || H5Dread(d.ds.get(), mem_type, mem.get(), H5S_ALL, H5P_DEFAULT, buf) < 0)
    fail_key(file, key, "read failed (truncated or corrupt file)");
}

std::vector<double> read_float_matrix(const std::string& file, hid_t root, const std::string& key, int64_t rows,
                                      int64_t* cols_out) {
  DsInfo d = open_ds(file, root, key);
  if (d.cls != H5T_FLOAT)
    fail_key(file, key, fmt::format("expected a float dataset, got {}{}", class_name(d.cls), d.size * 8));
  if (d.dims.size() != 2) fail_key(file, key, fmt::format("expected shape (N, L), got {}", shape_str(d.dims)));
  if (rows >= 0 && static_cast<int64_t>(d.dims[0]) != rows)
    fail_key(file, key, fmt::format("frame/action count mismatch: {} rows, expected {}", d.dims[0], rows));
  if (d.dims[1] > static_cast<hsize_t>(kMaxActionDims))
    fail_key(file, key, fmt::format("{} columns (at most {} are read)", d.dims[1], kMaxActionDims));
  if (d.dims[0] > static_cast<hsize_t>(kMaxEpisodeFrames))
    fail_key(file, key, fmt::format("{} rows (at most {} are read)", d.dims[0], kMaxEpisodeFrames));
  std::vector<double> out(checked_elements(file, key, d, sizeof(double)));
  if (!out.empty()) read_exact(file, key, d, H5T_NATIVE_DOUBLE, out.data());
  *cols_out = static_cast<int64_t>(d.dims[1]);
  return out;
}

int demo_number(const std::string& name) {
  if (name.rfind("demo_", 0) != 0) return -1;
  try {
    size_t used = 0;
    const int n = std::stoi(name.substr(5), &used);
    return used == name.size() - 5 ? n : -1;
  } catch (...) {
    return -1;
  }
}

herr_t collect_name(hid_t, const char* name, const H5L_info_t*, void* out) {
  static_cast<std::vector<std::string>*>(out)->push_back(name);
  return 0;
}

}  // namespace

// ---------------------------------------------------------------------------------------------

struct LiberoWriter::Impl {
  std::string path;
  H5 file, data;
  int64_t demos = 0;
  int64_t frames = 0;
};

LiberoWriter::LiberoWriter(const std::string& path, const LiberoTaskInfo& info) : impl_(std::make_unique<Impl>()) {
  silence_hdf5_errors();
  impl_->path = path;
  impl_->file = H5(H5Fcreate(path.c_str(), H5F_ACC_TRUNC, H5P_DEFAULT, H5P_DEFAULT), H5Fclose);
  if (!impl_->file.ok()) fail("{}: cannot create HDF5 file", path);
  impl_->data = H5(H5Gcreate2(impl_->file.get(), "data", H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT), H5Gclose);
  const nlohmann::json problem = {{"problem_name", info.problem_name},
                                  {"domain_name", "covar_tabletop"},
                                  {"language_instruction", info.instruction}};
  write_string_attr(impl_->data.get(), "problem_info", problem.dump());
  const nlohmann::json env = {{"env_name", "covar_tabletop"},
                              {"type", 1},
                              {"env_kwargs", {{"joints", info.joints}, {"task_group", info.task_group}}}};
  write_string_attr(impl_->data.get(), "env_args", env.dump());
}

LiberoWriter::~LiberoWriter() = default;

void LiberoWriter::add_demo(const Episode& ep, int joints) {
  Impl& m = *impl_;
  const std::string name = fmt::format("demo_{}", m.demos);
  H5 g(H5Gcreate2(m.data.get(), name.c_str(), H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT), H5Gclose);
  H5 obs(H5Gcreate2(g.get(), "obs", H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT), H5Gclose);
  const hsize_t n = ep.frames, h = ep.height, w = ep.width, l = ep.action_dim;
  write_int_attr(g.get(), "num_samples", ep.frames);
  write_string_attr(g.get(), "language_instruction", ep.instruction);

  std::vector<double> actions(ep.actions.begin(), ep.actions.end());
  write_dataset(m.path, g.get(), "actions", H5T_IEEE_F64LE, H5T_NATIVE_DOUBLE, {n, l}, actions.data());
  // Upside down, like LIBERO's agentview images.
  std::vector<uint8_t> flipped(ep.rgb.size());
  const size_t row = w * 3;
  for (hsize_t t = 0; t < n; ++t)
    for (hsize_t r = 0; r < h; ++r) std::memcpy(&flipped[(t * h + r) * row], &ep.rgb[(t * h + (h - 1 - r)) * row], row);
  write_dataset(m.path, obs.get(), "agentview_rgb", H5T_STD_U8LE, H5T_NATIVE_UINT8, {n, h, w, 3}, flipped.data(), true);
  std::vector<double> q(n * joints), grip(n);
  for (hsize_t t = 0; t < n; ++t) {
    for (int j = 0; j < joints; ++j) q[t * joints + j] = ep.states[t * ep.state_dim + j];
    grip[t] = ep.states[t * ep.state_dim + joints];
  }
  write_dataset(m.path, obs.get(), "joint_states", H5T_IEEE_F64LE, H5T_NATIVE_DOUBLE, {n, static_cast<hsize_t>(joints)},
                q.data());
  write_dataset(m.path, obs.get(), "gripper_states", H5T_IEEE_F64LE, H5T_NATIVE_DOUBLE, {n, 1}, grip.data());
  write_dataset(m.path, g.get(), "states", H5T_IEEE_F64LE, H5T_NATIVE_DOUBLE, {n, static_cast<hsize_t>(ep.state_dim)},
                ep.states.data());
  std::vector<uint8_t> rewards(n, 0), dones(n, 0);
  if (n) rewards[n - 1] = dones[n - 1] = 1;
  write_dataset(m.path, g.get(), "rewards", H5T_STD_U8LE, H5T_NATIVE_UINT8, {n}, rewards.data());
  write_dataset(m.path, g.get(), "dones", H5T_STD_U8LE, H5T_NATIVE_UINT8, {n}, dones.data());
  ++m.demos;
  m.frames += ep.frames;
}

void LiberoWriter::close() {
  if (!impl_->file.ok()) return;
  write_int_attr(impl_->data.get(), "total", impl_->frames);
  impl_->data.reset();
  if (H5Fflush(impl_->file.get(), H5F_SCOPE_GLOBAL) < 0) fail("{}: flush failed", impl_->path);
  impl_->file.reset();
}

// ---------------------------------------------------------------------------------------------

namespace {

// Everything after opening: the file's path names it in messages and gives the task name.
std::vector<Episode> read_libero(const H5& file, const std::string& path, bool load_images, LiberoTaskInfo* info_out) {
  if (H5Lexists(file.get(), "data", H5P_DEFAULT) <= 0) fail_key(path, "data", "missing group");
  H5 data(H5Gopen2(file.get(), "data", H5P_DEFAULT), H5Gclose);
  if (!data.ok()) fail_key(path, "data", "not a group");

  LiberoTaskInfo info;
  const std::string pi = read_string_attr(path, data.get(), "problem_info", "data.attrs[problem_info]");
  nlohmann::json pj = nlohmann::json::parse(pi, nullptr, false);
  if (pj.is_discarded() || !pj.is_object()) fail_key(path, "data.attrs[problem_info]", "not a JSON object");
  if (!pj.contains("language_instruction") || !pj["language_instruction"].is_string())
    fail_key(path, "data.attrs[problem_info].language_instruction", "missing or not a string");
  info.instruction = pj["language_instruction"].get<std::string>();
  // The task is the file name without "_demo" (LIBERO: one file per task, named after it;
  // problem_info.problem_name is the scene type there, shared by many tasks).
  info.problem_name = std::filesystem::path(path).stem().string();
  if (info.problem_name.size() > 5 && info.problem_name.ends_with("_demo"))
    info.problem_name.resize(info.problem_name.size() - 5);
  if (H5Aexists(data.get(), "env_args") > 0) {
    nlohmann::json env =
        nlohmann::json::parse(read_string_attr(path, data.get(), "env_args", "data.attrs[env_args]"), nullptr, false);
    if (env.is_object() && env.contains("env_kwargs") && env["env_kwargs"].is_object()) {
      const auto& kw = env["env_kwargs"];
      if (kw.contains("joints") && kw["joints"].is_number_integer()) info.joints = kw["joints"].get<int>();
      if (kw.contains("task_group") && kw["task_group"].is_string()) info.task_group = kw["task_group"];
    }
  }
  if (info.task_group.empty()) info.task_group = group_of_task_name(info.problem_name);

  std::vector<std::string> names;
  H5Literate(data.get(), H5_INDEX_NAME, H5_ITER_NATIVE, nullptr, collect_name, &names);
  std::vector<std::pair<int, std::string>> demos;
  for (const std::string& n : names)
    if (demo_number(n) >= 0) demos.emplace_back(demo_number(n), n);
  std::sort(demos.begin(), demos.end());
  if (demos.empty()) fail_key(path, "data", "no demo_N groups (empty dataset)");

  std::vector<Episode> out;
  for (const auto& [num, name] : demos) {
    Episode ep;
    ep.file = path;
    ep.id = info.problem_name + "/" + name;
    ep.task = info.problem_name;
    ep.task_group = info.task_group;
    ep.instruction = info.instruction;
    H5 g(H5Gopen2(data.get(), name.c_str(), H5P_DEFAULT), H5Gclose);
    if (!g.ok()) fail_key(path, "data/" + name, "not a group");
    if (H5Aexists(g.get(), "language_instruction") > 0)
      ep.instruction =
          read_string_attr(path, g.get(), "language_instruction", "data/" + name + ".attrs[language_instruction]");

    const std::string akey = "data/" + name + "/actions";
    int64_t l = 0;
    const std::vector<double> actions = read_float_matrix(path, file.get(), akey, -1, &l);
    const int64_t n = static_cast<int64_t>(actions.size()) / std::max<int64_t>(l, 1);
    if (n == 0 || l == 0) fail_key(path, akey, "empty (no frames)");
    ep.frames = static_cast<int>(n);
    ep.action_dim = static_cast<int>(l);
    ep.actions.assign(actions.begin(), actions.end());

    const std::string ikey = "data/" + name + "/obs/agentview_rgb";
    DsInfo img = open_ds(path, file.get(), ikey);
    if (img.cls != H5T_INTEGER || img.size != 1 || img.sign != H5T_SGN_NONE)
      fail_key(path, ikey, fmt::format("expected uint8 images, got {}{}", class_name(img.cls), img.size * 8));
    if (img.dims.size() != 4 || img.dims[3] != 3)
      fail_key(path, ikey, fmt::format("expected shape (N, H, W, 3), got {}", shape_str(img.dims)));
    if (static_cast<int64_t>(img.dims[0]) != n)
      fail_key(path, ikey,
               fmt::format("frame/action count mismatch: {} frames, {} actions in '{}'", img.dims[0], n, akey));
    if (img.dims[1] < 1 || img.dims[2] < 1 || img.dims[1] > static_cast<hsize_t>(kMaxImageSide) ||
        img.dims[2] > static_cast<hsize_t>(kMaxImageSide))
      fail_key(path, ikey, fmt::format("image size {}x{} outside 1..{}", img.dims[1], img.dims[2], kMaxImageSide));
    const size_t img_bytes = checked_elements(path, ikey, img, 1);
    ep.height = static_cast<int>(img.dims[1]);
    ep.width = static_cast<int>(img.dims[2]);
    if (load_images) {
      std::vector<uint8_t> raw(img_bytes);
      read_exact(path, ikey, img, H5T_NATIVE_UINT8, raw.data());
      ep.rgb.resize(raw.size());
      const size_t row = static_cast<size_t>(ep.width) * 3;
      for (int64_t t = 0; t < n; ++t)
        for (int r = 0; r < ep.height; ++r)
          std::memcpy(&ep.rgb[(t * ep.height + r) * row], &raw[(t * ep.height + (ep.height - 1 - r)) * row], row);
    }
    const std::string skey = "data/" + name + "/states";
    if (info.joints > 0 && exists(file.get(), skey)) {
      int64_t d = 0;
      ep.states = read_float_matrix(path, file.get(), skey, n, &d);
      ep.state_dim = static_cast<int>(d);
    }
    out.push_back(std::move(ep));
  }
  if (info_out) *info_out = info;
  return out;
}

}  // namespace

std::vector<Episode> read_libero_file(const std::string& path, bool load_images, LiberoTaskInfo* info_out) {
  silence_hdf5_errors();
  if (!std::filesystem::exists(path)) fail("{}: no such file", path);
  if (H5Fis_hdf5(path.c_str()) <= 0) fail_key(path, "/", "not a readable HDF5 file (truncated or corrupt)");
  H5 file(H5Fopen(path.c_str(), H5F_ACC_RDONLY, H5P_DEFAULT), H5Fclose);
  if (!file.ok()) fail_key(path, "/", "cannot open HDF5 file (truncated or corrupt)");
  return read_libero(file, path, load_images, info_out);
}

std::vector<Episode> read_libero_image(std::span<const uint8_t> image, const std::string& name, bool load_images,
                                       LiberoTaskInfo* info_out) {
  silence_hdf5_errors();
  // The core driver without a backing store opens a copy of the image, never a file.
  H5 fapl(H5Pcreate(H5P_FILE_ACCESS), H5Pclose);
  if (!fapl.ok() || H5Pset_fapl_core(fapl.get(), 1 << 16, false) < 0 ||
      H5Pset_file_image(fapl.get(), const_cast<uint8_t*>(image.data()), image.size()) < 0)
    fail_key(name, "/", "cannot open HDF5 file image");
  H5 file(H5Fopen(name.c_str(), H5F_ACC_RDONLY, fapl.get()), H5Fclose);
  if (!file.ok()) fail_key(name, "/", "cannot open HDF5 file (truncated or corrupt)");
  return read_libero(file, name, load_images, info_out);
}

}  // namespace covar::data
