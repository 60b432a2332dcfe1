#include "data/embeddings.h"

#include <nlohmann/json.hpp>

#include <bit>
#include <cstring>

#include "core/error.h"
#include "data/numpy_io.h"

namespace covar::data {

int64_t FloatTensor::numel() const {
  int64_t n = 1;
  for (int64_t d : shape) n *= d;
  return n;
}

namespace {

float half_to_float(uint16_t h) {
  const uint32_t sign = (h & 0x8000u) << 16, exp = (h >> 10) & 0x1F, man = h & 0x3FF;
  if (exp == 0) return std::ldexp(static_cast<float>(man), -24) * (sign ? -1.0f : 1.0f);
  if (exp == 31) return std::bit_cast<float>(sign | 0x7F800000u | (man << 13));
  return std::bit_cast<float>(sign | ((exp + 112) << 23) | (man << 13));
}

}  // namespace

std::map<std::string, FloatTensor> read_safetensors(const std::string& path) {
  return parse_safetensors(read_file(path), path);
}

std::map<std::string, FloatTensor> parse_safetensors(const Bytes& b, const std::string& path) {
  if (b.size() < 8) fail("{}: key '/': truncated safetensors file", path);
  uint64_t hlen = 0;
  std::memcpy(&hlen, b.data(), 8);
  if (hlen > b.size() - 8) fail("{}: key '/': header length {} exceeds the file", path, hlen);
  const nlohmann::json h =
      nlohmann::json::parse(b.begin() + 8, b.begin() + 8 + static_cast<std::ptrdiff_t>(hlen), nullptr, false);
  if (h.is_discarded() || !h.is_object()) fail("{}: key '/': header is not a JSON object", path);
  const size_t base = 8 + hlen;
  std::map<std::string, FloatTensor> out;
  for (const auto& [name, info] : h.items()) {
    if (name == "__metadata__") continue;
    if (!info.is_object() || !info.contains("dtype") || !info.contains("shape") || !info.contains("data_offsets"))
      fail("{}: key '{}': needs dtype, shape and data_offsets", path, name);
    const auto& offsets = info["data_offsets"];
    if (!info["dtype"].is_string() || !info["shape"].is_array() || !offsets.is_array() || offsets.size() != 2 ||
        !offsets[0].is_number_unsigned() || !offsets[1].is_number_unsigned())
      fail("{}: key '{}': expected a string dtype, an array shape and two data_offsets", path, name);
    const std::string dtype = info["dtype"].get<std::string>();
    FloatTensor t;
    for (const auto& d : info["shape"]) {
      if (!d.is_number_integer()) fail("{}: key '{}': shape holds a non-integer", path, name);
      t.shape.push_back(d.get<int64_t>());
    }
    const std::string where = fmt::format("{}: key '{}'", path, name);
    const int64_t numel = checked_numel(t.shape, where);
    const uint64_t begin = offsets[0].get<uint64_t>(), end = offsets[1].get<uint64_t>();
    const int size = dtype == "F32" ? 4 : dtype == "F64" ? 8 : (dtype == "F16" || dtype == "BF16") ? 2 : 0;
    if (size == 0) fail("{}: key '{}': expected a float dtype (F32, F16, BF16, F64), got {}", path, name, dtype);
    if (end < begin || end > b.size() - base)
      fail("{}: key '{}': data_offsets outside the file (truncated?)", path, name);
    if (checked_mul(static_cast<uint64_t>(numel), size, UINT64_MAX, where, "data size") != end - begin)
      fail("{}: key '{}': {} bytes for shape of {} elements", path, name, end - begin, numel);
    t.data.resize(t.numel());
    const uint8_t* p = b.data() + base + begin;
    for (int64_t i = 0; i < t.numel(); ++i) {
      if (dtype == "F32")
        std::memcpy(&t.data[i], p + 4 * i, 4);
      else if (dtype == "F64") {
        double v;
        std::memcpy(&v, p + 8 * i, 8);
        t.data[i] = static_cast<float>(v);
      } else {
        uint16_t v;
        std::memcpy(&v, p + 2 * i, 2);
        t.data[i] = dtype == "F16" ? half_to_float(v) : std::bit_cast<float>(static_cast<uint32_t>(v) << 16);
      }
    }
    out[name] = std::move(t);
  }
  return out;
}

void write_safetensors(const std::string& path, const std::map<std::string, FloatTensor>& tensors,
                       const std::map<std::string, std::string>& metadata) {
  nlohmann::json h = nlohmann::json::object();
  if (!metadata.empty()) h["__metadata__"] = metadata;
  uint64_t off = 0;
  for (const auto& [name, t] : tensors) {
    const uint64_t n = static_cast<uint64_t>(t.data.size()) * 4;
    h[name] = {{"dtype", "F32"}, {"shape", t.shape}, {"data_offsets", {off, off + n}}};
    off += n;
  }
  std::string hs = h.dump();
  hs += std::string((8 - hs.size() % 8) % 8, ' ');
  Bytes out(8 + hs.size());
  const uint64_t hl = hs.size();
  std::memcpy(out.data(), &hl, 8);
  std::memcpy(out.data() + 8, hs.data(), hs.size());
  for (const auto& [name, t] : tensors) {
    const auto* p = reinterpret_cast<const uint8_t*>(t.data.data());
    out.insert(out.end(), p, p + t.data.size() * 4);
  }
  write_file(path, out);
}

TextEmbeddings::TextEmbeddings(const std::string& path) : path_(path), t_(read_safetensors(path)) {}

const FloatTensor& TextEmbeddings::get(const std::string& instruction) const {
  auto it = t_.find(instruction);
  if (it == t_.end()) fail("{}: key '{}': no embedding for this instruction", path_, instruction);
  return it->second;
}

VideoLatents::VideoLatents(const std::string& path) : path_(path), t_(read_safetensors(path)) {}

FloatTensor VideoLatents::for_clip(const Clip& clip) const {
  auto it = t_.find(clip.episode_id);
  if (it == t_.end()) fail("{}: key '{}': no latents for this episode", path_, clip.episode_id);
  const FloatTensor& src = it->second;
  if (src.shape.empty()) fail("{}: key '{}': expected shape (N, ...)", path_, clip.episode_id);
  const int64_t per = src.numel() / std::max<int64_t>(src.shape[0], 1);
  FloatTensor out;
  out.shape = src.shape;
  out.shape[0] = static_cast<int64_t>(clip.frame_index.size());
  for (int t : clip.frame_index) {
    if (t >= src.shape[0])
      fail("{}: key '{}': {} latent frames, the clip needs frame {}", path_, clip.episode_id, src.shape[0], t);
    out.data.insert(out.data.end(), src.data.begin() + t * per, src.data.begin() + (t + 1) * per);
  }
  return out;
}

}  // namespace covar::data
