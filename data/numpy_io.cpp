#include "data/numpy_io.h"

#include <zip.h>

#include <algorithm>
#include <bit>
#include <cstring>
#include <filesystem>
#include <fstream>

#include "core/bytes.h"
#include "core/error.h"
#include "core/file_io.h"

namespace covar::data {

// ---------------------------------------------------------------------------------------------
// Files

Bytes read_file(const std::string& path) {
  if (!std::filesystem::exists(path)) fail("{}: no such file", path);
  std::ifstream f(path, std::ios::binary);
  if (!f) fail("{}: cannot open", path);
  return Bytes(std::istreambuf_iterator<char>(f), std::istreambuf_iterator<char>());
}

void write_file(const std::string& path, const Bytes& bytes) {
  write_file_atomic(path, std::string_view(reinterpret_cast<const char*>(bytes.data()), bytes.size()));
}

// ---------------------------------------------------------------------------------------------
// npy

int64_t NpyArray::numel() const {
  int64_t n = 1;
  for (int64_t d : shape) {
    COVAR_ASSERT(d >= 0 && !__builtin_mul_overflow(n, d, &n), "unchecked npy shape");
  }
  return n;
}

int64_t checked_numel(const std::vector<int64_t>& shape, const std::string& where) {
  if (shape.size() > kMaxNpyDims) fail("{}: {} dimensions (at most {} are read)", where, shape.size(), kMaxNpyDims);
  int64_t n = 1;
  for (int64_t d : shape) {
    if (d < 0) fail("{}: negative dimension {}", where, d);
    if (__builtin_mul_overflow(n, d, &n)) fail("{}: shape has more elements than fit in 64 bits", where);
  }
  return n;
}

uint64_t checked_mul(uint64_t a, uint64_t b, uint64_t limit, const std::string& where, const char* what) {
  uint64_t r = 0;
  if (__builtin_mul_overflow(a, b, &r)) fail("{}: {} of {} x {} does not fit in 64 bits", where, what, a, b);
  if (r > limit) fail("{}: {} of {} x {} exceeds the limit of {}", where, what, a, b, limit);
  return r;
}

int NpyArray::item_size() const {
  if (is_object() || descr.size() < 3) return 0;
  try {
    size_t used = 0;
    const int n = std::stoi(descr.substr(2), &used);
    if (used != descr.size() - 2 || n <= 0 || n > (1 << 20)) return 0;
    return descr[1] == 'U' ? 4 * n : n;  // numpy's 'U' counts UCS-4 characters
  } catch (...) {
    return 0;
  }
}

namespace {

// The header is a Python dict literal: {'descr': '<f4', 'fortran_order': False, 'shape': (3, 4), }
struct HeaderParser {
  const std::string& h;
  const std::string& where;
  size_t i = 0;
  void ws() {
    while (i < h.size() && (h[i] == ' ' || h[i] == '\n' || h[i] == '\t')) ++i;
  }
  [[noreturn]] void bad(const std::string& what) { fail("{}: malformed npy header ({}): {}", where, what, h); }
  void expect(char c) {
    ws();
    if (i >= h.size() || h[i] != c) bad(fmt::format("expected '{}'", c));
    ++i;
  }
  std::string str() {
    ws();
    if (i >= h.size() || (h[i] != '\'' && h[i] != '"')) bad("expected a string");
    const char q = h[i++];
    const size_t j = h.find(q, i);
    if (j == std::string::npos) bad("unterminated string");
    std::string s = h.substr(i, j - i);
    i = j + 1;
    return s;
  }
};

}  // namespace

NpyArray parse_npy(const Bytes& b, const std::string& where) {
  static const uint8_t magic[6] = {0x93, 'N', 'U', 'M', 'P', 'Y'};
  if (b.size() < 10 || std::memcmp(b.data(), magic, 6) != 0) fail("{}: not an npy array (bad magic)", where);
  const int major = b[6];
  size_t hlen = 0, off = 0;
  if (major == 1) {
    hlen = load_le<uint16_t>(&b[8]);
    off = 10;
  } else if (major == 2 || major == 3) {
    if (b.size() < 12) fail("{}: truncated npy header", where);
    hlen = load_le<uint32_t>(&b[8]);
    off = 12;
  } else {
    fail("{}: unsupported npy format version {}", where, major);
  }
  if (off + hlen > b.size()) fail("{}: truncated npy header", where);
  const std::string h(reinterpret_cast<const char*>(&b[off]), hlen);
  NpyArray a;
  HeaderParser p{h, where};
  p.expect('{');
  bool have_descr = false, have_shape = false;
  while (true) {
    p.ws();
    if (p.i < h.size() && h[p.i] == '}') break;
    const std::string key = p.str();
    p.expect(':');
    p.ws();
    if (key == "descr") {
      a.descr = p.str();
      have_descr = true;
    } else if (key == "fortran_order") {
      if (h.compare(p.i, 4, "True") == 0) {
        a.fortran_order = true;
        p.i += 4;
      } else if (h.compare(p.i, 5, "False") == 0) {
        p.i += 5;
      } else {
        p.bad("fortran_order");
      }
    } else if (key == "shape") {
      p.expect('(');
      while (true) {
        p.ws();
        if (p.i < h.size() && h[p.i] == ')') {
          ++p.i;
          break;
        }
        size_t used = 0;
        int64_t v = 0;
        try {
          v = std::stoll(h.substr(p.i), &used);
        } catch (...) {
          p.bad("shape");
        }
        if (v < 0) p.bad("negative dimension");
        if (a.shape.size() == kMaxNpyDims) p.bad("too many dimensions");
        a.shape.push_back(v);
        p.i += used;
        p.ws();
        if (p.i < h.size() && h[p.i] == ',') ++p.i;
      }
      have_shape = true;
    } else {
      p.bad("unknown key " + key);
    }
    p.ws();
    if (p.i < h.size() && h[p.i] == ',') ++p.i;
  }
  if (!have_descr || !have_shape) p.bad("missing descr or shape");
  if (a.fortran_order && a.shape.size() > 1) fail("{}: fortran-order arrays are not supported", where);
  const int64_t numel = checked_numel(a.shape, where);
  const size_t data_off = off + hlen;
  const size_t have = b.size() - data_off;
  size_t need = have;
  if (!a.is_object()) {
    if (a.descr.size() < 3 || (a.descr[0] != '<' && a.descr[0] != '|' && a.descr[0] != '='))
      fail("{}: unsupported dtype '{}' (little-endian numeric or object arrays only)", where, a.descr);
    if (a.item_size() == 0) fail("{}: unsupported dtype '{}'", where, a.descr);
    // Checked before copying: the data must be in the file.
    need =
        checked_mul(static_cast<uint64_t>(numel), static_cast<uint64_t>(a.item_size()), UINT64_MAX, where, "data size");
    if (have < need) fail("{}: truncated npy data: {} bytes, shape needs {}", where, have, need);
  }
  a.data.assign(b.begin() + static_cast<std::ptrdiff_t>(data_off),
                b.begin() + static_cast<std::ptrdiff_t>(data_off + need));
  return a;
}

NpyArray read_npy_file(const std::string& path) {
  return parse_npy(read_file(path), path);
}

Bytes make_npy(const NpyArray& a) {
  // numpy separates with ", ": "(3, 4)" and "(3,)".
  std::string pretty = "(";
  for (size_t i = 0; i < a.shape.size(); ++i) pretty += (i ? ", " : "") + std::to_string(a.shape[i]);
  pretty += a.shape.size() == 1 ? ",)" : ")";
  std::string h = fmt::format("{{'descr': '{}', 'fortran_order': False, 'shape': {}, }}", a.descr, pretty);
  // Pad with spaces so the data starts at a multiple of 64, newline-terminated (numpy >= 1.x).
  const size_t total = 10 + h.size() + 1;
  h += std::string((64 - total % 64) % 64, ' ') + "\n";
  Bytes out = {0x93, 'N', 'U', 'M', 'P', 'Y', 1, 0};
  append_le<uint16_t>(out, static_cast<uint16_t>(h.size()));
  out.insert(out.end(), h.begin(), h.end());
  out.insert(out.end(), a.data.begin(), a.data.end());
  return out;
}

std::vector<double> npy_to_double(const NpyArray& a, const std::string& where) {
  const int64_t n = checked_numel(a.shape, where);
  const char kind = a.descr.size() >= 2 ? a.descr[1] : '?';
  const int size = a.item_size();
  if (size == 0) fail("{}: expected a numeric array, got dtype '{}'", where, a.descr);
  if (a.data.size() / static_cast<size_t>(size) < static_cast<uint64_t>(n))
    fail("{}: {} bytes of data, shape needs {} elements of {} bytes", where, a.data.size(), n, size);
  std::vector<double> out(n);
  const uint8_t* p = a.data.data();
  for (int64_t k = 0; k < n; ++k, p += size) {
    double v = 0;
    if (kind == 'f' && size == 4)
      v = load_le<float>(p);
    else if (kind == 'f' && size == 8)
      v = load_le<double>(p);
    else if (kind == 'i' && size == 1)
      v = load_le<int8_t>(p);
    else if (kind == 'i' && size == 2)
      v = load_le<int16_t>(p);
    else if (kind == 'i' && size == 4)
      v = load_le<int32_t>(p);
    else if (kind == 'i' && size == 8)
      v = static_cast<double>(load_le<int64_t>(p));
    else if ((kind == 'u' || kind == 'b') && size == 1)
      v = *p;
    else if (kind == 'u' && size == 2)
      v = load_le<uint16_t>(p);
    else if (kind == 'u' && size == 4)
      v = load_le<uint32_t>(p);
    else if (kind == 'u' && size == 8)
      v = static_cast<double>(load_le<uint64_t>(p));
    else
      fail("{}: expected a numeric array, got dtype '{}'", where, a.descr);
    out[k] = v;
  }
  return out;
}

// ---------------------------------------------------------------------------------------------
// zip, on libzip (docs/datasets.md, "Reading .npz"): libzip parses the directories, zip64
// and the local headers (ZIP_CHECKCONS: each must agree with the central directory), inflates
// and checks each member's CRC. covar adds its limits on top: only numpy's methods (stored,
// deflate), a member's declared size and the archive's total bounded before anything is read,
// and a member read into a buffer that grows with what actually comes out, never past its
// declared size, so a small file that claims gigabytes costs only what it decompresses to.

namespace {
struct ZipArchive {
  zip_t* za = nullptr;
  ~ZipArchive() {
    if (za) zip_discard(za);
  }
};
struct ZipMember {
  zip_file_t* zf = nullptr;
  ~ZipMember() {
    if (zf) zip_fclose(zf);
  }
};
}  // namespace

std::map<std::string, Bytes> read_zip(const std::string& path) {
  return parse_zip(read_file(path), path);
}

std::map<std::string, Bytes> parse_zip(const Bytes& b, const std::string& path) {
  zip_error_t err;
  zip_error_init(&err);
  zip_source_t* src = zip_source_buffer_create(b.data(), b.size(), 0, &err);
  ZipArchive a;
  if (src) a.za = zip_open_from_source(src, ZIP_RDONLY | ZIP_CHECKCONS, &err);
  if (!a.za) {
    if (src) zip_source_free(src);
    const std::string why = zip_error_strerror(&err);
    zip_error_fini(&err);
    fail("{}: key '/': not a zip archive, or a corrupt one ({})", path, why);
  }
  std::map<std::string, Bytes> out;
  uint64_t total = 0;
  const zip_int64_t entries = zip_get_num_entries(a.za, 0);
  for (zip_int64_t i = 0; i < entries; ++i) {
    zip_stat_t st;
    zip_stat_init(&st);
    if (zip_stat_index(a.za, zip_uint64_t(i), 0, &st) != 0 || !(st.valid & ZIP_STAT_NAME) ||
        !(st.valid & ZIP_STAT_SIZE) || !(st.valid & ZIP_STAT_COMP_METHOD))
      fail("{}: key '/': corrupt zip central directory (entry {})", path, i);
    const std::string name = st.name;
    const std::string where = fmt::format("{}: key '{}'", path, name);
    if (st.comp_method != ZIP_CM_STORE && st.comp_method != ZIP_CM_DEFLATE)
      fail("{}: unsupported zip compression method {}", where, st.comp_method);
    if (st.size > kMaxZipMemberBytes)
      fail("{}: declared size {} bytes exceeds the limit of {}", where, st.size, kMaxZipMemberBytes);
    total += st.size;
    if (total > kMaxZipTotalBytes)
      fail("{}: the archive's members exceed the limit of {} bytes in all", where, kMaxZipTotalBytes);
    ZipMember m;
    m.zf = zip_fopen_index(a.za, zip_uint64_t(i), 0);
    if (!m.zf) fail("{}: {}", where, zip_strerror(a.za));
    const size_t cap = size_t(st.size) + 1;  // one byte of slack to see data that runs past the size
    Bytes content(std::min<size_t>(cap, size_t{1} << 20));
    size_t produced = 0;
    for (;;) {
      if (produced == content.size()) {
        if (content.size() == cap) break;
        content.resize(std::min(cap, 2 * content.size()));
      }
      const zip_int64_t got = zip_fread(m.zf, content.data() + produced, content.size() - produced);
      if (got < 0) fail("{}: corrupt member: {}", where, zip_file_strerror(m.zf));
      if (got == 0) break;
      produced += size_t(got);
    }
    if (produced > st.size) fail("{}: corrupt data: more than the declared {} bytes", where, st.size);
    if (produced != st.size) fail("{}: corrupt data: {} bytes, the archive declares {}", where, produced, st.size);
    content.resize(produced);
    out[name] = std::move(content);
  }
  return out;
}

std::map<std::string, NpyArray> read_npz(const std::string& path) {
  return parse_npz(read_file(path), path);
}

std::map<std::string, NpyArray> parse_npz(const Bytes& zip, const std::string& path) {
  std::map<std::string, NpyArray> out;
  for (auto& [name, bytes] : parse_zip(zip, path)) {
    std::string key = name;
    if (key.size() > 4 && key.ends_with(".npy")) key.resize(key.size() - 4);
    out[key] = parse_npy(bytes, fmt::format("{}: key '{}'", path, key));
  }
  return out;
}

// ---------------------------------------------------------------------------------------------
// pickle

PyRef PyObj::get(const std::string& key) const {
  if (kind != Kind::kDict) return nullptr;
  for (const auto& [k, v] : dict)
    if (k && k->kind == Kind::kStr && k->s == key) return v;
  return nullptr;
}

const char* PyObj::kind_name() const {
  switch (kind) {
    case Kind::kNone:
      return "None";
    case Kind::kBool:
      return "bool";
    case Kind::kInt:
      return "int";
    case Kind::kFloat:
      return "float";
    case Kind::kStr:
      return "str";
    case Kind::kBytes:
      return "bytes";
    case Kind::kList:
      return "list";
    case Kind::kTuple:
      return "tuple";
    case Kind::kDict:
      return "dict";
    case Kind::kNdArray:
      return "ndarray";
    case Kind::kDtype:
      return "dtype";
    case Kind::kGlobal:
      return "global";
    case Kind::kObject:
      return "object";
  }
  return "?";
}

namespace {
PyRef make(PyObj::Kind k) {
  auto p = std::make_shared<PyObj>();
  p->kind = k;
  return p;
}
}  // namespace

PyRef py_none() {
  return make(PyObj::Kind::kNone);
}
PyRef py_int(int64_t v) {
  auto p = make(PyObj::Kind::kInt);
  p->i = v;
  return p;
}
PyRef py_float(double v) {
  auto p = make(PyObj::Kind::kFloat);
  p->f = v;
  return p;
}
PyRef py_str(std::string v) {
  auto p = make(PyObj::Kind::kStr);
  p->s = std::move(v);
  return p;
}
PyRef py_list(std::vector<PyRef> v) {
  auto p = make(PyObj::Kind::kList);
  p->items = std::move(v);
  return p;
}
PyRef py_tuple(std::vector<PyRef> v) {
  auto p = make(PyObj::Kind::kTuple);
  p->items = std::move(v);
  return p;
}
PyRef py_dict(std::vector<std::pair<PyRef, PyRef>> v) {
  auto p = make(PyObj::Kind::kDict);
  p->dict = std::move(v);
  return p;
}
PyRef py_ndarray(NpyArray a) {
  auto p = make(PyObj::Kind::kNdArray);
  p->array = std::move(a);
  return p;
}
PyRef py_object_array0(PyRef item) {
  auto p = make(PyObj::Kind::kNdArray);
  p->array.descr = "|O";
  p->items = {std::move(item)};
  return p;
}

namespace {

bool is_global(const PyRef& o, const char* a, const char* b = nullptr) {
  return o && o->kind == PyObj::Kind::kGlobal && (o->s == a || (b && o->s == b));
}

class Unpickler {
 public:
  Unpickler(const Bytes& b, const std::string& where) : b_(b), where_(where) {}

