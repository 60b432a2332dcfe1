// Minimal readers and writers for the numpy files CALVIN ships (docs/datasets.md):
//  - .npy (format 1.0-3.0, little-endian numeric dtypes and pickled object arrays),
//  - .npz (a zip archive of .npy members; stored or deflated, zip64 extras as numpy writes),
//  - the subset of Python pickle that np.save uses for an object array holding dicts, lists,
//    tuples, strings, numbers and nested numeric ndarrays.
// Every error names the file (and member/key) in one line. The writers exist for test fixtures.
// The files are untrusted (downloaded): every size read from one is overflow-checked and bounded
// before anything is allocated (docs/datasets.md, "Limits on untrusted input").
#pragma once

#include <cstdint>
#include <map>
#include <memory>
#include <string>
#include <utility>
#include <vector>

namespace covar::data {

using Bytes = std::vector<uint8_t>;

// Limits on untrusted input.
inline constexpr uint64_t kMaxZipMemberBytes = uint64_t{1} << 32;  // one member, decompressed
inline constexpr uint64_t kMaxZipTotalBytes = uint64_t{1} << 32;   // all members of one archive
inline constexpr size_t kMaxNpyDims = 32;                          // numpy's own limit is 64
inline constexpr int kMaxPickleDepth = 1000;                       // nested containers

// The element count of shape; fails naming where on a negative dimension, too many dimensions
// or a product that does not fit in 63 bits.
int64_t checked_numel(const std::vector<int64_t>& shape, const std::string& where);
// a * b, failing naming where when it exceeds limit (or 64 bits).
uint64_t checked_mul(uint64_t a, uint64_t b, uint64_t limit, const std::string& where, const char* what);

struct NpyArray {
  std::string descr;           // numpy dtype string: "<f4", "<f8", "|u1", "<i8", "|O", ...
  std::vector<int64_t> shape;  // () for a scalar
  bool fortran_order = false;
  Bytes data;  // raw little-endian elements (object arrays: the pickle stream)

  int64_t numel() const;  // shapes from files are checked (checked_numel) when parsed
  bool is_object() const { return descr == "|O" || descr == "O"; }
  // Element size from descr (0 for object arrays).
  int item_size() const;
};

// where: what to name in messages ("dir/episode_0000001.npz: key 'actions'").
NpyArray parse_npy(const Bytes& bytes, const std::string& where);
NpyArray read_npy_file(const std::string& path);
Bytes make_npy(const NpyArray& a);
void write_file(const std::string& path, const Bytes& bytes);
Bytes read_file(const std::string& path);

// Numeric arrays converted to double (any float, int, uint or bool dtype); fails on others.
std::vector<double> npy_to_double(const NpyArray& a, const std::string& where);

// ---- zip (.npz)

// Member name -> contents, every member decompressed and CRC-checked.
std::map<std::string, Bytes> read_zip(const std::string& path);
// The same on an archive already in memory; messages name `path`.
std::map<std::string, Bytes> parse_zip(const Bytes& zip, const std::string& path);

// An .npz as a map of arrays ("actions" for member "actions.npy").
std::map<std::string, NpyArray> read_npz(const std::string& path);
std::map<std::string, NpyArray> parse_npz(const Bytes& zip, const std::string& path);

// ---- pickle subset

struct PyObj;
using PyRef = std::shared_ptr<PyObj>;

struct PyObj {
  enum class Kind {
    kNone,
    kBool,
    kInt,
    kFloat,
    kStr,
    kBytes,
    kList,
    kTuple,
    kDict,
    kNdArray,
    kDtype,
    kGlobal,
    kObject
  };
  Kind kind = Kind::kNone;
  bool b = false;
  int64_t i = 0;
  double f = 0;
  std::string s;                              // str / bytes / dtype name / global "module.name"
  std::vector<PyRef> items;                   // list, tuple
  std::vector<std::pair<PyRef, PyRef>> dict;  // dict, in insertion order
  NpyArray array;                             // ndarray (numeric: raw data; object: items)
  // unpickle's bookkeeping: containers nested below this one, and whether it is inside another.
  int height = 0;
  bool contained = false;

  // Dict lookup by string key (null when absent or not a dict).
  PyRef get(const std::string& key) const;
  const char* kind_name() const;
};

PyRef py_none();
PyRef py_int(int64_t v);
PyRef py_float(double v);
PyRef py_str(std::string v);
PyRef py_list(std::vector<PyRef> v);
PyRef py_tuple(std::vector<PyRef> v);
PyRef py_dict(std::vector<std::pair<PyRef, PyRef>> v);
PyRef py_ndarray(NpyArray a);        // numeric ndarray
PyRef py_object_array0(PyRef item);  // 0-d object array holding item (what np.save(dict) makes)

// Runs the pickle stream; fails naming where on an unsupported opcode or a malformed stream.
PyRef unpickle(const Bytes& stream, const std::string& where);

// np.load(path, allow_pickle=True).item() for a 0-d object array file.
PyRef read_npy_object(const std::string& path);

}  // namespace covar::data
