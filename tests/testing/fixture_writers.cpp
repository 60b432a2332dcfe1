#include "testing/fixture_writers.h"

#include <zlib.h>

#include <algorithm>
#include <cstring>
#include <filesystem>

#include <fmt/format.h>

#include "core/bytes.h"
#include "core/error.h"

namespace covar::data {

namespace fs = std::filesystem;

namespace {

Bytes deflate_raw(const Bytes& in) {
  z_stream zs{};
  deflateInit2(&zs, 6, Z_DEFLATED, -MAX_WBITS, 8, Z_DEFAULT_STRATEGY);
  Bytes out(deflateBound(&zs, in.size()) + 16);
  zs.next_in = const_cast<uint8_t*>(in.data());
  zs.avail_in = static_cast<uInt>(in.size());
  zs.next_out = out.data();
  zs.avail_out = static_cast<uInt>(out.size());
  deflate(&zs, Z_FINISH);
  out.resize(zs.total_out);
  deflateEnd(&zs);
  return out;
}

class Pickler {
 public:
  Bytes out;
  void op(uint8_t c) { out.push_back(c); }
  void str(const std::string& s) {
    op('X');
    append_le<uint32_t>(out, static_cast<uint32_t>(s.size()));
    out.insert(out.end(), s.begin(), s.end());
    memoize();
  }
  void bytes(const std::string& s) {
    op('B');
    append_le<uint32_t>(out, static_cast<uint32_t>(s.size()));
    out.insert(out.end(), s.begin(), s.end());
    memoize();
  }
  void global(const std::string& mod, const std::string& name) {
    op('c');
    out.insert(out.end(), mod.begin(), mod.end());
    op('\n');
    out.insert(out.end(), name.begin(), name.end());
    op('\n');
    memoize();
  }
  void integer(int64_t v) {
    if (v >= 0 && v < 256) {
      op('K');
      op(static_cast<uint8_t>(v));
    } else if (v >= INT32_MIN && v <= INT32_MAX) {
      op('J');
      append_le<int32_t>(out, static_cast<int32_t>(v));
    } else {
      op(0x8a);
      op(8);
      append_le<int64_t>(out, v);
    }
  }
  void memoize() {
    // BINPUT / LONG_BINPUT, like CPython's pickler.
    if (next_memo_ < 256) {
      op('q');
      op(static_cast<uint8_t>(next_memo_));
    } else {
      op('r');
      append_le<uint32_t>(out, next_memo_);
    }
    ++next_memo_;
  }
  void dtype(const std::string& name, const std::string& order) {
    global("numpy", "dtype");
    str(name);
    op(0x89);  // False
    op(0x88);  // True
    op(0x87);
    memoize();
    op('R');
    memoize();
    op('(');
    integer(3);
    str(order);
    op('N');
    op('N');
    op('N');
    integer(-1);
    integer(-1);
    integer(name[0] == 'O' ? 63 : 0);
    op('t');
    memoize();
    op('b');
  }
  void value(const PyRef& o) {
    switch (o->kind) {
      case PyObj::Kind::kNone:
        op('N');
        break;
      case PyObj::Kind::kBool:
        op(o->b ? 0x88 : 0x89);
        break;
      case PyObj::Kind::kInt:
        integer(o->i);
        break;
      case PyObj::Kind::kFloat: {
        op('G');
        const uint64_t v = std::bit_cast<uint64_t>(o->f);
        for (int k = 7; k >= 0; --k) op(static_cast<uint8_t>(v >> (8 * k)));
        break;
      }
      case PyObj::Kind::kStr:
        str(o->s);
        break;
      case PyObj::Kind::kBytes:
        bytes(o->s);
        break;
      case PyObj::Kind::kList:
        op(']');
        memoize();
        if (!o->items.empty()) {
          op('(');
          for (const PyRef& i : o->items) value(i);
          op('e');
        }
        break;
      case PyObj::Kind::kTuple:
        if (o->items.empty()) {
          op(')');
          break;
        }
        op('(');
        for (const PyRef& i : o->items) value(i);
        op('t');
        memoize();
        break;
      case PyObj::Kind::kDict:
        op('}');
        memoize();
        if (!o->dict.empty()) {
          op('(');
          for (const auto& [k, v] : o->dict) {
            value(k);
            value(v);
          }
          op('u');
        }
        break;
      case PyObj::Kind::kNdArray:
        ndarray(o);
        break;
      default:
        COVAR_ASSERT(false, "cannot pickle a {}", o->kind_name());
    }
  }
  void ndarray(const PyRef& o) {
    const NpyArray& a = o->array;
    global("numpy.core.multiarray", "_reconstruct");
    global("numpy", "ndarray");
    integer(0);
    op(0x85);
    memoize();
    op('C');
    op(1);
    op('b');
    memoize();
    op(0x87);
    memoize();
    op('R');
    memoize();
    op('(');
    integer(1);
    if (a.shape.empty()) {
      op(')');
    } else {
      op('(');
      for (int64_t d : a.shape) integer(d);
      op('t');
      memoize();
    }
    if (a.is_object()) {
      dtype("O8", "|");
      op(0x89);
      op(']');
      memoize();
      op('(');
      for (const PyRef& i : o->items) value(i);
      op('e');
    } else {
      dtype(a.descr.substr(1), a.descr.substr(0, 1));
      op(0x89);
      bytes(std::string(a.data.begin(), a.data.end()));
    }
    op('t');
    memoize();
    op('b');
  }

