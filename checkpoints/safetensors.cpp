#include "checkpoints/safetensors.h"

#include <nlohmann/json.hpp>

#include <algorithm>
#include <bit>
#include <cstring>
#include <set>

#include "core/bytes.h"
#include "core/error.h"
#include "core/file_io.h"

namespace covar {

static_assert(std::endian::native == std::endian::little, "covar writes little-endian tensors");

namespace {

struct DTypeInfo {
  DType d;
  const char* name;
  size_t size;
};
constexpr DTypeInfo kDTypes[] = {
    {DType::F64, "F64", 8},   {DType::F32, "F32", 4}, {DType::F16, "F16", 2}, {DType::BF16, "BF16", 2},
    {DType::I64, "I64", 8},   {DType::I32, "I32", 4}, {DType::I16, "I16", 2}, {DType::I8, "I8", 1},
    {DType::U64, "U64", 8},   {DType::U32, "U32", 4}, {DType::U16, "U16", 2}, {DType::U8, "U8", 1},
    {DType::BOOL, "BOOL", 1},
};

}  // namespace

const char* dtype_name(DType d) {
  for (const auto& i : kDTypes)
    if (i.d == d) return i.name;
  return "?";
}
size_t dtype_size(DType d) {
  for (const auto& i : kDTypes)
    if (i.d == d) return i.size;
  return 0;
}
bool parse_dtype(std::string_view s, DType& out) {
  for (const auto& i : kDTypes)
    if (s == i.name) return out = i.d, true;
  return false;
}

std::string shape_str(const std::vector<int64_t>& shape) {
  std::string s = "[";
  for (size_t i = 0; i < shape.size(); ++i) s += (i ? ", " : "") + std::to_string(shape[i]);
  return s + "]";
}

float half_to_float(uint16_t h) {
  const uint32_t sign = (h & 0x8000u) << 16;
  uint32_t exp = (h >> 10) & 0x1f, mant = h & 0x3ffu, bits;
  if (exp == 0x1f) {
    bits = sign | 0x7f800000u | (mant << 13);
  } else if (exp == 0) {
    if (mant == 0) {
      bits = sign;
    } else {  // subnormal: normalise
      int e = -1;
      do ++e, mant <<= 1;
      while (!(mant & 0x400u));
      bits = sign | ((127 - 15 - e) << 23) | ((mant & 0x3ffu) << 13);
    }
  } else {
    bits = sign | ((exp + 127 - 15) << 23) | (mant << 13);
  }
  return std::bit_cast<float>(bits);
}

float bf16_to_float(uint16_t h) {
  return std::bit_cast<float>(static_cast<uint32_t>(h) << 16);
}

std::string safetensors_header(const std::vector<TensorData>& tensors,
                               const std::map<std::string, std::string>& metadata) {
  nlohmann::ordered_json j = nlohmann::ordered_json::object();
  if (!metadata.empty()) {
    nlohmann::ordered_json m = nlohmann::ordered_json::object();
    for (const auto& [k, v] : metadata) m[k] = v;
    j["__metadata__"] = std::move(m);
  }
  size_t offset = 0;
  std::set<std::string_view> seen;
  for (const TensorData& t : tensors) {
    COVAR_ASSERT(t.name != "__metadata__" && !t.name.empty(), "bad tensor name '{}'", t.name);
    COVAR_ASSERT(seen.insert(t.name).second, "tensor '{}' written twice", t.name);
    size_t numel = 1;
    for (int64_t d : t.shape) {
      COVAR_ASSERT(d >= 0);
      numel *= static_cast<size_t>(d);
    }
    COVAR_ASSERT(numel * dtype_size(t.dtype) == t.nbytes, "tensor '{}': {} bytes for shape {} {}", t.name, t.nbytes,
                 shape_str(t.shape), dtype_name(t.dtype));
    j[t.name] = {{"dtype", dtype_name(t.dtype)}, {"shape", t.shape}, {"data_offsets", {offset, offset + t.nbytes}}};
    offset += t.nbytes;
  }
  std::string h = j.dump();
  h.append((8 - h.size() % 8) % 8, ' ');
  return h;
}

void write_safetensors(FileSink& sink, const std::vector<TensorData>& tensors,
                       const std::map<std::string, std::string>& metadata) {
  const std::string h = safetensors_header(tensors, metadata);
  uint8_t len[8];
  const uint64_t n = h.size();
  for (int i = 0; i < 8; ++i) len[i] = static_cast<uint8_t>(n >> (8 * i));
  sink.write(len, 8);
  sink.write(h.data(), h.size());
  for (const TensorData& t : tensors)
    if (t.nbytes) sink.write(t.data, t.nbytes);
}

SafetensorsFile SafetensorsFile::read(const std::filesystem::path& path) {
  return parse(read_file_bytes(path), path.string());
}

SafetensorsFile SafetensorsFile::parse(std::vector<uint8_t> bytes, std::string name) {
  SafetensorsFile f;
  f.name_ = std::move(name);
  f.bytes_ = std::move(bytes);
  const std::string& file = f.name_;
  const size_t size = f.bytes_.size();
  if (size < 8) fail("{}: not a safetensors file: {} bytes, shorter than the 8-byte header length", file, size);
  uint64_t n = 0;
  for (int i = 0; i < 8; ++i) n |= static_cast<uint64_t>(f.bytes_[i]) << (8 * i);
  if (n > kMaxSafetensorsHeader)
    fail("{}: safetensors header length {} exceeds the {} byte limit", file, n, kMaxSafetensorsHeader);
  if (n > size - 8)
    fail(
        "{}: safetensors header length {} is larger than the file ({} bytes after the length; "
        "truncated?)",
        file, n, size - 8);
  if (n < 2) fail("{}: safetensors header of {} bytes is not a JSON object", file, n);
  f.data_start_ = 8 + n;
  const char* hb = reinterpret_cast<const char*>(f.bytes_.data() + 8);
  if (hb[0] != '{') fail("{}: safetensors header does not start with '{{'", file);

  // Duplicate keys: nlohmann keeps the last silently, so track every object's keys while parsing.
  std::vector<std::set<std::string>> keys;
  std::string duplicate;
  auto cb = [&](int, nlohmann::json::parse_event_t ev, nlohmann::json& parsed) {
    using E = nlohmann::json::parse_event_t;
    if (ev == E::object_start)
      keys.emplace_back();
    else if (ev == E::object_end)
      keys.pop_back();
    else if (ev == E::key && !keys.back().insert(parsed.get<std::string>()).second && duplicate.empty())
      duplicate = parsed.get<std::string>();
    return true;
  };
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(hb, hb + n, cb);
  } catch (const nlohmann::json::exception& e) {
    fail("{}: safetensors header is not valid JSON: {}", file, e.what());
  }
  if (!duplicate.empty()) fail("{}: safetensors header has the key '{}' twice", file, duplicate);
  if (!j.is_object()) fail("{}: safetensors header is not a JSON object", file);