  PyRef run() {
    while (true) {
      const uint8_t op = byte();
      switch (op) {
        case 0x80:
          byte();
          break;  // PROTO
        case 0x95:
          take(8);
          break;  // FRAME
        case '.':
          return pop();  // STOP
        case '(':
          marks_.push_back(stack_.size());
          break;
        case '0':
          pop();
          break;
        case '1':
          pop_mark();
          break;
        case '2':
          push(top());
          break;
        case 'N':
          push(py_none());
          break;
        case 0x88:
          push_bool(true);
          break;
        case 0x89:
          push_bool(false);
          break;
        case 'J':
          push(py_int(load_le<int32_t>(take(4))));
          break;
        case 'K':
          push(py_int(byte()));
          break;
        case 'M':
          push(py_int(load_le<uint16_t>(take(2))));
          break;
        case 0x8a:
          push(py_int(long_bytes(byte())));
          break;
        case 0x8b:
          push(py_int(long_bytes(load_le<uint32_t>(take(4)))));
          break;
        case 'I': {
          const std::string l = line();
          if (l == "01" || l == "00")
            push_bool(l == "01");
          else
            push(py_int(parse_int(l)));
          break;
        }
        case 'L': {
          std::string l = line();
          if (!l.empty() && l.back() == 'L') l.pop_back();
          push(py_int(parse_int(l)));
          break;
        }
        case 'F':
          push(py_float(parse_float(line())));
          break;
        case 'G': {
          uint64_t v = 0;
          const uint8_t* p = take(8);
          for (int k = 0; k < 8; ++k) v = (v << 8) | p[k];
          push(py_float(std::bit_cast<double>(v)));
          break;
        }
        case 'X':
          push(py_str(chars(load_le<uint32_t>(take(4)))));
          break;
        case 0x8c:
          push(py_str(chars(byte())));
          break;
        case 0x8d:
          push(py_str(chars(load_le<uint64_t>(take(8)))));
          break;
        case 'V':
          push(py_str(line()));
          break;
        case 'B':
          push_bytes(chars(load_le<uint32_t>(take(4))));
          break;
        case 'C':
          push_bytes(chars(byte()));
          break;
        case 0x8e:
          push_bytes(chars(load_le<uint64_t>(take(8))));
          break;
        case 0x96:
          push_bytes(chars(load_le<uint64_t>(take(8))));
          break;  // BYTEARRAY8
        case 'T':
          push_bytes(chars(load_le<uint32_t>(take(4))));
          break;  // BINSTRING (py2 str)
        case 'U':
          push_bytes(chars(byte()));
          break;
        case ']':
          push(py_list({}));
          break;
        case ')':
          push(py_tuple({}));
          break;
        case '}':
          push(py_dict({}));
          break;
        case 0x8f:
          push(py_list({}));
          break;  // EMPTY_SET, as a list
        case 'l':
          push(holding(py_list({}), pop_mark()));
          break;
        case 't':
          push(holding(py_tuple({}), pop_mark()));
          break;
        case 0x91:
          push(holding(py_list({}), pop_mark()));
          break;  // FROZENSET
        case 0x85: {
          auto a = pop();
          push(holding(py_tuple({}), {a}));
          break;
        }
        case 0x86: {
          auto b2 = pop(), a = pop();
          push(holding(py_tuple({}), {a, b2}));
          break;
        }
        case 0x87: {
          auto c = pop(), b2 = pop(), a = pop();
          push(holding(py_tuple({}), {a, b2, c}));
          break;
        }
        case 'a': {
          auto v = pop();
          const PyRef dst = container(top(), PyObj::Kind::kList);
          adopt(*dst, v);
          dst->items.push_back(v);
          break;
        }
        case 'e':
        case 0x90: {  // APPENDS, ADDITEMS
          auto items = pop_mark();
          const PyRef dst = container(top(), PyObj::Kind::kList);
          for (const PyRef& i : items) adopt(*dst, i);
          dst->items.insert(dst->items.end(), items.begin(), items.end());
          break;
        }
        case 'd': {
          auto items = pop_mark();
          auto d = py_dict({});
          for (size_t k = 0; k + 1 < items.size(); k += 2) {
            adopt(*d, items[k]);
            adopt(*d, items[k + 1]);
            d->dict.emplace_back(items[k], items[k + 1]);
          }
          push(d);
          break;
        }
        case 's': {
          auto v = pop(), k = pop();
          const PyRef d = container(top(), PyObj::Kind::kDict);
          adopt(*d, k);
          adopt(*d, v);
          d->dict.emplace_back(k, v);
          break;
        }
        case 'u': {
          auto items = pop_mark();
          auto d = container(top(), PyObj::Kind::kDict);
          if (items.size() % 2) bad("odd SETITEMS");
          for (size_t k = 0; k < items.size(); k += 2) {
            adopt(*d, items[k]);
            adopt(*d, items[k + 1]);
            d->dict.emplace_back(items[k], items[k + 1]);
          }
          break;
        }
        case 'c': {
          const std::string mod = line(), name = line();
          push_global(mod, name);
          break;
        }
        case 0x93: {
          auto name = pop(), mod = pop();
          if (name->kind != PyObj::Kind::kStr || mod->kind != PyObj::Kind::kStr) bad("STACK_GLOBAL args");
          push_global(mod->s, name->s);
          break;
        }
        case 'R': {
          auto args = pop(), fn = pop();
          push(reduce(fn, args));
          break;
        }
        case 0x81: {  // NEWOBJ
          auto args = pop(), cls = pop();
          push(reduce(cls, args));
          break;
        }
        case 0x92: {  // NEWOBJ_EX
          pop();
          auto args = pop(), cls = pop();
          push(reduce(cls, args));
          break;
        }
        case 'b': {
          auto state = pop();
          build(top(), state);
          break;
        }
        case 'p':
          memo_[parse_int(line())] = top();
          break;
        case 'q':
          memo_[byte()] = top();
          break;
        case 'r':
          memo_[load_le<uint32_t>(take(4))] = top();
          break;
        case 0x94:
          memo_[memo_.size()] = top();
          break;
        case 'g':
          push(memo(parse_int(line())));
          break;
        case 'h':
          push(memo(byte()));
          break;
        case 'j':
          push(memo(load_le<uint32_t>(take(4))));
          break;
        default:
          bad(fmt::format("unsupported pickle opcode 0x{:02x} at byte {}", op, pos_ - 1));
      }
    }
  }