 private:
  uint32_t next_memo_ = 0;
};

std::string frame_file(const fs::path& dir, int64_t id) {
  return (dir / fmt::format("episode_{:07d}.npz", id)).string();
}

}  // namespace

Bytes make_zip(const std::vector<std::pair<std::string, Bytes>>& members, bool deflate) {
  Bytes out, cd;
  for (const auto& [name, content] : members) {
    const uint32_t crc = crc32(0, content.data(), static_cast<uInt>(content.size()));
    const Bytes comp = deflate ? deflate_raw(content) : content;
    const uint32_t offset = static_cast<uint32_t>(out.size());
    const uint16_t method = deflate ? 8 : 0;
    // Local header with zip64 sizes (numpy opens members with force_zip64=True).
    append_le<uint32_t>(out, 0x04034b50);
    append_le<uint16_t>(out, 45);
    append_le<uint16_t>(out, 0);
    append_le<uint16_t>(out, method);
    append_le<uint16_t>(out, 0);     // time
    append_le<uint16_t>(out, 0x21);  // date 1980-01-01
    append_le<uint32_t>(out, crc);
    append_le<uint32_t>(out, 0xFFFFFFFF);
    append_le<uint32_t>(out, 0xFFFFFFFF);
    append_le<uint16_t>(out, static_cast<uint16_t>(name.size()));
    append_le<uint16_t>(out, 20);
    out.insert(out.end(), name.begin(), name.end());
    append_le<uint16_t>(out, 0x0001);
    append_le<uint16_t>(out, 16);
    append_le<uint64_t>(out, content.size());
    append_le<uint64_t>(out, comp.size());
    out.insert(out.end(), comp.begin(), comp.end());
    // Central directory entry (plain 32-bit sizes).
    append_le<uint32_t>(cd, 0x02014b50);
    append_le<uint16_t>(cd, 45);
    append_le<uint16_t>(cd, 45);
    append_le<uint16_t>(cd, 0);
    append_le<uint16_t>(cd, method);
    append_le<uint16_t>(cd, 0);
    append_le<uint16_t>(cd, 0x21);
    append_le<uint32_t>(cd, crc);
    append_le<uint32_t>(cd, static_cast<uint32_t>(comp.size()));
    append_le<uint32_t>(cd, static_cast<uint32_t>(content.size()));
    append_le<uint16_t>(cd, static_cast<uint16_t>(name.size()));
    append_le<uint16_t>(cd, 0);
    append_le<uint16_t>(cd, 0);
    append_le<uint16_t>(cd, 0);
    append_le<uint16_t>(cd, 0);
    append_le<uint32_t>(cd, 0x01800000);  // external attributes: -rw-------
    append_le<uint32_t>(cd, offset);
    cd.insert(cd.end(), name.begin(), name.end());
  }
  const uint32_t cd_off = static_cast<uint32_t>(out.size());
  out.insert(out.end(), cd.begin(), cd.end());
  append_le<uint32_t>(out, 0x06054b50);
  append_le<uint16_t>(out, 0);
  append_le<uint16_t>(out, 0);
  append_le<uint16_t>(out, static_cast<uint16_t>(members.size()));
  append_le<uint16_t>(out, static_cast<uint16_t>(members.size()));
  append_le<uint32_t>(out, static_cast<uint32_t>(cd.size()));
  append_le<uint32_t>(out, cd_off);
  append_le<uint16_t>(out, 0);
  return out;
}

void write_npz(const std::string& path, const std::vector<std::pair<std::string, NpyArray>>& arrays, bool deflate) {
  std::vector<std::pair<std::string, Bytes>> members;
  for (const auto& [name, a] : arrays) members.emplace_back(name + ".npy", make_npy(a));
  write_file(path, make_zip(members, deflate));
}

Bytes pickle(const PyRef& obj) {
  Pickler p;
  p.op(0x80);
  p.op(3);
  p.value(obj);
  p.op('.');
  return p.out;
}

void write_npy_object(const std::string& path, const PyRef& item) {
  NpyArray a;
  a.descr = "|O";
  const Bytes p = pickle(py_object_array0(item));
  a.data = p;
  write_file(path, make_npy(a));
}

void write_calvin_fixture(const std::string& dir_s, const std::vector<Episode>& episodes, int first_id, bool annotate,
                          bool deflate) {
  const fs::path dir(dir_s);
  fs::create_directories(dir);
  std::vector<int64_t> ids;
  std::vector<PyRef> ann, task, indx;
  int64_t id = first_id;
  auto f64 = [](const std::vector<double>& v) {
    NpyArray a;
    a.descr = "<f8";
    a.shape = {static_cast<int64_t>(v.size())};
    a.data.resize(v.size() * 8);
    std::memcpy(a.data.data(), v.data(), a.data.size());
    return a;
  };
  for (const Episode& ep : episodes) {
    const int64_t start = id;
    for (int t = 0; t < ep.frames; ++t, ++id) {
      NpyArray rgb;
      rgb.descr = "|u1";
      rgb.shape = {ep.height, ep.width, 3};
      rgb.data.assign(ep.frame(t), ep.frame(t) + static_cast<size_t>(ep.height) * ep.width * 3);
      std::vector<double> a(ep.action(t), ep.action(t) + ep.action_dim), rel(ep.action_dim, 0.0);
      if (t + 1 < ep.frames)
        for (int d = 0; d < ep.action_dim; ++d) rel[d] = ep.action(t + 1)[d] - ep.action(t)[d];
      std::vector<double> robot_obs(15, 0.0);
      for (int d = 0; d < std::min(ep.action_dim, 15); ++d) robot_obs[d] = a[d];
      write_npz(frame_file(dir, id),
                {{"actions", f64(a)},
                 {"rel_actions", f64(rel)},
                 {"robot_obs", f64(robot_obs)},
                 {"scene_obs", f64(std::vector<double>(24, 0.0))},
                 {"rgb_static", rgb}},
                deflate);
    }
    ids.push_back(start);
    ids.push_back(id - 1);
    ann.push_back(py_str(ep.instruction));
    task.push_back(py_str(ep.task));
    indx.push_back(py_tuple({py_int(start), py_int(id - 1)}));
  }
  NpyArray ids_arr;
  ids_arr.descr = "<i8";
  ids_arr.shape = {static_cast<int64_t>(episodes.size()), 2};
  ids_arr.data.resize(ids.size() * 8);
  std::memcpy(ids_arr.data.data(), ids.data(), ids_arr.data.size());
  write_file((dir / "ep_start_end_ids.npy").string(), make_npy(ids_arr));
  if (annotate) {
    fs::create_directories(dir / "lang_annotations");
    // A small sentence-embedding array like CALVIN's 'emb' (N, 1, 4) float32, so readers must
    // step over nested numeric ndarrays.
    NpyArray emb;
    emb.descr = "<f4";
    emb.shape = {static_cast<int64_t>(episodes.size()), 1, 4};
    std::vector<float> ev(episodes.size() * 4);
    for (size_t k = 0; k < ev.size(); ++k) ev[k] = 0.25f * static_cast<float>(k);
    emb.data.resize(ev.size() * 4);
    std::memcpy(emb.data.data(), ev.data(), emb.data.size());
    const PyRef root = py_dict(
        {{py_str("language"),
          py_dict({{py_str("ann"), py_list(ann)}, {py_str("task"), py_list(task)}, {py_str("emb"), py_ndarray(emb)}})},
         {py_str("info"), py_dict({{py_str("episodes"), py_list({})}, {py_str("indx"), py_list(indx)}})}});
    write_npy_object((dir / "lang_annotations" / "auto_lang_ann.npy").string(), root);
  }
}

}  // namespace covar::data
