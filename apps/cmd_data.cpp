// covar data generate | inspect | preview (DESIGN §7): thin flag parsing over data/.
#include <unistd.h>

#include <cstdio>

#include "apps/commands.h"
#include "core/error.h"
#include "data/dataset.h"
#include "data/generate.h"
#include "data/preview.h"

namespace covar::cli {

namespace {

struct GenerateFlags {
  data::GenerateOptions opt;
  int resolution = 64;
  int joints = 3;
};

struct PreviewFlags {
  std::string path, out;
  int episode = 0;
};

}  // namespace

void add_data_command(CLI::App& app) {
  auto* data_cmd = app.add_subcommand("data", "Generate, inspect or preview datasets");
  data_cmd->require_subcommand(1);

  auto g = std::make_shared<GenerateFlags>();
  auto* gen = data_cmd->add_subcommand(
      "generate", "Write expert demos of the embedded simulator (LIBERO-style HDF5 + manifest.json)");
  gen->add_option("--out", g->opt.out, "Dataset directory to create (must not exist)")->required();
  gen->add_option("--episodes", g->opt.episodes, "Episodes per task")->capture_default_str();
  gen->add_option("--seed", g->opt.seed, "Seed: the dataset is a pure function of it")->capture_default_str();
  gen->add_option("--tasks", g->opt.tasks,
                  "Task or group names (drawer cabinet light pick push, or e.g. open_drawer); default all");
  gen->add_option("--resolution", g->resolution, "Image height and width in pixels")->capture_default_str();
  gen->add_option("--joints", g->joints, "Arm joints")->capture_default_str();
  gen->add_option("--action-space", g->opt.sim.action_space,
                  "joint: (q, gripper) | ee: end effector (x, y, gripper), solved by IK")
      ->check(CLI::IsMember({"joint", "ee"}))
      ->capture_default_str();
  gen->add_option("--scenes", g->opt.sim.scenes,
                  "shared: episode k of every task starts from the same scene where the task allows | "
                  "per_task: every task draws its own")
      ->check(CLI::IsMember({"per_task", "shared"}))
      ->capture_default_str();
  gen->callback([g] {
    g->opt.height = g->opt.width = g->resolution;
    g->opt.sim.joints = g->joints;
    if (g->joints < 3 || g->joints > 8) fail("data generate: --joints must be in [3, 8], got {}", g->joints);
    const bool tty = ::isatty(2);
    int last_task = -1;
    const auto report = data::generate_dataset(g->opt, [&](int ti, int tn, int e, int en, const std::string& name) {
      if (tty) {
        std::fprintf(stderr, "\rgenerate: task %d/%d %-24s episode %d/%d   ", ti + 1, tn, name.c_str(), e, en);
        if (ti + 1 == tn && e == en) std::fprintf(stderr, "\n");
      } else if (ti != last_task || e == en) {
        if (e == en) std::fprintf(stderr, "generate: task %d/%d %s: %d episodes\n", ti + 1, tn, name.c_str(), en);
      }
      last_task = ti;
    });
    std::printf("wrote %s: %lld episodes, %lld frames (expert retries: %lld)\n", g->opt.out.c_str(),
                static_cast<long long>(report.episodes), static_cast<long long>(report.frames),
                static_cast<long long>(report.expert_failures));
  });

  auto ipath = std::make_shared<std::string>();
  auto list = std::make_shared<bool>(false);
  auto* ins = data_cmd->add_subcommand("inspect", "Episodes, tasks, frames, resolution and action statistics");
  ins->add_option("PATH", *ipath, "Dataset directory, .hdf5 file or CALVIN split directory")->required();
  ins->add_flag("--episodes", *list, "Also list every episode (index for preview, id, frames, instruction)");
  ins->callback([ipath, list] {
    data::DatasetOptions o;
    o.load_images = false;
    const data::Dataset ds = data::open_dataset(*ipath, o);
    std::fputs(data::describe(ds).c_str(), stdout);
    if (*list) {
      std::printf("episodes:\n");
      for (size_t k = 0; k < ds.episodes.size(); ++k)
        std::printf("  %5zu %-36s %5d  %s\n", k, ds.episodes[k].id.c_str(), ds.episodes[k].frames,
                    ds.episodes[k].instruction.c_str());
    }
  });

  auto p = std::make_shared<PreviewFlags>();
  auto* pre = data_cmd->add_subcommand("preview", "Frames of one episode with its action trajectory drawn");
  pre->add_option("PATH", p->path, "Dataset")->required();
  pre->add_option("--episode", p->episode, "Episode index (as listed by inspect)")->capture_default_str();
  pre->add_option("--out", p->out, "FILE.png (contact sheet) or FILE.mp4")->required();
  pre->callback([p] {
    data::write_preview(data::open_dataset(p->path), p->episode, p->out);
    std::printf("wrote %s\n", p->out.c_str());
  });
}

}  // namespace covar::cli