  const size_t data_size = size - f.data_start_;
  for (auto it = j.begin(); it != j.end(); ++it) {
    const std::string& key = it.key();
    const nlohmann::json& v = it.value();
    if (key == "__metadata__") {
      if (!v.is_object()) fail("{}: __metadata__ is not an object", file);
      for (auto m = v.begin(); m != v.end(); ++m) {
        if (!m.value().is_string())
          fail("{}: __metadata__ value of '{}' is not a string (safetensors allows strings only)", file, m.key());
        f.metadata_[m.key()] = m.value().get<std::string>();
      }
      continue;
    }
    if (!v.is_object()) fail("{}: tensor '{}': entry is not an object", file, key);
    for (auto m = v.begin(); m != v.end(); ++m)
      if (m.key() != "dtype" && m.key() != "shape" && m.key() != "data_offsets")
        fail("{}: tensor '{}': unknown field '{}'", file, key, m.key());
    Tensor t;
    t.name = key;
    if (!v.contains("dtype") || !v["dtype"].is_string())
      fail("{}: tensor '{}': missing or non-string dtype", file, key);
    const std::string ds = v["dtype"].get<std::string>();
    if (!parse_dtype(ds, t.dtype)) fail("{}: tensor '{}': unknown dtype '{}'", file, key, ds);
    if (!v.contains("shape") || !v["shape"].is_array()) fail("{}: tensor '{}': missing or non-array shape", file, key);
    size_t numel = 1;
    for (const auto& d : v["shape"]) {
      if (!d.is_number_unsigned())
        fail("{}: tensor '{}': shape entry {} is not a non-negative integer", file, key, d.dump());
      const uint64_t dim = d.get<uint64_t>();
      if (dim > static_cast<uint64_t>(INT64_MAX) || __builtin_mul_overflow(numel, dim, &numel))
        fail("{}: tensor '{}': shape {} overflows", file, key, v["shape"].dump());
      t.shape.push_back(static_cast<int64_t>(dim));
    }
    t.numel = numel;
    const auto& off = v.contains("data_offsets") ? v["data_offsets"] : nlohmann::json();
    if (!off.is_array() || off.size() != 2 || !off[0].is_number_unsigned() || !off[1].is_number_unsigned())
      fail("{}: tensor '{}': data_offsets must be two non-negative integers", file, key);
    const uint64_t b = off[0].get<uint64_t>(), e = off[1].get<uint64_t>();
    if (b > e) fail("{}: tensor '{}': data_offsets [{}, {}] end before they begin", file, key, b, e);
    if (e > data_size)
      fail(
          "{}: tensor '{}': data_offsets [{}, {}] run past the end of the data ({} bytes; "
          "truncated?)",
          file, key, b, e, data_size);
    size_t want = 0;
    if (__builtin_mul_overflow(numel, dtype_size(t.dtype), &want) || want != e - b)
      fail("{}: tensor '{}': shape {} of {} needs {} bytes, data_offsets [{}, {}] hold {}", file, key,
           shape_str(t.shape), ds, numel * dtype_size(t.dtype), b, e, e - b);
    t.begin = b, t.end = e;
    f.tensors_.push_back(std::move(t));
  }

