// Crafted files (issue 16): sizes, shapes and nesting taken from an untrusted file are checked
// before anything is allocated or read. Each case used to crash covar (SIGSEGV, abort or a stack
// overflow); now it is a covar::Error with one line naming the file and the key.
#include <gtest/gtest.h>
#include <hdf5.h>

#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>

#include "core/error.h"
#include "data/calvin.h"
#include "data/dataset.h"
#include "data/embeddings.h"
#include "data/libero.h"
#include "data/numpy_io.h"
#include "fixtures.h"
#include "testing/error_of.h"
#include "testing/fixture_writers.h"
#include "testing/process.h"

namespace covar::data {
namespace {

namespace fs = std::filesystem;
using testing_util::TempDir;

using covar::testing::error_of;

#define EXPECT_ONE_LINE_WITH(msg, ...)                                                                     \
  do {                                                                                                     \
    const std::string m_ = (msg);                                                                          \
    EXPECT_EQ(m_.find('\n'), std::string::npos) << m_;                                                     \
    for (const char* s_ : {__VA_ARGS__}) EXPECT_NE(m_.find(s_), std::string::npos) << s_ << " in: " << m_; \
  } while (0)

TEST(HostileInput, LiberoImageDimensionPast32BitsIsRefused) {
  TempDir dir("hostile_libero_tall");
  const std::string f = dir / "tall.hdf5";
  const hsize_t tall = (hsize_t{1} << 32) + 16;  // was read as 16: inspect said 16x16, preview crashed
  ASSERT_TRUE(write_libero_with_image_dims(f, {5, tall, 16, 3}));
  for (const bool images : {false, true}) {  // `data inspect` and `data preview`
    EXPECT_ONE_LINE_WITH(error_of([&] { read_libero_file(f, images); }), "tall.hdf5",
                         "key 'data/demo_0/obs/agentview_rgb'", "image size 4294967312x16 outside 1..16384");
  }
}

TEST(HostileInput, LiberoImageWidthOf2To31IsRefused) {
  TempDir dir("hostile_libero_wide");
  const std::string f = dir / "wide.hdf5";
  ASSERT_TRUE(write_libero_with_image_dims(f, {5, 16, hsize_t{1} << 31, 3}));  // was int -2147483648
  for (const bool images : {false, true}) {
    DatasetOptions opt;
    opt.load_images = images;
    EXPECT_ONE_LINE_WITH(error_of([&] { open_dataset(f, opt); }), "wide.hdf5", "key 'data/demo_0/obs/agentview_rgb'",
                         "image size 16x2147483648");
  }
}

TEST(HostileInput, LiberoDatasetPastTheByteLimitIsRefusedBeforeReading) {
  TempDir dir("hostile_libero_big");
  const std::string f = dir / "big.hdf5";
  // Every side within its limit, but 100 frames of 16384 x 16384 x 3 (75 GiB) are not: the claim
  // is refused, not allocated.
  ASSERT_TRUE(write_libero_with_image_dims(f, {100, 16384, 16384, 3}));
  EXPECT_ONE_LINE_WITH(error_of([&] { read_libero_file(f, true); }), "big.hdf5", "key 'data/demo_0/obs/agentview_rgb'",
                       "exceeds the limit of 4294967296 bytes");
}

// HDF5 1.10.8 never returns from H5Aread of this file's problem_info (a corrupt variable-length
// string: it loops in its global-heap code; fuzz/known/libero/). Past the deadline (1 s here,
// COVAR_HDF5_DEADLINE_S; 60 s by default) `covar data inspect` ends with one line naming the file
// and the key, status 1, instead of hanging.
TEST(HostileInput, LiberoAttributeThatHdf5NeverFinishesReadingEndsInOneLine) {
#ifndef COVAR_BINARY
  GTEST_SKIP() << "covar binary not built";
#else
  TempDir dir("hostile_libero_hang");
  const fs::path file = dir / "demo.hdf5";
  fs::copy_file(fs::path(COVAR_SOURCE_DIR) / "fuzz/known/libero/hdf5_vlen_attribute_hang", file);
  const fs::path out = dir / "out.txt";
  const pid_t pid =
      covar::testing::spawn_process(COVAR_BINARY, {"data", "inspect", file.string()}, out, {"COVAR_HDF5_DEADLINE_S=1"});
  EXPECT_EQ(covar::testing::wait_process(pid, 60, "covar data inspect"), 1);
  std::string said = covar::testing::read_file(out);
  while (!said.empty() && said.back() == '\n') said.pop_back();
  EXPECT_ONE_LINE_WITH(said, "demo.hdf5", "data.attrs[problem_info]", "HDF5 did not return", "in 1 s");
#endif
}

TEST(HostileInput, LiberoDatasetThatStoresNothingForItsShapeIsRefusedBeforeAllocating) {
  TempDir dir("hostile_libero_unwritten");
  const std::string f = dir / "unwritten.hdf5";
  // 200 frames of 512 x 512 x 3 (157 MB) under the byte limit, but no chunk of it written: HDF5
  // would read it as zeros, and the reader allocated and zero-filled it (the libero_layout
  // fuzzer's slow inputs: a 7 KB file costing seconds and gigabytes). Now one line, for
  // `data inspect` and `data preview` alike.
  ASSERT_TRUE(write_libero_with_image_dims(f, {200, 512, 512, 3}));
  EXPECT_LT(fs::file_size(f), 64u * 1024);
  for (const bool images : {false, true})
    EXPECT_ONE_LINE_WITH(error_of([&] { read_libero_file(f, images); }), "unwritten.hdf5",
                         "key 'data/demo_0/obs/agentview_rgb'", "claims 157286400 bytes but the file stores 0",
                         "more than 1100:1");
}

// A CALVIN split like the simulator's, one 3-frame episode of 4×4 images at ids 10..12.
std::string calvin_dir(const TempDir& d) {
  const Episode ep = testing_util::tiny_calvin_episode();
  write_calvin_fixture(d / "c", {ep}, 10, true, true);
  EXPECT_EQ(read_calvin_dir(d / "c", "actions", true).size(), 1u);  // sound before it is crafted
  return d / "c";
}

TEST(HostileInput, CalvinEpisodeIdsOfShape2To62By2AreRefused) {
  TempDir dir("hostile_calvin_ids");
  const std::string c = calvin_dir(dir);
  NpyArray a;
  a.descr = "<i8";
  a.shape = {int64_t{1} << 62, 2};  // 2^63 elements: numel() overflowed
  a.data.assign(32, 0);
  write_file(c + "/ep_start_end_ids.npy", make_npy(a));
  EXPECT_ONE_LINE_WITH(error_of([&] { open_dataset(c); }), "ep_start_end_ids.npy", "more elements than fit in 64 bits");
  a.shape = {int64_t{1} << 61, 2};  // 2^62 elements of 8 bytes: the byte count overflowed
  write_file(c + "/ep_start_end_ids.npy", make_npy(a));
  EXPECT_ONE_LINE_WITH(error_of([&] { open_dataset(c); }), "ep_start_end_ids.npy", "data size");
  a.shape = {int64_t{1} << 40, 2};  // fits in 64 bits, not in the file
  write_file(c + "/ep_start_end_ids.npy", make_npy(a));
  EXPECT_ONE_LINE_WITH(error_of([&] { open_dataset(c); }), "ep_start_end_ids.npy",
                       "truncated npy data: 32 bytes, shape needs 17592186044416");
}

TEST(HostileInput, CalvinFrameWhoseRgbShapeOverflows64BitsIsRefused) {
  TempDir dir("hostile_calvin_rgb");
  const std::string c = calvin_dir(dir);
  const std::string f = c + "/episode_0000011.npz";
  auto m = read_npz(f);
  m["rgb_static"].shape = {int64_t{1} << 32, int64_t{1} << 32, 3};
  std::vector<std::pair<std::string, NpyArray>> v(m.begin(), m.end());
  write_npz(f, v, true);
  for (const bool images : {false, true}) {
    DatasetOptions opt;
    opt.load_images = images;
    EXPECT_ONE_LINE_WITH(error_of([&] { open_dataset(c, opt); }), "episode_0000011.npz", "key 'rgb_static'",
                         "more elements than fit in 64 bits");
  }
  // Within 64 bits but past the image-side limit (the data is all there: 2 × 20000 × 3).
  m["rgb_static"].shape = {2, 20000, 3};
  m["rgb_static"].data.assign(2 * 20000 * 3, 1);
  v.assign(m.begin(), m.end());
  write_npz(f, v, true);
  EXPECT_ONE_LINE_WITH(error_of([&] { open_dataset(c); }), "episode_0000011.npz", "key 'rgb_static'",
                       "image size 2x20000 outside 1..16384");
}

TEST(HostileInput, CalvinWindowsOutsideTheFrameRangeAreRefused) {
  TempDir dir("hostile_calvin_window");
  const std::string c = calvin_dir(dir);
  fs::remove(c + "/lang_annotations/auto_lang_ann.npy");
  NpyArray a;
  a.descr = "<i8";
  a.shape = {1, 2};
  const int64_t ids[2] = {0, int64_t{1} << 40};
  a.data.resize(16);
  std::memcpy(a.data.data(), ids, 16);
  write_file(c + "/ep_start_end_ids.npy", make_npy(a));
  EXPECT_ONE_LINE_WITH(error_of([&] { open_dataset(c); }), "ep_start_end_ids.npy", "key 'ep_start_end_ids'",
                       "window 0 spans 1099511627776 frames");
  const int64_t negative[2] = {-5, 2};
  std::memcpy(a.data.data(), negative, 16);
  write_file(c + "/ep_start_end_ids.npy", make_npy(a));
  EXPECT_ONE_LINE_WITH(error_of([&] { open_dataset(c); }), "ep_start_end_ids.npy", "key 'ep_start_end_ids'",
                       "window 0 has frame id -5 outside 0..1e15");
}

// A pickle stream of MARK × n then LIST × n: a list nested n deep (2 bytes per level).
Bytes nested_lists(int n) {
  Bytes b = {0x80, 0x03};
  b.insert(b.end(), n, '(');
  b.insert(b.end(), n, 'l');
  b.push_back('.');
  return b;
}

TEST(HostileInput, PickleNestedTwoMillionDeepIsRefusedWithoutStackOverflow) {
  TempDir dir("hostile_pickle_deep");
  const std::string c = calvin_dir(dir);
  const std::string f = c + "/lang_annotations/auto_lang_ann.npy";
  NpyArray a;
  a.descr = "|O";
  a.data = nested_lists(2'000'000);
  write_file(f, make_npy(a));
  EXPECT_ONE_LINE_WITH(error_of([&] { open_dataset(c); }), "auto_lang_ann.npy", "bad pickle",
                       "containers nested deeper than 1000 levels");
  // Appends build depth too (EMPTY_LIST × n, then APPEND × (n - 1)).
  Bytes b = {0x80, 0x03};
  b.insert(b.end(), 5000, ']');
  b.insert(b.end(), 4999, 'a');
  b.push_back('.');
  EXPECT_ONE_LINE_WITH(error_of([&] { unpickle(b, "appends.pkl"); }), "appends.pkl", "nested deeper than 1000");
  // Within the bound: read, and the result is as deep as written.
  PyRef o = unpickle(nested_lists(1000), "ok.pkl");
  int depth = 0;
  for (; o && !o->items.empty(); o = o->items[0]) ++depth;
  EXPECT_EQ(depth, 999);
}

TEST(HostileInput, PickleCyclesAreRefused) {
  // A list that holds itself: EMPTY_LIST, BINPUT 0, BINGET 0, APPEND.
  const Bytes self = {0x80, 0x03, ']', 'q', 0, 'h', 0, 'a', '.'};
  EXPECT_ONE_LINE_WITH(error_of([&] { unpickle(self, "self.pkl"); }), "self.pkl", "bad pickle", "holds itself");
  // A two-list cycle: L1.append(L0), then L0.append(L1) through the memo.
  const Bytes two = {0x80, 0x03, ']', 'q', 0,  ']', 'q', 1, 'h', 0, 'a',  // L0 L1 <- L0
                     '0',  'h',  1,   'a', '.'};                          // L0 <- L1
  EXPECT_ONE_LINE_WITH(error_of([&] { unpickle(two, "two.pkl"); }), "two.pkl",
                       "modified after it was put into another");
  // Sharing without a cycle is fine (CPython memoizes and reuses strings and lists).
  const Bytes shared = {0x80, 0x03, ']', 'q', 0, ']', 'h', 0, 'a', 'h', 0, 'a', '.'};
  const PyRef o = unpickle(shared, "shared.pkl");
  ASSERT_EQ(o->items.size(), 2u);
  EXPECT_EQ(o->items[0], o->items[1]);
}

TEST(HostileInput, PickledNdarrayDataMustMatchItsShape) {
  NpyArray a;
  a.descr = "<f8";
  a.shape = {1000};
  a.data.assign(8, 0);  // one element's bytes for a 1000-element shape
  EXPECT_ONE_LINE_WITH(error_of([&] { unpickle(pickle(py_ndarray(a)), "short.pkl"); }), "short.pkl",
                       "ndarray data is 8 bytes, its shape and dtype 'f8' need 8000");
  a.shape = {int64_t{1} << 40, int64_t{1} << 40};
  EXPECT_ONE_LINE_WITH(error_of([&] { unpickle(pickle(py_ndarray(a)), "huge.pkl"); }), "huge.pkl",
                       "more elements than fit in 64 bits");
  a.shape = {1};  // matching: read
  EXPECT_EQ(unpickle(pickle(py_ndarray(a)), "ok.pkl")->array.data.size(), 8u);
}

TEST(HostileInput, PickleLengthThatWrapsThePositionIsRefused) {
  // BINBYTES8 of 2^64 - 1 bytes (fuzz/regressions/pickle/binbytes8_length_wraps): the bounds
  // check added the length to the position, wrapped, passed, and std::string was asked for
  // 2^64 - 1 bytes (std::length_error escaped: an abort).
  Bytes b = {0x80, 0x04, 0x8e};
  b.insert(b.end(), 8, 0xFF);
  b.push_back('.');
  EXPECT_ONE_LINE_WITH(error_of([&] { unpickle(b, "wrap.pkl"); }), "wrap.pkl", "bad pickle", "truncated stream");
  b[2] = 'B';  // BINBYTES with 2^32 - 1: truncated too
  EXPECT_ONE_LINE_WITH(error_of([&] { unpickle(b, "wrap4.pkl"); }), "wrap4.pkl", "truncated stream");
}

// ---- zip

void put16(Bytes& b, uint16_t v) {
  b.push_back(v & 0xFF);
  b.push_back(v >> 8);
}
void put32(Bytes& b, uint32_t v) {
  for (int k = 0; k < 4; ++k) b.push_back((v >> (8 * k)) & 0xFF);
}
void put64(Bytes& b, uint64_t v) {
  for (int k = 0; k < 8; ++k) b.push_back((v >> (8 * k)) & 0xFF);
}

struct Deflated {
  Bytes payload;
  uint32_t crc = 0;
};

// One member "m.npy" of method 8 with the given deflate payload, whose headers declare usize
// (0xFFFFFFFF with extra: the zip64 extra that follows, in the local header and the central
// directory alike, as numpy's force_zip64 writes it).
Bytes crafted_zip(const Deflated& d, uint32_t usize, const Bytes& extra) {
  const Bytes& payload = d.payload;
  Bytes z;
  const std::string name = "m.npy";
  put32(z, 0x04034b50);
  put16(z, 45), put16(z, 0), put16(z, 8), put16(z, 0), put16(z, 0x21);
  put32(z, d.crc), put32(z, static_cast<uint32_t>(payload.size())), put32(z, usize);
  put16(z, static_cast<uint16_t>(name.size())), put16(z, static_cast<uint16_t>(extra.size()));
  z.insert(z.end(), name.begin(), name.end());
  z.insert(z.end(), extra.begin(), extra.end());
  z.insert(z.end(), payload.begin(), payload.end());
  const uint32_t cd_off = static_cast<uint32_t>(z.size());
  put32(z, 0x02014b50);
  put16(z, 45), put16(z, 45), put16(z, 0), put16(z, 8), put16(z, 0), put16(z, 0x21);
  put32(z, d.crc), put32(z, static_cast<uint32_t>(payload.size())), put32(z, usize);
  put16(z, static_cast<uint16_t>(name.size())), put16(z, static_cast<uint16_t>(extra.size()));
  put16(z, 0), put16(z, 0), put16(z, 0), put32(z, 0), put32(z, 0);
  z.insert(z.end(), name.begin(), name.end());
  z.insert(z.end(), extra.begin(), extra.end());
  const uint32_t cd_size = static_cast<uint32_t>(z.size()) - cd_off;
  put32(z, 0x06054b50);
  put16(z, 0), put16(z, 0), put16(z, 1), put16(z, 1);
  put32(z, cd_size), put32(z, cd_off), put16(z, 0);
  return z;
}

// A deflate stream of n zero bytes and their CRC.
Deflated deflated_zeros(size_t n) {
  const Bytes zip = make_zip({{"x", Bytes(n, 0)}}, true);
  const uint16_t nlen = zip[26] | (zip[27] << 8), xlen = zip[28] | (zip[29] << 8);
  const uint32_t csize = zip[18] | (zip[19] << 8) | (zip[20] << 16) | (uint32_t(zip[21]) << 24);
  if (csize != 0xFFFFFFFF) return {};
  // make_zip's local header carries the sizes in its zip64 extra: usize, then csize.
  uint64_t c = 0;
  for (int k = 0; k < 8; ++k) c |= uint64_t(zip[30 + nlen + 4 + 8 + k]) << (8 * k);
  const size_t data = 30 + nlen + xlen;
  const uint32_t crc = zip[14] | (zip[15] << 8) | (zip[16] << 16) | (uint32_t(zip[17]) << 24);
  return {Bytes(zip.begin() + data, zip.begin() + data + c), crc};
}

TEST(HostileInput, ZipDeclaringGigabytesAllocatesOnlyWhatItInflates) {
  TempDir dir("hostile_zip_bomb");
  const Deflated payload = deflated_zeros(1000);
  ASSERT_FALSE(payload.payload.empty());
  // 4 GiB - 1 declared for a stream of 1000 bytes: no 4 GiB buffer, an error.
  write_file(dir / "claims.npz", crafted_zip(payload, 0xFFFFFFFE, {}));
  EXPECT_ONE_LINE_WITH(error_of([&] { read_zip(dir / "claims.npz"); }), "claims.npz", "key 'm.npy'",
                       "corrupt data: 1000 bytes, the archive declares 4294967294");
  // Declared smaller than the stream: stops at the declared size.
  write_file(dir / "short.npz", crafted_zip(payload, 10, {}));
  EXPECT_ONE_LINE_WITH(error_of([&] { read_zip(dir / "short.npz"); }), "short.npz", "more than the declared 10 bytes");
  // Past the per-member limit through a zip64 extra: refused before inflating.
  Bytes extra;
  put16(extra, 0x0001), put16(extra, 8), put64(extra, uint64_t{1} << 40);
  write_file(dir / "huge.npz", crafted_zip(payload, 0xFFFFFFFF, extra));
  EXPECT_ONE_LINE_WITH(error_of([&] { read_zip(dir / "huge.npz"); }), "huge.npz", "key 'm.npy'",
                       "declared size 1099511627776 bytes exceeds the limit of 4294967296");
}

TEST(HostileInput, ZipTruncatedZip64ExtraFieldIsRefused) {
  TempDir dir("hostile_zip64");
  const Deflated payload = deflated_zeros(16);
  Bytes extra;
  put16(extra, 0x0001), put16(extra, 0);  // says usize follows, holds nothing
  write_file(dir / "z64.npz", crafted_zip(payload, 0xFFFFFFFF, extra));
  // libzip refuses both before any member is read (its directory parser, ZIP_CHECKCONS).
  EXPECT_ONE_LINE_WITH(error_of([&] { read_zip(dir / "z64.npz"); }), "z64.npz", "key '/'", "Zip archive inconsistent");
  Bytes overlong;
  put16(overlong, 0x0001), put16(overlong, 64), put64(overlong, 16);  // claims 64, holds 8
  write_file(dir / "z64b.npz", crafted_zip(payload, 0xFFFFFFFF, overlong));
  EXPECT_ONE_LINE_WITH(error_of([&] { read_zip(dir / "z64b.npz"); }), "z64b.npz", "key '/'",
                       "Zip archive inconsistent");
  // The well-formed variant reads.
  Bytes good;
  put16(good, 0x0001), put16(good, 8), put64(good, 16);
  write_file(dir / "ok.npz", crafted_zip(payload, 0xFFFFFFFF, good));
  EXPECT_EQ(read_zip(dir / "ok.npz").at("m.npy").size(), 16u);
}

TEST(HostileInput, SafetensorsShapeOverflowIsRefused) {
  TempDir dir("hostile_safetensors");
  // shape (2^62, 4) F32 with no data: numel() wrapped to 0, so 0 bytes "matched".
  const std::string h = R"({"a": {"dtype": "F32", "shape": [4611686018427387904, 4], "data_offsets": [0, 0]}})";
  Bytes b;
  put64(b, h.size());
  b.insert(b.end(), h.begin(), h.end());
  write_file(dir / "t.safetensors", b);
  EXPECT_ONE_LINE_WITH(error_of([&] { read_safetensors(dir / "t.safetensors"); }), "t.safetensors", "key 'a'",
                       "more elements than fit in 64 bits");
  const std::string h2 = R"({"a": {"dtype": "F32", "shape": ["x"], "data_offsets": [0, 0]}})";
  Bytes b2;
  put64(b2, h2.size());
  b2.insert(b2.end(), h2.begin(), h2.end());
  write_file(dir / "t2.safetensors", b2);
  EXPECT_ONE_LINE_WITH(error_of([&] { read_safetensors(dir / "t2.safetensors"); }), "t2.safetensors", "key 'a'",
                       "non-integer");
}

TEST(HostileInput, ManifestFileEntriesStayInsideTheDataset) {
  TempDir dir("hostile_manifest");
  GenerateOptions o = testing_util::small_options(dir / "g");
  o.tasks = {"open_drawer"};
  o.episodes = 1;
  generate_dataset(o);
  // The task's file, copied outside the dataset, would read fine if the entry could reach it.
  fs::copy_file(dir / "g/open_drawer_demo.hdf5", dir / "outside.hdf5");
  std::ifstream in(dir / "g/manifest.json");
  nlohmann::json m = nlohmann::json::parse(in);
  in.close();
  for (const std::string& entry : {std::string("../outside.hdf5"), dir / "outside.hdf5",
                                   std::string("a/../../outside.hdf5"), std::string("."), std::string("")}) {
    m["tasks"][0]["file"] = entry;
    std::ofstream(dir / "g/manifest.json") << m.dump();
    EXPECT_ONE_LINE_WITH(error_of([&] { open_dataset(dir / "g"); }), "manifest.json", "key 'tasks[0].file'",
                         "is not a file inside the dataset directory");
  }
  m["tasks"][0]["file"] = "./sub/../open_drawer_demo.hdf5";  // stays inside: read
  std::ofstream(dir / "g/manifest.json") << m.dump();
  EXPECT_EQ(open_dataset(dir / "g").episodes.size(), 1u);
}

}  // namespace
}  // namespace covar::data
