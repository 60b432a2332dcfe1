#include "core/config_file.h"

#include <fmt/format.h>

#include <algorithm>
#include <filesystem>
#include <functional>
#include <map>
#include <set>
#include <sstream>
#include <string_view>

#include "core/error.h"

namespace covar {
namespace fs = std::filesystem;

namespace {

// Moves (never copies) nodes: toml++ keeps a node's source position only when it is moved, and
// error messages need it.
void merge_into(toml::table& dst, toml::table& src) {
  for (auto&& [k, v] : src) {
    toml::node* d = dst.get(k.str());
    if (d && d->is_table() && v.is_table())
      merge_into(*d->as_table(), *v.as_table());
    else
      dst.insert_or_assign(k, std::move(v));
  }
}

// toml++ 3.3 prints a key holding a tab, a line break or a single quote bare, so the config
// covar writes (config show, runs/NAME/config.toml) would not load again (found by fuzz/config).
// No covar key needs them: refused where they are read.
void check_keys(const toml::node& n, const fs::path& path) {
  if (const toml::table* t = n.as_table()) {
    for (auto&& [k, v] : *t) {
      if (k.str().find_first_of("\t\n'") != std::string_view::npos)
        throw Error(
            fmt::format("{}:{}:{}: a key holding a tab, a line break or a single quote is "
                        "not supported",
                        path.string(), k.source().begin.line, k.source().begin.column));
      check_keys(v, path);
    }
  } else if (const toml::array* a = n.as_array()) {
    for (const toml::node& e : *a) check_keys(e, path);
  }
}

toml::table load_chain(const fs::path& path, std::set<std::string>& seen) {
  std::error_code ec;
  const fs::path canon = fs::weakly_canonical(path, ec);
  // The error_code form: a name too long for the file system is an answer, not an exception
  // (std::filesystem_error escaped main(); found by fuzz/config).
  if (!fs::exists(path, ec))
    throw Error(
        fmt::format("{}: config file not found{}", path.string(), ec ? " (" + ec.message() + ")" : std::string()));
  if (!seen.insert(canon.string()).second)
    throw Error(fmt::format("{}: 'base' chain includes this file twice (a cycle)", path.string()));
  toml::table t;
  try {
    t = toml::parse_file(path.string());
  } catch (const toml::parse_error& e) {
    throw Error(
        fmt::format("{}:{}:{}: {}", path.string(), e.source().begin.line, e.source().begin.column, e.description()));
  }
  check_keys(t, path);
  if (const toml::node* b = t.get("base")) {
    const auto base = b->value<std::string>();
    if (!base)
      throw Error(fmt::format("{}:{}:{}: key 'base': expected a string (a path)", path.string(), b->source().begin.line,
                              b->source().begin.column));
    toml::table merged = load_chain(path.parent_path() / *base, seen);
    t.erase("base");
    merge_into(merged, t);
    return merged;
  }
  return t;
}

}  // namespace

namespace {

// text as a TOML basic string.
std::string toml_quoted(const std::string& text) {
  std::ostringstream s;
  s << toml::toml_formatter(toml::table{{"v", text}}, toml::format_flags::none);
  std::string q = s.str();  // v = "..."
  q = q.substr(q.find('=') + 2);
  while (!q.empty() && q.back() == '\n') q.pop_back();
  return q;
}

bool is_bare_key(std::string_view k) {
  return !k.empty() && std::all_of(k.begin(), k.end(), [](char c) {
    return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9') || c == '_' || c == '-';
  });
}

// put(table, key) sets the value at the leaf (once per selected [[stages]] entry).
using Put = std::function<void(toml::table&, const std::string&)>;

void set_in(toml::table& t, const std::vector<std::string>& parts, size_t i, const Put& put, const std::string& what) {
  const std::string& part = parts[i];
  if (part.empty()) throw Error(fmt::format("{}: empty key part", what));
  // A key this creates must be a bare key: toml++ 3.3 prints some others (a tab) unquoted,
  // which makes config.toml unreadable (found by fuzz/config). Every covar key is bare.
  if (!is_bare_key(part) && !t.contains(part))
    throw Error(fmt::format("{}: key '{}' is not a bare TOML key (letters, digits, '_', '-')", what, part));
  if (i + 1 == parts.size()) {
    put(t, part);
    return;
  }
  toml::node* n = t.get(part);
  if (n && n->is_array_of_tables()) {  // [[stages]]: the next part selects entries
    toml::array& arr = *n->as_array();
    const std::string& sel = parts[i + 1];
    if (i + 2 == parts.size())
      throw Error(fmt::format("{}: '{}' names an entry of [[{}]], not a key", what, sel, part));
    bool any = false;
    for (size_t k = 0; k < arr.size(); ++k) {
      toml::table& e = *arr.get(k)->as_table();
      const auto name = e["name"].value<std::string>();
      if (sel == "*" || sel == std::to_string(k) || (name && *name == sel)) {
        set_in(e, parts, i + 2, put, what);
        any = true;
      }
    }
    if (!any)
      throw Error(fmt::format("{}: no entry '{}' in [[{}]] (use a stage name, an index or *)", what, sel, part));
    return;
  }
  if (!n) {
    t.insert(part, toml::table{});
    n = t.get(part);
  }
  if (!n->is_table()) throw Error(fmt::format("{}: '{}' is not a table", what, part));
  set_in(*n->as_table(), parts, i + 1, put, what);
}
}  // namespace

std::vector<std::string> split_dotted_key(const std::string& key) {
  std::vector<std::string> parts;
  for (size_t start = 0;;) {
    const size_t dot = key.find('.', start);
    parts.push_back(key.substr(start, dot == std::string::npos ? std::string::npos : dot - start));
    if (dot == std::string::npos) return parts;
    start = dot + 1;
  }
}

void set_dotted_key(toml::table& root, const std::string& key, const toml::node& value, const std::string& what) {
  set_in(
      root, split_dotted_key(key), 0, [&](toml::table& t, const std::string& k) { t.insert_or_assign(k, value); },
      what);
}

namespace {
// Whether s is UTF-8 a TOML document can hold: no stray or missing continuation bytes, overlong
// forms, surrogates or code points past U+10FFFF.
bool is_valid_utf8(std::string_view s) {
  static constexpr uint32_t kMin[] = {0, 0x80, 0x800, 0x10000};
  for (size_t i = 0; i < s.size();) {
    const auto c = static_cast<unsigned char>(s[i]);
    size_t n = 0;  // continuation bytes
    uint32_t cp = 0;
    if (c < 0x80) {
      ++i;
      continue;
    } else if ((c >> 5) == 0x6) {
      n = 1, cp = c & 0x1F;
    } else if ((c >> 4) == 0xE) {
      n = 2, cp = c & 0x0F;
    } else if ((c >> 3) == 0x1E) {
      n = 3, cp = c & 0x07;
    } else {
      return false;
    }
    if (s.size() - i <= n) return false;
    for (size_t k = 1; k <= n; ++k) {
      const auto b = static_cast<unsigned char>(s[i + k]);
      if ((b & 0xC0) != 0x80) return false;
      cp = (cp << 6) | (b & 0x3F);
    }
    if (cp < kMin[n] || cp > 0x10FFFF || (cp >= 0xD800 && cp <= 0xDFFF)) return false;
    i += n + 1;
  }
  return true;
}
}  // namespace

void apply_override(toml::table& root, const std::string& a) {
  const size_t eq = a.find('=');
  if (eq == std::string::npos || eq == 0)
    throw Error(fmt::format("override '{}': expected key=value (e.g. train.steps=100)", a));
  // The key and a bare-word value are taken as they are, not parsed: text that is not UTF-8
  // would be written to config.toml as other characters (found by fuzz/config).
  if (!is_valid_utf8(a)) throw Error(fmt::format("override '{}': not valid UTF-8 text", a));
  const std::string key = a.substr(0, eq), text = a.substr(eq + 1);
  // Parsed afresh for every place it goes and moved there, so the node keeps its source
  // ("override"): errors and `config show --defaults` name the command line (a copy would not).
  auto put = [&](toml::table& t, const std::string& k) {
    toml::table parsed;
    try {
      parsed = toml::parse("v = " + text, std::string("override"));
    } catch (const toml::parse_error&) {
      // A bare word is a string: coupling=self
      parsed = toml::parse("v = " + toml_quoted(text), std::string("override"));
    }
    parsed.get("v")->visit([&](auto&& v) { t.insert_or_assign(k, std::move(v)); });
  };
  set_in(root, split_dotted_key(key), 0, put, fmt::format("override '{}'", a));
}

namespace {
// Tables and arrays nested deeper than this are refused: covar's own configs nest 4 deep, and what
// loads must print (`config show`, runs/NAME/config.toml) as TOML that loads again, which toml++
// bounds at 256 nested inline values (fuzz/regressions/config/).
constexpr int kMaxConfigDepth = 64;
void check_depth(const toml::node& n, int depth, std::string& key, const std::string& source) {
  if (depth > kMaxConfigDepth)
    throw Error(fmt::format("{}: '{}' nests tables or arrays more than {} deep", source,
                            key.size() > 80 ? key.substr(0, 80) + "..." : key, kMaxConfigDepth));
  if (const toml::table* t = n.as_table()) {
    for (const auto& [k, v] : *t) {
      const size_t len = key.size();
      key += (len ? "." : "") + std::string(k.str());
      check_depth(v, depth + 1, key, source);
      key.resize(len);
    }
  } else if (const toml::array* a = n.as_array()) {
    for (const toml::node& v : *a) check_depth(v, depth + 1, key, source);
  }
}
}  // namespace

toml::table load_config_file(const std::string& path, const std::vector<std::string>& overrides) {
  std::set<std::string> seen;
  toml::table t = load_chain(path, seen);
  for (const auto& o : overrides) apply_override(t, o);
  std::string key;
  check_depth(t, 0, key, path);
  return t;
}

namespace {
void flatten(const toml::node& n, const std::string& key, std::map<std::string, std::string>& out) {
  if (const toml::table* t = n.as_table()) {
    for (const auto& [k, v] : *t)
      flatten(v, key.empty() ? std::string(k.str()) : key + "." + std::string(k.str()), out);
  } else if (const toml::array* a = n.as_array(); a && !a->empty() && a->is_array_of_tables()) {
    for (size_t i = 0; i < a->size(); ++i) flatten(*a->get(i), fmt::format("{}[{}]", key, i), out);
  } else {
    std::ostringstream s;
    s << toml::toml_formatter(toml::table{{"v", n}}, toml::format_flags::none);
    std::string text = s.str();
    if (text.rfind("v = ", 0) == 0) text.erase(0, 4);
    out[key] = text;
  }
}
}  // namespace

std::map<std::string, std::string> flatten_config(const toml::table& t) {
  std::map<std::string, std::string> out;
  flatten(t, "", out);
  return out;
}

std::vector<std::string> differing_keys(const std::vector<std::map<std::string, std::string>>& configs) {
  std::set<std::string> all;
  for (const auto& c : configs)
    for (const auto& [k, v] : c) all.insert(k);
  std::vector<std::string> out;
  for (const auto& k : all) {
    const std::string* first = nullptr;  // a key absent from one config differs from any value
    bool differs = false;
    for (size_t i = 0; i < configs.size() && !differs; ++i) {
      const auto it = configs[i].find(k);
      const std::string* v = it == configs[i].end() ? nullptr : &it->second;
      if (i == 0)
        first = v;
      else
        differs = (v == nullptr) != (first == nullptr) || (v && *v != *first);
    }
    if (differs) out.push_back(k);
  }
  return out;
}

std::vector<std::string> config_differences(const toml::table& a, const toml::table& b,
                                            const std::vector<std::string>& ignore) {
  auto ignored = [&](const std::string& k) {
    for (const auto& p : ignore)
      if (k == p || (k.rfind(p, 0) == 0 && (k[p.size()] == '.' || p.back() == '.'))) return true;
    return false;
  };
  std::vector<std::string> out;
  for (const auto& k : differing_keys({flatten_config(a), flatten_config(b)}))
    if (!ignored(k)) out.push_back(k);
  return out;
}

std::string to_toml_string(const toml::table& t) {
  std::ostringstream s;
  // Basic strings ("..." with escapes) only: toml++ 3.3 writes a string holding a line break as
  // a one-line literal ('a<newline>b'), which no TOML parser reads back (found by fuzz/config).
  s << toml::toml_formatter(t, toml::format_flags::indentation);
  s << "\n";
  return s.str();
}

}  // namespace covar