  // The ranges must tile the data section exactly.
  std::vector<const Tensor*> by_offset;
  for (const Tensor& t : f.tensors_) by_offset.push_back(&t);
  std::sort(by_offset.begin(), by_offset.end(), [](const Tensor* a, const Tensor* b) {
    return a->begin != b->begin ? a->begin < b->begin : a->end < b->end;
  });
  size_t pos = 0;
  for (const Tensor* t : by_offset) {
    if (t->begin > pos)
      fail("{}: tensor '{}': gap of {} bytes before its data_offsets [{}, {}]", file, t->name, t->begin - pos, t->begin,
           t->end);
    if (t->begin < pos)
      fail("{}: tensor '{}': data_offsets [{}, {}] overlap the previous tensor (which ends at {})", file, t->name,
           t->begin, t->end, pos);
    pos = t->end;
  }
  if (pos != data_size)
    fail("{}: {} bytes of trailing data after the last tensor (data ends at {}, file has {})", file, data_size - pos,
         pos, data_size);
  std::sort(f.tensors_.begin(), f.tensors_.end(), [](const Tensor& a, const Tensor& b) { return a.name < b.name; });
  return f;
}

const SafetensorsFile::Tensor* SafetensorsFile::find(std::string_view name) const {
  auto it = std::lower_bound(tensors_.begin(), tensors_.end(), name,
                             [](const Tensor& t, std::string_view n) { return t.name < n; });
  return it != tensors_.end() && it->name == name ? &*it : nullptr;
}

std::span<const uint8_t> SafetensorsFile::bytes(const Tensor& t) const {
  return {bytes_.data() + data_start_ + t.begin, t.end - t.begin};
}

void SafetensorsFile::to_float(const Tensor& t, std::span<float> out) const {
  COVAR_ASSERT(out.size() == t.numel, "tensor '{}': {} floats for {} elements", t.name, out.size(), t.numel);
  const uint8_t* p = bytes_.data() + data_start_ + t.begin;
  const size_t n = t.numel;
  switch (t.dtype) {
    case DType::F32:
      if (n) std::memcpy(out.data(), p, n * 4);  // an empty tensor's out.data() may be null
      return;
    case DType::F64:
      for (size_t i = 0; i < n; ++i) out[i] = static_cast<float>(load_le<double>(p + 8 * i));
      return;
    case DType::F16:
      for (size_t i = 0; i < n; ++i) out[i] = half_to_float(load_le<uint16_t>(p + 2 * i));
      return;
    case DType::BF16:
      for (size_t i = 0; i < n; ++i) out[i] = bf16_to_float(load_le<uint16_t>(p + 2 * i));
      return;
    case DType::I64:
      for (size_t i = 0; i < n; ++i) out[i] = static_cast<float>(load_le<int64_t>(p + 8 * i));
      return;
    case DType::I32:
      for (size_t i = 0; i < n; ++i) out[i] = static_cast<float>(load_le<int32_t>(p + 4 * i));
      return;
    case DType::I16:
      for (size_t i = 0; i < n; ++i) out[i] = static_cast<float>(load_le<int16_t>(p + 2 * i));
      return;
    case DType::I8:
      for (size_t i = 0; i < n; ++i) out[i] = static_cast<float>(static_cast<int8_t>(p[i]));
      return;
    case DType::U64:
      for (size_t i = 0; i < n; ++i) out[i] = static_cast<float>(load_le<uint64_t>(p + 8 * i));
      return;
    case DType::U32:
      for (size_t i = 0; i < n; ++i) out[i] = static_cast<float>(load_le<uint32_t>(p + 4 * i));
      return;
    case DType::U16:
      for (size_t i = 0; i < n; ++i) out[i] = static_cast<float>(load_le<uint16_t>(p + 2 * i));
      return;
    case DType::U8:
    case DType::BOOL:
      for (size_t i = 0; i < n; ++i) out[i] = static_cast<float>(p[i]);
      return;
  }
}

std::vector<float> SafetensorsFile::to_float(const Tensor& t) const {
  std::vector<float> out(t.numel);
  to_float(t, out);
  return out;
}

std::vector<int64_t> SafetensorsFile::to_int64(const Tensor& t) const {
  const uint8_t* p = bytes_.data() + data_start_ + t.begin;
  std::vector<int64_t> out(t.numel);
  for (size_t i = 0; i < t.numel; ++i) {
    switch (t.dtype) {
      case DType::I64:
        out[i] = load_le<int64_t>(p + 8 * i);
        break;
      case DType::I32:
        out[i] = load_le<int32_t>(p + 4 * i);
        break;
      case DType::U8:
        out[i] = p[i];
        break;
      default:
        fail("{}: tensor '{}': expected an integer dtype, got {}", name_, t.name, dtype_name(t.dtype));
    }
  }
  return out;
}

}  // namespace covar
