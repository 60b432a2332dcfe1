// Reading TOML into each component's own config struct (STYLE: every component owns its config;
// the run config only composes them). A component reads its fields from a ConfigNode:
//
//   void read_config(const ConfigNode& n, AdamWConfig& c) {
//     n.read("lr", c.lr);                       // optional: keeps the in-class default
//     n.read_in_range("beta1", c.beta1, 0.0, 1.0);
//     n.check_unknown();                        // unknown key -> file:line:col + nearest key
//   }
//
// Every error is one line: `FILE:LINE:COL: key 'optim.lr': expected a float, got a string`.
#pragma once

#include <toml++/toml.h>

#include <array>
#include <cstddef>
#include <cstdint>
#include <map>
#include <memory>
#include <set>
#include <string>
#include <string_view>
#include <vector>

namespace covar {

// One key a reader asked for, with the value it ended with (the file's, or the default it kept):
// what `covar config show --defaults` lists, and what fills a run's config.toml with its
// defaults (fill_defaults), so a changed default cannot silently change a resumed run.
struct ConfigKey {
  std::string type;    // boolean, integer, float, string, array
  std::string range;   // "in [lo, hi]", "one of {a, b, c}", or ""
  std::string source;  // default | file | base | command line
  std::string origin;  // the file (file, base), or "" (default, command line)
  std::string unset;   // non-empty: the key has no default of its own; what leaving it out means
  toml::table value;   // {"v": value}
};
// Dotted key (`model.hidden`, `stages[1].optim.lr`) -> what was read.
using ConfigLog = std::map<std::string, ConfigKey>;

class ConfigNode {
 public:
  ConfigNode() = default;
  // table may be null (an absent section: every read keeps its default). path is the dotted
  // prefix of this table ("" at the root); file names the source in messages.
  ConfigNode(const toml::table* table, std::string path, std::string file);

  bool present() const { return table_ != nullptr; }
  bool has(std::string_view key) const;
  const std::string& path() const { return path_; }
  const std::string& file() const { return file_; }
  const toml::table* table() const { return table_; }

  // Reads key into out if present (type-checked); returns whether it was present.
  // Supported: bool, int, int64_t, uint64_t, float, double, std::string, and std::vector of those.
  template <class T>
  bool read(std::string_view key, T& out) const;
  template <class T>
  bool read_in_range(std::string_view key, T& out, T lo, T hi) const;
  // One of the given strings.
  bool read_choice(std::string_view key, std::string& out, const std::vector<std::string>& choices) const;
  // A kind: one of a fixed set of names, kept as an enum whose values are 0..N-1 in the order of
  // `names`, so it is read once and no step compares strings (kinds.h of each component lists
  // the names). Same errors and log entry as read_choice.
  template <class E, size_t N>
  bool read_kind(std::string_view key, E& out, const std::array<const char*, N>& names) const {
    std::string v = names[static_cast<size_t>(out)];
    const bool present = read_choice(key, v, std::vector<std::string>(names.begin(), names.end()));
    for (size_t i = 0; i < N; ++i)
      if (v == names[i]) out = static_cast<E>(i);
    return present;
  }
  // A name used as one path component (a run or sweep directory): non-empty, at most 255
  // characters of [A-Za-z0-9._-], not "." or "..".
  bool read_path_component(std::string_view key, std::string& out) const;
  // Required variants fail when the key is absent.
  template <class T>
  void require(std::string_view key, T& out) const;

  // A sub-table (absent -> a node that is not present()). Marks the key as known.
  ConfigNode child(std::string_view key) const;
  // An array of tables ([[stages]]).
  std::vector<ConfigNode> children(std::string_view key) const;

  // Marks keys as known without reading them (read by someone else).
  void allow(std::string_view key) const;
  // Marks a key just read as having no default of its own (absent, its value comes from
  // `meaning`, e.g. "follows [model]"): listed as such, and never filled into a run's config.toml.
  void no_default(std::string_view key, std::string_view meaning) const;
  // Every key read through this node, its children and its parent so far.
  const ConfigLog& log() const { return *log_; }
  // Fails on the first key of this table that nothing read, naming the nearest known key.
  void check_unknown() const;

  // "FILE:LINE:COL: key 'a.b': " for a key of this table (or the table itself when key empty).
  std::string where(std::string_view key) const;
  [[noreturn]] void fail(std::string_view key, const std::string& message) const;

 private:
  const toml::node* node(std::string_view key) const;
  std::string full(std::string_view key) const;

  template <class T>
  void record(std::string_view key, const T& value, std::string range = "") const;
  ConfigNode with_log(ConfigNode child) const;

  const toml::table* table_ = nullptr;
  std::string path_, file_;
  std::shared_ptr<std::set<std::string>> used_ = std::make_shared<std::set<std::string>>();
  std::shared_ptr<ConfigLog> log_ = std::make_shared<ConfigLog>();
};

// Inserts every key of `log` that `t` lacks with the default it was read with (keys marked
// derived are left out): the run config a run writes, whose meaning no longer depends on the
// build's defaults.
void fill_defaults(toml::table& t, const ConfigLog& log);

// The name of a kind (ConfigNode::read_kind): kind_name(Coupling::kBridge, kCouplingNames) = "bridge".
template <class E, size_t N>
const char* kind_name(E e, const std::array<const char*, N>& names) {
  return names[static_cast<size_t>(e)];
}

[[noreturn]] void throw_not_a_kind(std::string_view name, const std::vector<std::string>& names);
// The kind a name stands for; throws covar::Error ("'x' is not one of a, b") for another name.
template <class E, size_t N>
E kind_of(std::string_view name, const std::array<const char*, N>& names) {
  for (size_t i = 0; i < N; ++i)
    if (name == names[i]) return static_cast<E>(i);
  throw_not_a_kind(name, std::vector<std::string>(names.begin(), names.end()));
}

// Why name is not a safe single path component (see read_path_component), or "" when it is.
std::string path_component_problem(std::string_view name);

// Levenshtein distance, for "did you mean".
size_t edit_distance(std::string_view a, std::string_view b);
// The candidate nearest to key, or "" when nothing is close.
std::string nearest(std::string_view key, const std::vector<std::string>& candidates);

}  // namespace covar
