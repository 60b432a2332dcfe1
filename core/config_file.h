// Loading a run config: `base = "other.toml"` inheritance (paths relative to the including file;
// chains allowed, cycles rejected), deep merge with the including file winning, then
// `key=value` overrides from the command line (the value is parsed as TOML: 64, 1e-3, true,
// "text", [1, 2]; a bare word is a string). Precedence: defaults < config file < overrides.
// Every node keeps its source, so errors name the file (or "override") with line and column.
#pragma once

#include <toml++/toml.h>

#include <string>
#include <vector>

namespace covar {

toml::table load_config_file(const std::string& path, const std::vector<std::string>& overrides = {});

// Sets a dotted key in a table (creating tables on the way) from `key=value` text.
void apply_override(toml::table& root, const std::string& assignment);

// The resolved config as TOML text (what `covar config show` prints and runs/NAME/config.toml holds).
std::string to_toml_string(const toml::table& t);

// Dotted keys (`train.shards`, `stages[1].optim.lr`) whose values differ between two configs,
// including keys present in one only; sorted. Keys under any of `ignore` (prefixes) are skipped.
std::vector<std::string> config_differences(const toml::table& a, const toml::table& b,
                                            const std::vector<std::string>& ignore = {});

}  // namespace covar
