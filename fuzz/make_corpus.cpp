// Writes the seed corpora, fuzz/corpus/<target>/: small valid inputs made by covar's own writers
// (the layouts the readers expect), plus the crafted files of issue 16 that are small enough to
// keep. Run by hand after a format change: build-fuzz/fuzz/fuzz_make_corpus fuzz/corpus
#include <hdf5.h>

#include <cstring>
#include <filesystem>
#include <fstream>

#include "checkpoints/safetensors.h"
#include "core/error.h"
#include "data/libero.h"
#include "data/numpy_io.h"
#include "testing/fixture_writers.h"
#include "testing/libero_fixtures.h"

namespace {

using namespace covar;
using namespace covar::data;
namespace fs = std::filesystem;

fs::path g_root;

void put(const std::string& target, const std::string& name, const Bytes& b) {
  const fs::path dir = g_root / target;
  fs::create_directories(dir);
  std::ofstream(dir / name, std::ios::binary | std::ios::trunc)
      .write(reinterpret_cast<const char*>(b.data()), static_cast<std::streamsize>(b.size()));
}
void put(const std::string& target, const std::string& name, const std::string& s) {
  put(target, name, Bytes(s.begin(), s.end()));
}

void put_le(Bytes& b, uint64_t v, int n) {
  for (int k = 0; k < n; ++k) b.push_back(static_cast<uint8_t>(v >> (8 * k)));
}
void set_le(Bytes& b, size_t at, uint64_t v, int n) {
  for (int k = 0; k < n; ++k) b[at + k] = static_cast<uint8_t>(v >> (8 * k));
}

NpyArray array(const std::string& descr, std::vector<int64_t> shape, size_t nbytes) {
  NpyArray a;
  a.descr = descr;
  a.shape = std::move(shape);
  for (size_t i = 0; i < nbytes; ++i) a.data.push_back(static_cast<uint8_t>(i * 37 + 1));
  return a;
}

// ---- safetensors

Bytes safetensors(const std::vector<TensorData>& t, const std::map<std::string, std::string>& meta) {
  const std::string h = safetensors_header(t, meta);
  Bytes b;
  put_le(b, h.size(), 8);
  b.insert(b.end(), h.begin(), h.end());
  for (const auto& x : t)
    b.insert(b.end(), static_cast<const uint8_t*>(x.data), static_cast<const uint8_t*>(x.data) + x.nbytes);
  return b;
}
Bytes raw_safetensors(const std::string& header) {
  Bytes b;
  put_le(b, header.size(), 8);
  b.insert(b.end(), header.begin(), header.end());
  return b;
}

void safetensors_corpus() {
  const float f[6] = {1, -2, 0.5f, 3, 1e-3f, -0.f};
  const int64_t i[2] = {7, -9};
  const uint16_t h[3] = {0x3c00, 0x8001, 0x7c00};  // F16 1, tiny negative subnormal, inf
  const uint8_t u[4] = {0, 1, 254, 255};
  put("safetensors", "valid_mixed",
      safetensors({{"w", DType::F32, {2, 3}, f, 24},
                   {"step", DType::I64, {2}, i, 16},
                   {"h", DType::F16, {3}, h, 6},
                   {"b", DType::BF16, {1, 3}, h, 6},
                   {"u", DType::U8, {4}, u, 4},
                   {"m", DType::BOOL, {2, 2}, u, 4}},
                  {{"format", "pt"}, {"step", "10"}}));
  put("safetensors", "valid_scalar_and_empty",
      safetensors({{"s", DType::F64, {}, f, 8}, {"e", DType::F32, {0, 4}, f, 0}}, {}));
  // issue 16: shape (2^62, 4) with no data (numel wrapped to 0); a non-integer dimension.
  put("safetensors", "crafted_shape_overflow",
      raw_safetensors(R"({"a": {"dtype": "F32", "shape": [4611686018427387904, 4], "data_offsets": [0, 0]}})"));
  put("safetensors", "crafted_shape_string",
      raw_safetensors(R"({"a": {"dtype": "F32", "shape": ["x"], "data_offsets": [0, 0]}})"));

  // Precomputed text embeddings (data/embeddings.h): float tensors named by instruction.
  put("embeddings", "text_embeddings",
      safetensors({{"open the drawer", DType::F32, {2, 3}, f, 24},
                   {"push the block", DType::F16, {1, 3}, h, 6},
                   {"turn on the light", DType::BF16, {3, 1}, h, 6},
                   {"episode/demo_0", DType::F64, {0, 2}, f, 0}},
                  {{"model", "t5-small"}}));
  put("embeddings", "crafted_shape_overflow",
      raw_safetensors(R"({"a": {"dtype": "F32", "shape": [4611686018427387904, 4], "data_offsets": [0, 0]}})"));
}

// ---- config (file text, then NUL-separated overrides)

void config_corpus(const fs::path& src) {
  const std::string nul(1, '\0');
  put("config", "sections",
      "name = \"fuzz\"\nseed = 3\n\n[model]\nwidth = 32\ncoupling = \"bridge\"\n\n[train]\n"
      "steps = 4\nshards = 2\nbatch = [1, 2]\nlr = 1e-3\n\n[[stages]]\nname = \"cotrain\"\n"
      "steps = 2\n[stages.optim]\nlr = 3e-4\n\n[[stages]]\nname = \"refine\"\nsteps = 1\n" +
          nul + "train.steps=8" + nul + "stages.cotrain.optim.lr=1e-2" + nul + "stages.*.steps=3" + nul +
          "model.coupling=self");
  put("config", "inline_and_dates",
      "a = { b = 1, c = [1.5, -inf, nan] }\nd = 1979-05-27T07:32:00Z\ne = '''\nraw\n'''\n"
      "f.g.h = true\n" +
          nul + "f.g.h=false" + nul + "a.b=\"x\"");
  put("config", "base_cycle", "base = \"run.toml\"\nx = 1\n");
  put("config", "bad_override", "x = 1\n" + nul + "=1" + nul + "x.y=2" + nul + "stages.9.lr=1");
  // Shipped configs, their `base` lines dropped (the base is not beside the fuzzed file).
  for (const auto& [rel, name] :
       {std::pair{"configs/model/tiny.toml", "shipped_model_tiny"}, std::pair{"configs/tiny.toml", "shipped_tiny"}}) {
    std::ifstream in(src / rel);
    std::string text, line;
    while (std::getline(in, line))
      if (line.rfind("base", 0) != 0) text += line + "\n";
    if (!text.empty()) put("config", name, text + nul + "train.steps=2");
  }
}

// ---- npy, npz, pickle

PyRef lang_annotations() {
  NpyArray emb = array("<f4", {2, 1, 4}, 32);
  return py_dict(
      {{py_str("language"), py_dict({{py_str("ann"), py_list({py_str("open the drawer"), py_str("push the block")})},
                                     {py_str("task"), py_list({py_str("open_drawer"), py_str("push_red_block_left")})},
                                     {py_str("emb"), py_ndarray(emb)}})},
       {py_str("info"),
        py_dict({{py_str("episodes"), py_list({})},
                 {py_str("indx"), py_list({py_tuple({py_int(0), py_int(2)}), py_tuple({py_int(3), py_int(5)})})}})}});
}

Bytes nested_lists(int n) {  // MARK x n, LIST x n: a list n deep
  Bytes b = {0x80, 0x03};
  b.insert(b.end(), n, '(');
  b.insert(b.end(), n, 'l');
  b.push_back('.');
  return b;
}

void numpy_corpus() {
  put("npy", "f4_2x3", make_npy(array("<f4", {2, 3}, 24)));
  put("npy", "f8_scalar", make_npy(array("<f8", {}, 8)));
  put("npy", "i8_ids", make_npy(array("<i8", {2, 2}, 32)));
  put("npy", "u1_image", make_npy(array("|u1", {2, 2, 2, 3}, 24)));
  put("npy", "bool", make_npy(array("|b1", {3}, 3)));
  put("npy", "f2_empty", make_npy(array("<f2", {0, 5}, 0)));
  NpyArray obj;
  obj.descr = "|O";
  obj.data = pickle(py_object_array0(lang_annotations()));
  put("npy", "object_lang_ann", make_npy(obj));
  // issue 16: ep_start_end_ids of shape (2^62, 2) and (2^61, 2) with 32 bytes of data.
  put("npy", "crafted_ids_2e62", make_npy(array("<i8", {int64_t{1} << 62, 2}, 32)));
  put("npy", "crafted_ids_2e61", make_npy(array("<i8", {int64_t{1} << 61, 2}, 32)));

  const Bytes f4 = make_npy(array("<f4", {3, 7}, 84)), u1 = make_npy(array("|u1", {1, 4, 4, 3}, 48));
  put("npz", "stored", make_zip({{"actions.npy", f4}, {"rgb_static.npy", u1}}, false));
  put("npz", "deflated", make_zip({{"actions.npy", f4}, {"rgb_static.npy", u1}}, true));
  // issue 16: rgb_static of shape (2^32, 2^32, 3).
  put("npz", "crafted_rgb_overflow",
      make_zip({{"rgb_static.npy", make_npy(array("|u1", {int64_t{1} << 32, int64_t{1} << 32, 3}, 48))}}, true));
  // A member declaring 4 GiB - 2 uncompressed (the central directory's size field patched).
  Bytes bomb = make_zip({{"m.npy", Bytes(1000, 0)}}, true);
  for (size_t p = 0; p + 4 <= bomb.size(); ++p)
    if (bomb[p] == 0x50 && bomb[p + 1] == 0x4b && bomb[p + 2] == 0x01 && bomb[p + 3] == 0x02)
      set_le(bomb, p + 24, 0xFFFFFFFE, 4);
  put("npz", "crafted_declares_4gib", bomb);

  put("pickle", "lang_ann", pickle(lang_annotations()));
  put("pickle", "object_array", pickle(py_object_array0(lang_annotations())));
  put("pickle", "scalars",
      pickle(py_list({py_none(), py_int(-5), py_int(int64_t{1} << 40), py_float(2.5), py_str("é"),
                      py_tuple({py_int(1)}), py_dict({})})));
  // issue 16: nesting past the bound (1100 deep here; the crash needed two million), appends
  // building depth, cycles through the memo, ndarray data shorter than its shape.
  put("pickle", "crafted_nested_1100", nested_lists(1100));
  Bytes appends = {0x80, 0x03};
  appends.insert(appends.end(), 1100, ']');
  appends.insert(appends.end(), 1099, 'a');
  appends.push_back('.');
  put("pickle", "crafted_appends_1100", appends);
  put("pickle", "crafted_self_cycle", Bytes{0x80, 0x03, ']', 'q', 0, 'h', 0, 'a', '.'});
  put("pickle", "crafted_two_cycle", Bytes{0x80, 0x03, ']', 'q', 0, ']', 'q', 1, 'h', 0, 'a', '0', 'h', 1, 'a', '.'});
  NpyArray shortarr = array("<f8", {1000}, 8);
  put("pickle", "crafted_short_ndarray", pickle(py_ndarray(shortarr)));
}

// ---- LIBERO

Bytes slurp(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  return Bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

void libero_corpus() {
  silence_hdf5_errors();
  const fs::path tmp = fs::temp_directory_path() / ("covar_make_corpus_" + std::to_string(::getpid()));
  fs::create_directories(tmp);
  Episode ep;
  ep.frames = 2;
  ep.height = 4;
  ep.width = 3;
  ep.action_dim = 4;
  ep.state_dim = 4;
  ep.instruction = "open the drawer slowly";
  for (int i = 0; i < 2 * 4 * 3 * 3; ++i) ep.rgb.push_back(static_cast<uint8_t>(i * 5));
  for (int i = 0; i < 8; ++i) ep.actions.push_back(0.25f * i), ep.states.push_back(-0.5 * i);
  {
    LiberoWriter w((tmp / "a.hdf5").string(), {"open_drawer", "open the drawer", "drawer", 3});
    w.add_demo(ep, 3);
    w.add_demo(ep, 3);
    w.close();
  }
  put("libero", "two_demos", slurp(tmp / "a.hdf5"));
  // issue 16: an image dimension of 2^32 + 16 (read as 16) and a width of 2^31 (read as int).
  write_libero_with_image_dims((tmp / "tall.hdf5").string(), {5, (hsize_t{1} << 32) + 16, 16, 3});
  put("libero", "crafted_tall_2e32", slurp(tmp / "tall.hdf5"));
  write_libero_with_image_dims((tmp / "wide.hdf5").string(), {5, 16, hsize_t{1} << 31, 3});
  put("libero", "crafted_wide_2e31", slurp(tmp / "wide.hdf5"));
  fs::remove_all(tmp);

  // libero_layout takes choices, not a file: a few deterministic byte strings to start from.
  uint64_t x = 16;
  for (int k = 0; k < 4; ++k) {
    Bytes b(64 << k);
    for (auto& c : b) c = static_cast<uint8_t>((x = x * 6364136223846793005u + 1442695040888963407u) >> 56);
    put("libero_layout", "choices_" + std::to_string(b.size()), b);
  }
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: fuzz_make_corpus OUT_DIR (e.g. fuzz/corpus)\n");
    return 2;
  }
  g_root = argv[1];
  const fs::path src = COVAR_SOURCE_DIR;
  try {
    safetensors_corpus();
    config_corpus(src);
    numpy_corpus();
    libero_corpus();
  } catch (const covar::Error& e) {
    std::fprintf(stderr, "fuzz_make_corpus: %s\n", e.what());
    return 1;
  }
  return 0;
}