 private:
  [[noreturn]] void bad(const std::string& what) { fail("{}: bad pickle: {}", where_, what); }
  uint8_t byte() { return *take(1); }
  const uint8_t* take(uint64_t n) {
    if (n > b_.size() - pos_) bad("truncated stream");  // pos_ + n could wrap (BINBYTES8)
    const uint8_t* p = &b_[pos_];
    pos_ += n;
    return p;
  }
  std::string chars(uint64_t n) {
    const uint8_t* p = take(n);
    return std::string(reinterpret_cast<const char*>(p), n);
  }
  std::string line() {
    const size_t start = pos_;
    while (pos_ < b_.size() && b_[pos_] != '\n') ++pos_;
    if (pos_ >= b_.size()) bad("truncated stream");
    std::string s(reinterpret_cast<const char*>(&b_[start]), pos_ - start);
    ++pos_;
    return s;
  }
  double parse_float(const std::string& s) {
    try {
      return std::stod(s);
    } catch (...) {
      bad("bad float literal");
    }
  }
  int64_t parse_int(const std::string& s) {
    try {
      return std::stoll(s);
    } catch (...) {
      bad("bad integer literal");
    }
  }
  int64_t long_bytes(uint64_t n) {
    if (n > 8) bad("integer wider than 64 bits");
    const uint8_t* p = take(n);
    uint64_t v = 0;
    for (uint64_t k = 0; k < n; ++k) v |= static_cast<uint64_t>(p[k]) << (8 * k);
    if (n > 0 && n < 8 && (p[n - 1] & 0x80)) v |= ~uint64_t{0} << (8 * n);
    return static_cast<int64_t>(v);
  }
  void push(PyRef o) { stack_.push_back(std::move(o)); }
  void push_bool(bool v) {
    auto p = make(PyObj::Kind::kBool);
    p->b = v;
    push(p);
  }
  void push_bytes(std::string s) {
    auto p = make(PyObj::Kind::kBytes);
    p->s = std::move(s);
    push(p);
  }
  void push_global(const std::string& mod, const std::string& name) {
    auto p = make(PyObj::Kind::kGlobal);
    p->s = mod + "." + name;
    push(p);
  }
  PyRef pop() {
    if (stack_.empty() || (!marks_.empty() && stack_.size() <= marks_.back())) bad("stack underflow");
    PyRef o = stack_.back();
    stack_.pop_back();
    return o;
  }
  PyRef top() {
    if (stack_.empty()) bad("stack underflow");
    return stack_.back();
  }
  std::vector<PyRef> pop_mark() {
    if (marks_.empty()) bad("no MARK");
    const size_t m = marks_.back();
    marks_.pop_back();
    std::vector<PyRef> items(stack_.begin() + static_cast<std::ptrdiff_t>(m), stack_.end());
    stack_.resize(m);
    return items;
  }
  PyRef memo(uint64_t k) {
    auto it = memo_.find(k);
    if (it == memo_.end()) bad("memo key missing");
    return it->second;
  }
  // Nesting. Containers are built bottom-up, and CPython's pickler fills each one before its
  // parent takes it, so a container's height (levels below it) is final once it is inside
  // another, and one that is inside another is never modified again. Refusing such a
  // modification and self-insertion rules out cycles (which shared_ptr would leak), and the
  // height bound keeps the recursive destruction of the result shallow.
  void adopt(PyObj& parent, const PyRef& kid) {
    if (parent.contained)
      bad("a container is modified after it was put into another (recursive structures are "
          "not supported)");
    if (kid.get() == &parent) bad("a container holds itself (recursive structures are not supported)");
    kid->contained = true;
    parent.height = std::max(parent.height, kid->height + 1);
    if (parent.height > kMaxPickleDepth) bad(fmt::format("containers nested deeper than {} levels", kMaxPickleDepth));
  }
  PyRef holding(PyRef c, std::vector<PyRef> items) {
    for (const PyRef& i : items) adopt(*c, i);
    c->items = std::move(items);
    return c;
  }

