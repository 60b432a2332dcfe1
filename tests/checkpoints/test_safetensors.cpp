// safetensors: round trip, exact byte layout, dtype conversion, and one test per violation.
#include <gtest/gtest.h>

#include <cstring>

#include "checkpoints/safetensors.h"
#include "checkpoints/weights_hash.h"
#include "core/error.h"
#include "core/file_io.h"
#include "tests/checkpoints/test_util.h"

namespace covar {
namespace {

using testing::TempDir;

// A raw file from a header string and data bytes (header padded unless told otherwise).
std::vector<uint8_t> raw(std::string header, const std::string& data, bool pad = true, uint64_t force_len = 0) {
  if (pad) header.append((8 - header.size() % 8) % 8, ' ');
  const uint64_t n = force_len ? force_len : header.size();
  std::vector<uint8_t> out(8 + header.size() + data.size());
  for (int i = 0; i < 8; ++i) out[i] = static_cast<uint8_t>(n >> (8 * i));
  std::copy(header.begin(), header.end(), out.begin() + 8);
  std::copy(data.begin(), data.end(), out.begin() + 8 + std::ptrdiff_t(header.size()));
  return out;
}

void expect_rejected(const std::vector<uint8_t>& bytes, const std::string& part) {
  try {
    SafetensorsFile::parse(bytes, "bad.safetensors");
    ADD_FAILURE() << "accepted; expected an error containing '" << part << "'";
  } catch (const Error& e) {
    const std::string w = e.what();
    EXPECT_NE(w.find("bad.safetensors"), std::string::npos) << w;
    EXPECT_NE(w.find(part), std::string::npos) << w;
    EXPECT_EQ(w.find('\n'), std::string::npos) << "not one line: " << w;
  }
}

class VectorSink : public FileSink {
 public:
  void write(const void* d, size_t n) override {
    const auto* p = static_cast<const uint8_t*>(d);
    bytes.insert(bytes.end(), p, p + n);
  }
  void sync() override {}
  void close() override {}
  std::vector<uint8_t> bytes;
};

TEST(Safetensors, RoundTripAndExactLayout) {
  const std::vector<float> w = {1.5f, -2.0f, 3.25f, 0.0f, 1e-3f, 7.0f};
  const std::vector<int64_t> ids = {-1, 0, 1LL << 40};
  const std::vector<uint8_t> mask = {0, 1, 255};
  VectorSink s;
  write_safetensors(s,
                    {{"layer.weight", DType::F32, {2, 3}, w.data(), w.size() * 4},
                     {"ids", DType::I64, {3}, ids.data(), 24},
                     {"mask", DType::U8, {3}, mask.data(), 3},
                     {"scalar", DType::I64, {}, ids.data(), 8}},
                    {{"format", "pt"}});
  uint64_t n = 0;
  std::memcpy(&n, s.bytes.data(), 8);
  EXPECT_EQ((8 + n) % 8, 0u);
  const std::string header(reinterpret_cast<const char*>(s.bytes.data() + 8), n);
  EXPECT_EQ(header.front(), '{');
  EXPECT_EQ(header.find("\"layer.weight\":{\"dtype\":\"F32\",\"shape\":[2,3],\"data_offsets\":[0,24]}"),
            header.find("\"layer.weight\""));
  EXPECT_EQ(s.bytes.size(), 8 + n + 24 + 24 + 3 + 8);
  // First tensor's bytes sit right after the header, little-endian.
  EXPECT_EQ(std::memcmp(s.bytes.data() + 8 + n, w.data(), 24), 0);

  const auto f = SafetensorsFile::parse(s.bytes, "mem");
  ASSERT_EQ(f.tensors().size(), 4u);
  EXPECT_EQ(f.tensors()[0].name, "ids");  // sorted by name
  EXPECT_EQ(f.metadata().at("format"), "pt");
  EXPECT_EQ(f.to_float(*f.find("layer.weight")), w);
  EXPECT_EQ(f.to_int64(*f.find("ids")), ids);
  EXPECT_EQ(f.find("scalar")->shape.size(), 0u);
  EXPECT_EQ(f.find("scalar")->numel, 1u);
  EXPECT_EQ(f.to_float(*f.find("mask")), (std::vector<float>{0, 1, 255}));
}

TEST(Safetensors, ConvertsHalfAndBFloat16) {
  // F16: 1.0 = 0x3c00, -2.0 = 0xc000, 65504 = 0x7bff, smallest subnormal 2^-24 = 0x0001.
  // BF16: 1.0 = 0x3f80, -0.5 = 0xbf00, 3.140625 = 0x4049.
  const uint16_t h[] = {0x3c00, 0xc000, 0x7bff, 0x0001};
  const uint16_t b[] = {0x3f80, 0xbf00, 0x4049};
  std::string data(reinterpret_cast<const char*>(h), 8);
  data.append(reinterpret_cast<const char*>(b), 6);
  const auto f = SafetensorsFile::parse(
      raw(R"({"h":{"dtype":"F16","shape":[4],"data_offsets":[0,8]},"b":{"dtype":"BF16","shape":[3],"data_offsets":[8,14]}})",
          data),
      "mem");
  EXPECT_EQ(f.to_float(*f.find("h")), (std::vector<float>{1.0f, -2.0f, 65504.0f, std::ldexp(1.0f, -24)}));
  EXPECT_EQ(f.to_float(*f.find("b")), (std::vector<float>{1.0f, -0.5f, 3.140625f}));
}

TEST(Safetensors, ReadsFromDiskAndHashesLikeTheArena) {
  TempDir d;
  ParamArena<float> a;
  a.add("b.weight", {3, 2});
  a.add("a.bias", {5});
  a.allocate();
  for (size_t i = 0; i < a.size(); ++i) a.params()[i] = 0.25f * static_cast<float>(i);
  std::vector<TensorData> t;
  for (const auto& e : a.entries()) t.push_back({e.name, DType::F32, e.shape, a.param(a.find(e.name)), e.numel * 4});
  {
    auto sink = default_file_system().create(d / "w.safetensors");
    write_safetensors(*sink, t);
    sink->close();
  }
  const auto f = SafetensorsFile::read(d / "w.safetensors");
  EXPECT_EQ(weights_hash(f), weights_hash(a));
  a.params()[a.entry(1).offset + 4] += 1.0f;
  EXPECT_NE(weights_hash(f), weights_hash(a));
}

TEST(Safetensors, PythonReadsTheBytes) {
  // Python's `safetensors` is not installable here; check the same rules it applies with
  // json + struct (skipped when python3 is absent).
  if (testing::run_process({"/usr/bin/python3", "-c", "pass"}) != 0) GTEST_SKIP() << "no python3";
  TempDir d;
  const std::vector<float> w = {1, 2, 3, 4};
  const uint16_t hb[] = {0x3c00};
  {
    auto sink = default_file_system().create(d / "x.safetensors");
    write_safetensors(*sink, {{"w", DType::F32, {2, 2}, w.data(), 16}, {"h", DType::F16, {1}, hb, 2}},
                      {{"format", "pt"}});
    sink->close();
  }
  testing::spit(d / "check.py", R"(
import json, struct, sys
b = open(sys.argv[1], 'rb').read()
n, = struct.unpack('<Q', b[:8])
assert (8 + n) % 8 == 0 and n <= 100_000_000
h = json.loads(b[8:8 + n].decode('utf-8'))
meta = h.pop('__metadata__', {})
assert all(isinstance(k, str) and isinstance(v, str) for k, v in meta.items())
size = {'F32': 4, 'F16': 2}
pos = 0
for name, t in sorted(h.items(), key=lambda kv: kv[1]['data_offsets']):
    s, e = t['data_offsets']
    assert s == pos, name
    numel = 1
    for x in t['shape']: numel *= x
    assert e - s == numel * size[t['dtype']], name
    pos = e
assert 8 + n + pos == len(b)
assert struct.unpack('<4f', b[8 + n + h['w']['data_offsets'][0]:][:16]) == (1.0, 2.0, 3.0, 4.0)
)");
  EXPECT_EQ(testing::run_process({"/usr/bin/python3", (d / "check.py").string(), (d / "x.safetensors").string()}), 0);
}

// An empty F32 tensor converts to an empty vector (fuzz/regressions/safetensors/: its copy was a
// memcpy from a null pointer, undefined behaviour even for 0 bytes).
TEST(Safetensors, EmptyTensorsConvert) {
  const SafetensorsFile f = SafetensorsFile::parse(raw(R"({"e":{"dtype":"F32","shape":[0,4],"data_offsets":[0,0]},)"
                                                       R"("i":{"dtype":"I64","shape":[0],"data_offsets":[0,0]}})",
                                                       ""),
                                                   "empty.safetensors");
  EXPECT_TRUE(f.to_float(*f.find("e")).empty());
  EXPECT_TRUE(f.to_int64(*f.find("i")).empty());
}

constexpr const char* kOne = R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}})";
const std::string kEight(8, '\0');

