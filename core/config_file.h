// Loading a run config: `base = "other.toml"` inheritance (paths relative to the including file;
// chains allowed, cycles rejected), deep merge with the including file winning, then
// `key=value` overrides from the command line (the value is parsed as TOML: 64, 1e-3, true,
// "text", [1, 2]; a bare word is a string). Precedence: defaults < config file < overrides.
// Every node keeps its source, so errors name the file (or "override") with line and column.
#pragma once

#include <toml++/toml.h>

#include <map>
#include <string>
#include <vector>

namespace covar {

toml::table load_config_file(const std::string& path, const std::vector<std::string>& overrides = {});

// "a.b.c" -> {"a", "b", "c"} (empty parts kept: callers name them in their errors).
std::vector<std::string> split_dotted_key(const std::string& key);

// Sets a dotted key (creating tables on the way). In an array of tables (`[[stages]]`) the part
// after its name selects entries: a `name`, an index or `*` (every entry), so
// `stages.cotrain.optim.lr` is the cotrain stage's learning rate. Errors start with `what`.
void set_dotted_key(toml::table& root, const std::string& key, const toml::node& value, const std::string& what);

// Sets a dotted key from `key=value` text (set_dotted_key; a bare word is a string).
void apply_override(toml::table& root, const std::string& assignment);

// The resolved config as TOML text (what `covar config show` prints and runs/NAME/config.toml holds).
std::string to_toml_string(const toml::table& t);

// Every leaf of a config: dotted key (`train.shards`, `stages[1].optim.lr`) -> its value as TOML
// text (`4`, `"adamw"`, `[1, 2]`).
std::map<std::string, std::string> flatten_config(const toml::table& t);

// The keys whose values are not the same in all of several flattened configs (a key absent from
// some counts as differing); sorted. config_differences and the run comparison page use it.
std::vector<std::string> differing_keys(const std::vector<std::map<std::string, std::string>>& configs);

// Dotted keys (`train.shards`, `stages[1].optim.lr`) whose values differ between two configs,
// including keys present in one only; sorted. Keys under any of `ignore` (prefixes) are skipped.
std::vector<std::string> config_differences(const toml::table& a, const toml::table& b,
                                            const std::vector<std::string>& ignore = {});

}  // namespace covar
