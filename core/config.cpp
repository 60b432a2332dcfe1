#include "core/config.h"

#include <fmt/format.h>
#include <fmt/ranges.h>

#include <algorithm>
#include <cctype>
#include <cmath>
#include <limits>
#include <type_traits>

#include "core/config_file.h"
#include "core/error.h"

namespace covar {

ConfigNode::ConfigNode(const toml::table* table, std::string path, std::string file)
    : table_(table), path_(std::move(path)), file_(std::move(file)) {}

bool ConfigNode::has(std::string_view key) const {
  return node(key) != nullptr;
}

const toml::node* ConfigNode::node(std::string_view key) const {
  return table_ ? table_->get(key) : nullptr;
}

std::string ConfigNode::full(std::string_view key) const {
  if (path_.empty()) return std::string(key);
  if (key.empty()) return path_;
  return path_ + "." + std::string(key);
}

std::string ConfigNode::where(std::string_view key) const {
  const toml::node* n = key.empty() ? static_cast<const toml::node*>(table_) : node(key);
  // A node keeps its own source: a base file's or an override's, not the top file's.
  std::string loc = n && n->source().path ? *n->source().path : file_;
  if (n && n->source().begin.line > 0 && loc != "override")
    loc += fmt::format(":{}:{}", n->source().begin.line, n->source().begin.column);
  if (key.empty() && path_.empty()) return loc + ": ";
  return fmt::format("{}: key '{}': ", loc, full(key));
}

void ConfigNode::fail(std::string_view key, const std::string& message) const {
  throw Error(where(key) + message);
}

namespace {

const char* type_name(const toml::node& n) {
  switch (n.type()) {
    case toml::node_type::string:
      return "a string";
    case toml::node_type::integer:
      return "an integer";
    case toml::node_type::floating_point:
      return "a float";
    case toml::node_type::boolean:
      return "a boolean";
    case toml::node_type::array:
      return "an array";
    case toml::node_type::table:
      return "a table";
    default:
      return "a date or time";
  }
}

template <class T>
struct Reader;

template <>
struct Reader<bool> {
  static constexpr const char* kWant = "a boolean";
  static bool get(const toml::node& n, bool& out) {
    if (auto v = n.value_exact<bool>()) return out = *v, true;
    return false;
  }
};
template <>
struct Reader<std::string> {
  static constexpr const char* kWant = "a string";
  static bool get(const toml::node& n, std::string& out) {
    if (auto v = n.value_exact<std::string>()) return out = *v, true;
    return false;
  }
};
template <class I>
struct IntReader {
  static constexpr const char* kWant = "an integer";
  static bool get(const toml::node& n, I& out) {
    auto v = n.value_exact<int64_t>();
    if (!v) return false;
    if (*v < static_cast<int64_t>(std::numeric_limits<I>::min()) ||
        (*v > 0 && static_cast<uint64_t>(*v) > static_cast<uint64_t>(std::numeric_limits<I>::max())))
      return false;
    out = static_cast<I>(*v);
    return true;
  }
};
template <>
struct Reader<int> : IntReader<int> {};
template <>
struct Reader<int64_t> : IntReader<int64_t> {};
template <>
struct Reader<uint64_t> : IntReader<uint64_t> {};
template <class F>
struct FloatReader {
  static constexpr const char* kWant = "a number";
  static bool get(const toml::node& n, F& out) {
    if (auto v = n.value_exact<double>()) return out = static_cast<F>(*v), true;
    if (auto v = n.value_exact<int64_t>()) return out = static_cast<F>(*v), true;
    return false;
  }
};
template <>
struct Reader<double> : FloatReader<double> {};
template <>
struct Reader<float> : FloatReader<float> {};
template <class E>
struct Reader<std::vector<E>> {
  static constexpr const char* kWant = "an array";
  static bool get(const toml::node& n, std::vector<E>& out) {
    const toml::array* a = n.as_array();
    if (!a) return false;
    std::vector<E> v(a->size());
    for (size_t i = 0; i < a->size(); ++i)
      if (!Reader<E>::get(*a->get(i), v[i])) return false;
    out = std::move(v);
    return true;
  }
};

// A value as the TOML node it would be written as (a float by its shortest decimal form, so
// 0.1f is written 0.1), and its type's name.
template <class T>
struct ToToml {
  static toml::table of(const T& v) {
    if constexpr (std::is_same_v<T, bool> || std::is_same_v<T, std::string>) {
      return toml::table{{"v", v}};
    } else if constexpr (std::is_same_v<T, float>) {
      return toml::table{{"v", std::strtod(fmt::format("{}", v).c_str(), nullptr)}};
    } else if constexpr (std::is_floating_point_v<T>) {
      return toml::table{{"v", double(v)}};
    } else {
      return toml::table{{"v", static_cast<int64_t>(v)}};
    }
  }
  static std::string type() {
    if constexpr (std::is_same_v<T, bool>)
      return "boolean";
    else if constexpr (std::is_same_v<T, std::string>)
      return "string";
    else if constexpr (std::is_floating_point_v<T>)
      return "float";
    else
      return "integer";
  }
};
template <class E>
struct ToToml<std::vector<E>> {
  static toml::table of(const std::vector<E>& v) {
    toml::array a;
    for (const E& e : v) a.push_back(*ToToml<E>::of(e).get("v"));
    return toml::table{{"v", std::move(a)}};
  }
  static std::string type() { return "array of " + ToToml<E>::type() + "s"; }
};

}  // namespace

template <class T>
void ConfigNode::record(std::string_view key, const T& value, std::string range) const {
  ConfigKey& k = (*log_)[full(key)];
  k.type = ToToml<T>::type();
  k.value = ToToml<T>::of(value);
  if (!range.empty()) k.range = std::move(range);
  k.source = "default", k.origin.clear();
  if (const toml::node* n = node(key)) {
    const auto& src = n->source().path;
    if (src && *src == "override")
      k.source = "command line";
    else if (!src || *src == file_)
      k.source = "file", k.origin = file_;
    else
      k.source = "base", k.origin = *src;
  }
}

template <class T>
bool ConfigNode::read(std::string_view key, T& out) const {
  used_->insert(std::string(key));  // known, present or not: "did you mean" draws on these
  const toml::node* n = node(key);
  if (n && !Reader<T>::get(*n, out)) fail(key, fmt::format("expected {}, got {}", Reader<T>::kWant, type_name(*n)));
  record(key, out);
  return n != nullptr;
}

template <class T>
bool ConfigNode::read_in_range(std::string_view key, T& out, T lo, T hi) const {
  T v = out;
  const bool present = read(key, v);
  (*log_)[full(key)].range = fmt::format("in [{}, {}]", lo, hi);
  if (!present) return false;
  if constexpr (std::is_floating_point_v<T>)
    if (!std::isfinite(v)) fail(key, fmt::format("{} is not a finite number (range [{}, {}])", v, lo, hi));
  if (!(v >= lo && v <= hi)) fail(key, fmt::format("{} is out of range [{}, {}]", v, lo, hi));
  out = v;
  return true;
}

template <class T>
void ConfigNode::require(std::string_view key, T& out) const {
  if (!read(key, out)) throw Error(fmt::format("{}: missing required key '{}'", file_, full(key)));
}

bool ConfigNode::read_choice(std::string_view key, std::string& out, const std::vector<std::string>& choices) const {
  std::string v = out;
  const bool present = read(key, v);
  (*log_)[full(key)].range = fmt::format("one of {{{}}}", fmt::join(choices, ", "));
  if (!present) return false;
  if (std::find(choices.begin(), choices.end(), v) == choices.end()) {
    std::string list;
    for (const auto& c : choices) list += (list.empty() ? "" : ", ") + c;
    const std::string near = nearest(v, choices);
    fail(key, fmt::format("'{}' is not one of {}{}", v, list,
                          near.empty() ? "" : fmt::format(" (did you mean '{}'?)", near)));
  }
  out = v;
  return true;
}

void throw_not_a_kind(std::string_view name, const std::vector<std::string>& names) {
  throw Error(fmt::format("'{}' is not one of {}", name, fmt::join(names, ", ")));
}

std::string path_component_problem(std::string_view name) {
  if (name.empty()) return "expected a non-empty name";
  if (name == "." || name == "..") return fmt::format("'{}' is not a directory name", name);
  if (name.size() > 255) return "longer than 255 characters";
  for (const char c : name)
    if (!std::isalnum(static_cast<unsigned char>(c)) && c != '.' && c != '_' && c != '-')
      return fmt::format("'{}' must be one path component of letters, digits, '.', '_' and '-'", name);
  return "";
}

bool ConfigNode::read_path_component(std::string_view key, std::string& out) const {
  std::string v = out;
  const bool present = read(key, v);
  (*log_)[full(key)].range = "(one path component)";
  if (!present) return false;
  if (const std::string why = path_component_problem(v); !why.empty()) fail(key, why);
  out = v;
  return true;
}

ConfigNode ConfigNode::child(std::string_view key) const {
  const toml::node* n = node(key);
  used_->insert(std::string(key));
  if (n && !n->is_table()) fail(key, fmt::format("expected a table, got {}", type_name(*n)));
  return with_log(ConfigNode(n ? n->as_table() : nullptr, full(key), file_));
}

ConfigNode ConfigNode::with_log(ConfigNode child) const {
  child.log_ = log_;
  return child;
}

void ConfigNode::no_default(std::string_view key, std::string_view meaning) const {
  (*log_)[full(key)].unset = std::string(meaning);
}

std::vector<ConfigNode> ConfigNode::children(std::string_view key) const {
  std::vector<ConfigNode> out;
  const toml::node* n = node(key);
  used_->insert(std::string(key));
  if (!n) return out;
  const toml::array* a = n->as_array();
  if (!a || !a->is_array_of_tables())
    fail(key, fmt::format("expected an array of tables ([[{}]]), got {}", full(key), type_name(*n)));
  for (size_t i = 0; i < a->size(); ++i)
    out.push_back(with_log(ConfigNode(a->get(i)->as_table(), fmt::format("{}[{}]", full(key), i), file_)));
  return out;
}

void ConfigNode::allow(std::string_view key) const {
  used_->insert(std::string(key));
}

void ConfigNode::check_unknown() const {
  if (!table_) return;
  std::vector<std::string> known(used_->begin(), used_->end());
  for (const auto& [k, v] : *table_) {
    const std::string key(k.str());
    if (used_->contains(key)) continue;
    const std::string near = nearest(key, known);
    std::string loc = k.source().path ? *k.source().path : file_;
    if (k.source().begin.line > 0) loc += fmt::format(":{}:{}", k.source().begin.line, k.source().begin.column);
    throw Error(fmt::format("{}: unknown key '{}'{}", loc, full(key),
                            near.empty() ? "" : fmt::format(" (did you mean '{}'?)", full(near))));
  }
}

size_t edit_distance(std::string_view a, std::string_view b) {
  std::vector<size_t> prev(b.size() + 1), cur(b.size() + 1);
  for (size_t j = 0; j <= b.size(); ++j) prev[j] = j;
  for (size_t i = 1; i <= a.size(); ++i) {
    cur[0] = i;
    for (size_t j = 1; j <= b.size(); ++j)
      cur[j] = std::min({prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (a[i - 1] != b[j - 1])});
    std::swap(prev, cur);
  }
  return prev[b.size()];
}

std::string nearest(std::string_view key, const std::vector<std::string>& candidates) {
  std::string best;
  size_t best_d = std::numeric_limits<size_t>::max();
  for (const auto& c : candidates) {
    const size_t d = edit_distance(key, c);
    if (d < best_d) best_d = d, best = c;
  }
  // Close: at most two edits, or a third of the key for long keys (a swap is two edits).
  return best_d <= std::max<size_t>(2, key.size() / 3) ? best : std::string();
}

void fill_defaults(toml::table& t, const ConfigLog& log) {
  for (const auto& [key, k] : log) {
    if (k.source != "default" || !k.unset.empty()) continue;
    toml::table* cur = &t;
    const std::vector<std::string> parts = split_dotted_key(key);
    for (size_t i = 0; cur && i + 1 < parts.size(); ++i) {
      const std::string& p = parts[i];
      if (const size_t br = p.find('['); br != std::string::npos) {  // stages[1]
        toml::node* n = cur->get(p.substr(0, br));
        toml::array* a = n ? n->as_array() : nullptr;
        const size_t idx = std::stoul(p.substr(br + 1));
        cur = a && idx < a->size() ? a->get(idx)->as_table() : nullptr;
      } else {
        if (!cur->contains(p)) cur->insert(p, toml::table{});
        cur = (*cur)[p].as_table();
      }
    }
    if (cur && !cur->contains(parts.back())) cur->insert(parts.back(), *k.value.get("v"));
  }
}

#define COVAR_INSTANTIATE(T)                                                    \
  template bool ConfigNode::read<T>(std::string_view, T&) const;                \
  template bool ConfigNode::read_in_range<T>(std::string_view, T&, T, T) const; \
  template void ConfigNode::require<T>(std::string_view, T&) const;
COVAR_INSTANTIATE(int)
COVAR_INSTANTIATE(int64_t)
COVAR_INSTANTIATE(uint64_t)
COVAR_INSTANTIATE(float)
COVAR_INSTANTIATE(double)
#undef COVAR_INSTANTIATE
template bool ConfigNode::read<bool>(std::string_view, bool&) const;
template bool ConfigNode::read<std::string>(std::string_view, std::string&) const;
template void ConfigNode::require<std::string>(std::string_view, std::string&) const;
template bool ConfigNode::read<std::vector<double>>(std::string_view, std::vector<double>&) const;
template bool ConfigNode::read<std::vector<int>>(std::string_view, std::vector<int>&) const;
template bool ConfigNode::read<std::vector<int64_t>>(std::string_view, std::vector<int64_t>&) const;
template bool ConfigNode::read<std::vector<std::string>>(std::string_view, std::vector<std::string>&) const;

}  // namespace covar
