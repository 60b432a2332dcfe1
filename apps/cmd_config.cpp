// covar config show CONFIG [key=value ...] [--defaults]: the resolved config, validated; with
// --defaults every key a reader takes, with its value, type, range and where the value came from.
#include <fmt/format.h>

#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <string>
#include <vector>

#include "apps/commands.h"
#include "core/config_file.h"
#include "trainer/run_config.h"

namespace covar::cli {

namespace {

// One line per key: `model.hidden = 64  # integer in [1, 4096], from base configs/model/sim.toml`.
std::string key_listing(const ConfigLog& keys) {
  std::vector<std::string> left;
  size_t width = 0;
  for (const auto& [key, k] : keys) {
    std::string value = to_toml_string(k.value);  // "v = 64\n"
    value = value.substr(value.find('=') + 2);
    while (!value.empty() && value.back() == '\n') value.pop_back();
    left.push_back(k.unset.empty() || k.source != "default" ? fmt::format("{} = {}", key, value)
                                                            : fmt::format("{} (unset)", key));
    width = std::max(width, left.back().size());
  }
  std::string out;
  size_t i = 0;
  for (const auto& [key, k] : keys) {
    std::string from = k.source;
    if (!k.origin.empty()) from += " " + k.origin;
    if (k.source == "default" && !k.unset.empty()) from = "unset: " + k.unset;
    out += fmt::format("{:<{}}  # {}{}, {}\n", left[i++], width, k.type, k.range.empty() ? "" : " " + k.range, from);
  }
  return out;
}

}  // namespace

void add_config_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("config", "Show a resolved config (config show CONFIG [key=value ...])");
  cmd->require_subcommand(1);
  auto* show = cmd->add_subcommand("show", "Print the fully resolved config (base files, overrides)");
  auto path = std::make_shared<std::string>();
  auto overrides = std::make_shared<std::vector<std::string>>();
  config_arg(show->add_option("config", *path, "Run config (TOML)"))->required();
  overrides_arg(show->add_option("overrides", *overrides, "key=value overrides"));
  auto defaults = std::make_shared<bool>(false);
  show->add_flag("--defaults", *defaults,
                 "List every key with its value, type, range and source (file, base, command line, default)");
  show->callback([path, overrides, defaults] {
    const RunConfig rc = load_run_config(*path, *overrides);  // validates every section
    if (*defaults) {
      std::fputs(key_listing(rc.keys).c_str(), stdout);
      return;
    }
    std::fputs(to_toml_string(rc.resolved).c_str(), stdout);
    // The paths a run will read, as it will resolve them (from the current directory), so a
    // user sees where a downloaded config points before training reads it.
    namespace fs = std::filesystem;
    auto show_path = [](const char* key, const std::string& p) {
      if (p.empty()) return;
      std::error_code ec;
      const fs::path abs = fs::weakly_canonical(fs::absolute(p), ec);
      const fs::file_status st = fs::status(abs, ec);
      const char* what = fs::is_directory(st) ? "a directory" : fs::exists(st) ? "a file" : "missing";
      std::fputs(fmt::format("# {} resolves to {} ({})\n", key, abs.string(), what).c_str(), stdout);
    };
    show_path("data.path", rc.data_path);
    show_path("data.text_embeddings", rc.text_embeddings);
    show_path("init.from", rc.init.from);
  });
}

}  // namespace covar::cli