  PyRef container(const PyRef& o, PyObj::Kind k) {
    if (o->kind != k && !(k == PyObj::Kind::kList && o->kind == PyObj::Kind::kObject))
      bad(fmt::format("expected a {} on the stack, got {}", k == PyObj::Kind::kList ? "list" : "dict", o->kind_name()));
    return o;
  }

  PyRef reduce(const PyRef& fn, const PyRef& args) {
    const auto& a = args->items;
    if (is_global(fn, "numpy.core.multiarray._reconstruct", "numpy._core.multiarray._reconstruct")) {
      return make(PyObj::Kind::kNdArray);
    }
    if (is_global(fn, "numpy.dtype")) {
      if (a.empty() || a[0]->kind != PyObj::Kind::kStr) bad("dtype without a name");
      auto d = make(PyObj::Kind::kDtype);
      d->s = a[0]->s;
      d->array.descr = "<";  // byte order from BUILD; default little-endian
      return d;
    }
    if (is_global(fn, "_codecs.encode")) {  // protocol 2 bytes: encode(str, 'latin1')
      if (a.empty() || a[0]->kind != PyObj::Kind::kStr) bad("_codecs.encode args");
      std::string out;
      const std::string& s = a[0]->s;
      for (size_t k = 0; k < s.size(); ++k) {  // UTF-8 code points < 256 back to latin-1 bytes
        const unsigned char c = s[k];
        if (c < 0x80)
          out += static_cast<char>(c);
        else if ((c & 0xE0) == 0xC0 && k + 1 < s.size()) {
          out += static_cast<char>(((c & 0x1F) << 6) | (s[k + 1] & 0x3F));
          ++k;
        } else
          bad("non-latin-1 bytes");
      }
      auto p = make(PyObj::Kind::kBytes);
      p->s = out;
      return p;
    }
    if (is_global(fn, "numpy.core.multiarray.scalar", "numpy._core.multiarray.scalar")) {
      if (a.size() < 2 || a[0]->kind != PyObj::Kind::kDtype || a[0]->s.empty() || a[1]->kind != PyObj::Kind::kBytes)
        bad("numpy scalar args");
      NpyArray arr;
      arr.descr = "<" + a[0]->s;
      const std::string& raw = a[1]->s;
      arr.data.assign(raw.begin(), raw.end());
      if (arr.item_size() == 0 || static_cast<size_t>(arr.item_size()) != arr.data.size()) bad("numpy scalar size");
      const double v = npy_to_double(arr, where_)[0];
      if (a[0]->s[0] == 'f') return py_float(v);
      return py_int(static_cast<int64_t>(v));
    }
    auto o = make(PyObj::Kind::kObject);
    o->s = fn->kind == PyObj::Kind::kGlobal ? fn->s : "?";
    return holding(o, a);
  }

