// safetensors, exactly per the format (https://github.com/huggingface/safetensors):
//   8 bytes   N, the header length, unsigned little-endian
//   N bytes   a JSON object: "NAME": {"dtype": "F32", "shape": [..], "data_offsets": [b, e]}
//             per tensor, optionally "__metadata__": {string: string}; padded with spaces so
//             that 8 + N is a multiple of 8
//   the rest  the tensor bytes, little-endian, row-major; offsets count from the first byte after
//             the header; the ranges tile the data exactly (no gap, no overlap, nothing after).
// Python's `safetensors` reads what write_safetensors() writes. docs/checkpoints.md has the
// exact subset and the list of rejected violations.
#pragma once

#include <cstdint>
#include <filesystem>
#include <map>
#include <span>
#include <string>
#include <string_view>
#include <vector>

namespace covar {

class FileSink;

enum class DType { F64, F32, F16, BF16, I64, I32, I16, I8, U64, U32, U16, U8, BOOL };

const char* dtype_name(DType d);
size_t dtype_size(DType d);
bool parse_dtype(std::string_view s, DType& out);

// The largest header the reader accepts (as the Python reader: 100 MB).
inline constexpr uint64_t kMaxSafetensorsHeader = 100'000'000;

// A tensor to write; data points at nbytes = numel * dtype_size bytes, little-endian.
struct TensorData {
  std::string name;
  DType dtype = DType::F32;
  std::vector<int64_t> shape;
  const void* data = nullptr;
  size_t nbytes = 0;
};

// The padded header (without the 8-byte length). Tensors are laid out in the given order.
std::string safetensors_header(const std::vector<TensorData>& tensors,
                               const std::map<std::string, std::string>& metadata);
// Writes a whole file to sink (no sync/close). Fails on duplicate names or a size mismatch.
void write_safetensors(FileSink& sink, const std::vector<TensorData>& tensors,
                       const std::map<std::string, std::string>& metadata = {});

class SafetensorsFile {
 public:
  struct Tensor {
    std::string name;
    DType dtype = DType::F32;
    std::vector<int64_t> shape;
    size_t begin = 0, end = 0;  // byte range relative to the data section
    size_t numel = 0;
  };

  // Reads and validates the whole file; every violation is one covar::Error line naming the file
  // (and the tensor where there is one).
  static SafetensorsFile read(const std::filesystem::path& path);
  // The same on bytes already in memory; `name` is used in messages.
  static SafetensorsFile parse(std::vector<uint8_t> bytes, std::string name);

  const std::string& name() const { return name_; }
  // Sorted by name.
  const std::vector<Tensor>& tensors() const { return tensors_; }
  const Tensor* find(std::string_view name) const;
  const std::map<std::string, std::string>& metadata() const { return metadata_; }
  std::span<const uint8_t> bytes(const Tensor& t) const;
  // Converts any numeric dtype to float; out.size() must equal t.numel.
  void to_float(const Tensor& t, std::span<float> out) const;
  std::vector<float> to_float(const Tensor& t) const;
  std::vector<int64_t> to_int64(const Tensor& t) const;  // integer dtypes only
  size_t file_size() const { return bytes_.size(); }

 private:
  std::string name_;
  std::vector<uint8_t> bytes_;
  size_t data_start_ = 0;
  std::vector<Tensor> tensors_;
  std::map<std::string, std::string> metadata_;
};

std::string shape_str(const std::vector<int64_t>& shape);  // "[2, 3]"

float half_to_float(uint16_t h);
float bf16_to_float(uint16_t h);

}  // namespace covar
