// covar ckpt inspect PATH: a checkpoint directory, a run's checkpoints/ or run directory (its
// latest valid checkpoint), or a .safetensors file. Prints step, stage, metrics, every tensor
// (name, shape, dtype) and `weights_hash: <hex>` (checkpoints/weights_hash.h); for a run or its
// checkpoints/, the timelines (the head's step directories and each abandoned-<time>/'s).
#include <algorithm>
#include <cstdio>
#include <filesystem>

#include <fmt/format.h>
#include <fmt/ranges.h>
#include <nlohmann/json.hpp>

#include "apps/commands.h"
#include "checkpoints/checkpoint.h"
#include "checkpoints/safetensors.h"
#include "checkpoints/weights_hash.h"
#include "core/error.h"
#include "core/file_io.h"

namespace covar::cli {
namespace {

namespace fs = std::filesystem;

void print_tensors(const SafetensorsFile& f) {
  size_t numel = 0;
  for (const auto& t : f.tensors()) numel += t.numel;
  fmt::print("tensors: {} ({} elements) in {}\n", f.tensors().size(), numel, f.name());
  for (const auto& t : f.tensors()) fmt::print("  {}  {}  {}\n", t.name, shape_str(t.shape), dtype_name(t.dtype));
}

void inspect(const fs::path& path) {
  std::error_code ec;
  if (!fs::is_directory(path, ec)) {
    const auto f = SafetensorsFile::read(path);
    if (!f.metadata().empty()) {
      fmt::print("metadata:");
      for (const auto& [k, v] : f.metadata()) fmt::print(" {}={}", k, v);
      fmt::print("\n");
    }
    print_tensors(f);
    fmt::print("weights_hash: {}\n", hex64(weights_hash(f)));
    return;
  }
  const fs::path dir = resolve_checkpoint(path);
  const TrainState s = read_checkpoint_state(dir);
  fmt::print("checkpoint: {} (verified)\n", dir.string());
  fmt::print("step: {}\nstage: {}\nstage_step: {}\nseed: {}\nskipped_steps: {}\nconfig_hash: {}\n", s.step, s.stage,
             s.stage_step, s.seed, s.skipped_steps, s.config_hash);
  fmt::print("metrics:");
  for (auto it = s.metrics.begin(); it != s.metrics.end(); ++it) fmt::print(" {}={}", it.key(), it.value().dump());
  fmt::print("\n");
  const auto model = SafetensorsFile::read(dir / "model.safetensors");
  print_tensors(model);
  for (const char* other : {"ema.safetensors", "optimizer.safetensors"})
    if (fs::exists(dir / other, ec))
      fmt::print("{}: {} tensors\n", other, SafetensorsFile::read(dir / other).tensors().size());
  if (fs::exists(dir / "ema.safetensors", ec))
    fmt::print("ema_weights_hash: {}\n", hex64(weights_hash(SafetensorsFile::read(dir / "ema.safetensors"))));
  fmt::print("weights_hash: {}\n", hex64(weights_hash(model)));
  // A run's (or checkpoints/) timelines: the head's step directories, then each abandoned one's.
  const fs::path ckpts = fs::is_directory(path / "checkpoints", ec) ? path / "checkpoints" : path;
  if (ckpts == dir.parent_path()) {
    auto steps_in = [](const fs::path& d) {
      std::vector<std::string> names;
      std::error_code e;
      for (const auto& x : fs::directory_iterator(d, e))
        if (!x.is_symlink(e) && x.is_directory(e) && parse_step_dir_name(x.path().filename().string()))
          names.push_back(x.path().filename().string());
      std::sort(names.begin(), names.end());
      return fmt::format("{}", fmt::join(names, " "));
    };
    std::vector<fs::path> aside;
    for (const auto& x : fs::directory_iterator(ckpts, ec))
      if (x.is_directory(ec) && x.path().filename().string().rfind("abandoned-", 0) == 0) aside.push_back(x.path());
    std::sort(aside.begin(), aside.end());
    fmt::print("timeline head: {}\n", steps_in(ckpts));
    for (const auto& a : aside) fmt::print("timeline {}: {}\n", a.filename().string(), steps_in(a));
  }
}

}  // namespace

void add_ckpt_command(CLI::App& app) {
  auto* ckpt = app.add_subcommand("ckpt", "Inspect checkpoints");
  ckpt->require_subcommand(1);
  auto* ins = ckpt->add_subcommand(
      "inspect", "Step, stage, metrics, tensors and weights_hash of a checkpoint or .safetensors file");
  auto path = std::make_shared<std::string>();
  ins->add_option("PATH", *path, "checkpoint dir, run dir, checkpoints/ dir or .safetensors file")->required();
  ins->callback([path] { inspect(*path); });
}

}  // namespace covar::cli