  void build(const PyRef& obj, const PyRef& state) {
    if (obj->kind == PyObj::Kind::kDtype) {
      if (state->kind == PyObj::Kind::kTuple && state->items.size() > 1 && state->items[1]->kind == PyObj::Kind::kStr)
        obj->array.descr = state->items[1]->s;
      return;
    }
    if (obj->kind == PyObj::Kind::kNdArray) {
      // (version, shape, dtype, is_fortran, data)
      const auto& st = state->items;
      if (state->kind != PyObj::Kind::kTuple || st.size() < 5) bad("ndarray state");
      if (obj->contained || !obj->array.shape.empty() || !obj->items.empty() || !obj->array.data.empty())
        bad("ndarray state set twice");
      if (st[1]->kind != PyObj::Kind::kTuple && st[1]->kind != PyObj::Kind::kList) bad("ndarray shape");
      for (const PyRef& d : st[1]->items) {
        if (d->kind != PyObj::Kind::kInt) bad("ndarray shape");
        obj->array.shape.push_back(d->i);
      }
      const std::string what = where_ + ": bad pickle: ndarray";
      const int64_t numel = checked_numel(obj->array.shape, what);
      if (st[2]->kind != PyObj::Kind::kDtype) bad("ndarray dtype");
      const std::string& name = st[2]->s;  // "f4", "O8", "i8", "U5", ...
      std::string order = st[2]->array.descr;
      if (order == "=") order = "<";
      if (st[3]->kind == PyObj::Kind::kBool && st[3]->b && obj->array.shape.size() > 1) bad("fortran-order ndarray");
      if (!name.empty() && name[0] == 'O') {
        obj->array.descr = "|O";
        if (st[4]->kind != PyObj::Kind::kList) bad("object ndarray without a list");
        if (st[4]->items.size() != static_cast<uint64_t>(numel))
          bad(fmt::format("object ndarray of {} elements holds {} items", numel, st[4]->items.size()));
        holding(obj, st[4]->items);
      } else {
        obj->array.descr = (order == "|" ? "|" : order) + name;
        if (st[4]->kind != PyObj::Kind::kBytes) bad("numeric ndarray without raw bytes");
        if (order == ">") bad("big-endian ndarray");
        const int size = obj->array.item_size();
        if (size == 0) bad(fmt::format("ndarray of unsupported dtype '{}'", name));
        const uint64_t need =
            checked_mul(static_cast<uint64_t>(numel), static_cast<uint64_t>(size), UINT64_MAX, what, "data size");
        if (st[4]->s.size() != need)
          bad(fmt::format("ndarray data is {} bytes, its shape and dtype '{}' need {}", st[4]->s.size(), name, need));
        obj->array.data.assign(st[4]->s.begin(), st[4]->s.end());
      }
      return;
    }
    // Other objects keep their state for inspection.
    auto key = py_str("__state__");
    adopt(*obj, key);
    adopt(*obj, state);
    obj->dict.emplace_back(key, state);
  }

  const Bytes& b_;
  const std::string& where_;
  size_t pos_ = 0;
  std::vector<PyRef> stack_;
  std::vector<size_t> marks_;
  std::map<uint64_t, PyRef> memo_;
};

}  // namespace

PyRef unpickle(const Bytes& stream, const std::string& where) {
  return Unpickler(stream, where).run();
}

PyRef read_npy_object(const std::string& path) {
  const NpyArray a = read_npy_file(path);
  if (!a.is_object()) fail("{}: expected a pickled object array, got dtype '{}'", path, a.descr);
  if (a.numel() != 1) fail("{}: expected a single pickled object (shape ()), got {} elements", path, a.numel());
  const PyRef o = unpickle(a.data, path);
  if (o->kind == PyObj::Kind::kNdArray && o->array.is_object()) {
    if (o->items.size() != 1) fail("{}: bad pickle: object array holds {} items, expected 1", path, o->items.size());
    return o->items[0];
  }
  return o;
}

}  // namespace covar::data
