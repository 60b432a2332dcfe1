#include "checkpoints/init_from.h"

#include <map>

#include <spdlog/spdlog.h>

#include "checkpoints/checkpoint.h"
#include "checkpoints/safetensors.h"
#include "core/config.h"
#include "core/error.h"
#include "optim/glob.h"

namespace covar {
namespace fs = std::filesystem;

void read_config(const ConfigNode& n, InitFromConfig& c) {
  n.read("from", c.from);
  n.read_choice("weights", c.weights, {"model", "ema"});
  n.read("strict", c.strict);
  n.read("allow_missing", c.allow_missing);
  for (const ConfigNode& r : n.children("rename")) {
    RenameRule rule;
    r.require("from", rule.from);
    r.require("to", rule.to);
    r.check_unknown();
    c.rename.push_back(std::move(rule));
  }
  n.check_unknown();
}

std::string apply_rename(const std::vector<RenameRule>& rules, const std::string& name) {
  for (const auto& r : rules)
    if (name.starts_with(r.from)) return r.to + name.substr(r.from.size());
  return name;
}

InitFromConfig inference_weights(const fs::path& from, bool prefer_ema) {
  InitFromConfig c;
  const fs::path dir = resolve_checkpoint(from);  // verified once, here
  std::error_code ec;
  c.weights = prefer_ema && fs::exists(dir / "ema.safetensors", ec) ? "ema" : "model";
  c.from = (dir / (c.weights + ".safetensors")).string();
  return c;
}

InitReport init_from(const InitFromConfig& c, ParamArena<float>& model) {
  COVAR_ASSERT(!c.from.empty());
  fs::path file = c.from;
  std::error_code ec;
  if (fs::is_directory(file, ec))
    file = resolve_checkpoint(file) / (c.weights == "ema" ? "ema.safetensors" : "model.safetensors");
  else if (!fs::exists(file, ec))
    fail("init.from: {} does not exist", c.from);
  const SafetensorsFile f = SafetensorsFile::read(file);

  InitReport rep;
  rep.source = file.string();
  std::map<std::string, const SafetensorsFile::Tensor*> mapped;
  for (const auto& t : f.tensors()) {
    const std::string to = apply_rename(c.rename, t.name);
    auto [it, fresh] = mapped.emplace(to, &t);
    if (!fresh) fail("init.from {}: tensors '{}' and '{}' both map to '{}'", rep.source, it->second->name, t.name, to);
  }
  std::vector<std::string> problems;
  for (const auto& e : model.entries()) {
    auto it = mapped.find(e.name);
    const bool allowed = glob_match_any(c.allow_missing, e.name);
    if (it == mapped.end() || it->second->shape != e.shape) {
      const std::string what = it == mapped.end()
                                   ? fmt::format("tensor '{}' (shape {}) is missing", e.name, shape_str(e.shape))
                                   : fmt::format("tensor '{}' (from '{}') has shape {}, expected {}", e.name,
                                                 it->second->name, shape_str(it->second->shape), shape_str(e.shape));
      if (allowed || !c.strict) {
        rep.kept.push_back(e.name);
        if (!allowed) spdlog::warn("init.from {}: {}; kept as initialised (strict = false)", rep.source, what);
      } else {
        problems.push_back(what);
      }
      if (it != mapped.end()) mapped.erase(it);  // neither loaded nor unexpected
      continue;
    }
    f.to_float(*it->second, model.params().subspan(e.offset, e.numel));
    ++rep.loaded;
    mapped.erase(it);
  }
  if (!problems.empty())
    fail("init.from {}: {}{}; add new tensors to init.allow_missing or fix init.rename", rep.source, problems.front(),
         problems.size() > 1 ? fmt::format(" (and {} more)", problems.size() - 1) : "");
  for (const auto& [to, t] : mapped) rep.unexpected.push_back(to);
  if (!rep.unexpected.empty()) {
    std::string list;
    for (size_t i = 0; i < rep.unexpected.size() && i < 8; ++i) list += (i ? ", " : "") + rep.unexpected[i];
    spdlog::warn("init.from {}: {} source tensors not in the model (ignored): {}{}", rep.source, rep.unexpected.size(),
                 list, rep.unexpected.size() > 8 ? ", ..." : "");
  }
  spdlog::info("init.from {}: loaded {} tensors, {} kept as initialised", rep.source, rep.loaded, rep.kept.size());
  return rep;
}

}  // namespace covar