TEST(SafetensorsViolations, ShorterThanTheLength) {
  expect_rejected({1, 2, 3}, "shorter than the 8-byte");
}
TEST(SafetensorsViolations, HeaderLargerThanFile) {
  expect_rejected(raw(kOne, kEight, true, 4096), "larger than the file");
}
TEST(SafetensorsViolations, HeaderLargerThanCap) {
  expect_rejected(raw(kOne, kEight, true, 200'000'000), "exceeds the 100000000 byte limit");
}
TEST(SafetensorsViolations, InvalidJson) {
  expect_rejected(raw(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]})", kEight), "not valid JSON");
}
TEST(SafetensorsViolations, NotAnObject) {
  expect_rejected(raw("[1,2]", ""), "does not start with");
}
TEST(SafetensorsViolations, DuplicateTensor) {
  expect_rejected(
      raw(R"({"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"a":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}})",
          kEight),
      "key 'a' twice");
}
TEST(SafetensorsViolations, DuplicateField) {
  expect_rejected(raw(R"({"a":{"dtype":"F32","dtype":"F16","shape":[2],"data_offsets":[0,8]}})", kEight),
                  "key 'dtype' twice");
}
TEST(SafetensorsViolations, Gap) {
  expect_rejected(
      raw(R"({"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"b":{"dtype":"F32","shape":[1],"data_offsets":[8,12]}})",
          std::string(12, '\0')),
      "tensor 'b': gap of 4 bytes");
}
TEST(SafetensorsViolations, GapAtStart) {
  expect_rejected(raw(R"({"a":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}})", kEight), "tensor 'a': gap");
}
TEST(SafetensorsViolations, Overlap) {
  expect_rejected(
      raw(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}})",
          kEight),
      "overlap");
}
TEST(SafetensorsViolations, SizeMismatch) {
  expect_rejected(raw(R"({"a":{"dtype":"F32","shape":[3],"data_offsets":[0,8]}})", kEight),
                  "tensor 'a': shape [3] of F32 needs 12 bytes");
}
TEST(SafetensorsViolations, UnknownDtype) {
  expect_rejected(raw(R"({"a":{"dtype":"F8_E9","shape":[8],"data_offsets":[0,8]}})", kEight),
                  "tensor 'a': unknown dtype 'F8_E9'");
}
TEST(SafetensorsViolations, NonStringMetadata) {
  expect_rejected(raw(R"({"__metadata__":{"epoch":3},"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}})", kEight),
                  "__metadata__ value of 'epoch' is not a string");
}
TEST(SafetensorsViolations, TrailingGarbage) {
  expect_rejected(raw(kOne, kEight + "xx"), "2 bytes of trailing data");
}
TEST(SafetensorsViolations, TruncatedData) {
  expect_rejected(raw(kOne, "abc"), "tensor 'a': data_offsets [0, 8] run past the end");
}
TEST(SafetensorsViolations, NegativeOrFractionalShape) {
  expect_rejected(raw(R"({"a":{"dtype":"F32","shape":[-2],"data_offsets":[0,8]}})", kEight),
                  "not a non-negative integer");
  expect_rejected(raw(R"({"a":{"dtype":"F32","shape":[2.0],"data_offsets":[0,8]}})", kEight),
                  "not a non-negative integer");
}
TEST(SafetensorsViolations, ReversedOffsets) {
  expect_rejected(raw(R"({"a":{"dtype":"F32","shape":[0],"data_offsets":[8,0]}})", kEight), "end before they begin");
}
TEST(SafetensorsViolations, MissingOrUnknownField) {
  expect_rejected(raw(R"({"a":{"dtype":"F32","data_offsets":[0,8]}})", kEight),
                  "tensor 'a': missing or non-array shape");
  expect_rejected(raw(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8],"x":1}})", kEight), "unknown field 'x'");
}

}  // namespace
}  // namespace covar
