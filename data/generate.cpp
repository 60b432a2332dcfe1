#include "data/generate.h"

#include <unistd.h>
#include <opencv2/core.hpp>

#include <cstring>
#include <filesystem>
#include <fstream>

#include "core/config.h"
#include "core/error.h"
#include "core/file_io.h"
#include "core/rng.h"
#include "data/dataset.h"
#include "data/libero.h"

namespace covar::data {

namespace fs = std::filesystem;

const std::string& demo_instruction(const TaskSpec& task, uint64_t seed, uint64_t episode) {
  uint32_t index = 0;
  for (size_t i = 0; i < all_tasks().size(); ++i)
    if (all_tasks()[i].name == task.name) index = static_cast<uint32_t>(i);
  const CounterRng rng(seed, RngStream::kSplit, index, 0, episode);
  return task.train_instructions[rng.below(0, task.train_instructions.size())];
}

void read_config(const ConfigNode& n, GenerateOptions& g) {
  n.read_in_range("episodes", g.episodes, 1, 1000000);
  n.read("seed", g.seed);
  n.read("tasks", g.tasks);
  int resolution = g.height;
  if (n.read_in_range("resolution", resolution, 8, 1024)) g.height = g.width = resolution;
  n.read_choice("action_space", g.sim.action_space, {"joint", "ee"});
  n.read_choice("scenes", g.sim.scenes, {"per_task", "shared"});
  n.check_unknown();
}

GenerateReport generate_dataset(const GenerateOptions& opt, const GenerateProgress& progress) {
  if (opt.out.empty()) fail("data generate: --out is required");
  if (opt.episodes < 1) fail("data generate: --episodes must be at least 1, got {}", opt.episodes);
  if (opt.height < 8 || opt.width < 8 || opt.height > 1024 || opt.width > 1024)
    fail("data generate: --resolution must be in [8, 1024], got {}x{}", opt.height, opt.width);
  const fs::path out(opt.out);
  if (fs::exists(out)) fail("{}: already exists; remove it or choose another --out", opt.out);
  const std::vector<std::string> names = expand_tasks(
      opt.tasks.empty() ? std::vector<std::string>{"drawer", "cabinet", "light", "pick", "push"} : opt.tasks);
  const Sim sim(opt.sim);
  const fs::path tmp = out.string() + fmt::format(".tmp-{}-{}", ::getpid(), opt.seed);
  std::error_code ec;
  fs::remove_all(tmp, ec);
  if (out.has_parent_path() && !out.parent_path().empty()) fs::create_directories(out.parent_path(), ec);
  if (!fs::create_directories(tmp, ec) || ec) fail("{}: cannot create directory: {}", tmp.string(), ec.message());

  GenerateReport report;
  try {
    ActionStatsAccumulator acc;
    nlohmann::json tasks = nlohmann::json::array();
    for (size_t ti = 0; ti < names.size(); ++ti) {
      const TaskSpec& task = find_task(names[ti]);
      const std::string file = task.name + "_demo.hdf5";
      LiberoWriter writer((tmp / file).string(),
                          {task.name, task.train_instructions[0], group_name(task.group), sim.joints()});
      int64_t task_frames = 0;
      for (int e = 0; e < opt.episodes; ++e) {
        Demo demo;
        for (int attempt = 0; attempt < opt.max_attempts; ++attempt) {
          demo = run_expert(sim, task, sim.reset(task, opt.seed, e, attempt));
          if (demo.success) break;
          ++report.expert_failures;
        }
        if (!demo.success)
          fail("data generate: the expert failed {} scenes in a row for task {} episode {}", opt.max_attempts,
               task.name, e);
        Episode ep;
        ep.frames = static_cast<int>(demo.states.size());
        ep.height = opt.height;
        ep.width = opt.width;
        ep.action_dim = sim.action_dim();
        ep.state_dim = state_dim(sim.joints());
        ep.instruction = demo_instruction(task, opt.seed, e);
        ep.rgb.resize(static_cast<size_t>(ep.frames) * ep.height * ep.width * 3);
        cv::Mat img;
        for (int t = 0; t < ep.frames; ++t) {
          sim.render(demo.states[t], ep.height, ep.width, img);
          COVAR_ASSERT(img.isContinuous(), "rendered image is continuous");
          std::memcpy(ep.rgb.data() + static_cast<size_t>(t) * ep.height * ep.width * 3, img.data,
                      static_cast<size_t>(ep.height) * ep.width * 3);
          for (double v : demo.actions[t]) ep.actions.push_back(static_cast<float>(v));
          const std::vector<double> sv = demo.states[t].to_vector();
          ep.states.insert(ep.states.end(), sv.begin(), sv.end());
          acc.add(demo.actions[t].data(), demo.actions[t].size());
        }
        writer.add_demo(ep, sim.joints());
        task_frames += ep.frames;
        report.frames += ep.frames;
        ++report.episodes;
        if (progress) progress(static_cast<int>(ti), static_cast<int>(names.size()), e + 1, opt.episodes, task.name);
      }
      writer.close();
      tasks.push_back({{"name", task.name},
                       {"group", group_name(task.group)},
                       {"file", file},
                       {"episodes", opt.episodes},
                       {"frames", task_frames},
                       {"instructions_train", task.train_instructions},
                       {"instructions_eval", task.eval_instructions}});
    }
    nlohmann::json manifest = {
        {"format", "covar-libero"},
        {"format_version", kManifestVersion},
        {"generator", "covar data generate"},
        {"seed", opt.seed},
        {"episodes_per_task", opt.episodes},
        {"total_episodes", report.episodes},
        {"total_frames", report.frames},
        {"expert_failures", report.expert_failures},
        {"resolution", {opt.height, opt.width}},
        {"sim",
         {{"joints", sim.joints()},
          {"reach", opt.sim.reach},
          {"substeps", opt.sim.substeps},
          {"max_frames", opt.sim.max_frames},
          {"action_space", opt.sim.action_space},
          {"scenes", opt.sim.scenes}}},
        {"action_dim", sim.action_dim()},
        {"action_layout",
         sim.ee_actions()
             ? "absolute end-effector x, y (table units) then gripper (0 open .. 1 closed), one row per frame"
             : "absolute joint positions (rad) then gripper (0 open .. 1 closed), one row per frame"},
        {"state_dim", state_dim(sim.joints())},
        {"tasks", tasks},
        {"action_stats", acc.stats().to_json()},
    };
    write_file_atomic(tmp / "manifest.json", manifest.dump(2) + "\n");
    fs::rename(tmp, out, ec);
    if (ec) fail("{}: cannot rename to {}: {}", tmp.string(), opt.out, ec.message());
  } catch (...) {
    fs::remove_all(tmp, ec);
    throw;
  }
  return report;
}

}  // namespace covar::data
