// covar eval RUN_DIR|CHECKPOINT [--episodes N]
// covar sample RUN_DIR|CHECKPOINT --instruction TEXT [--episode K] [--seed S] [--out DIR]
//              [--control-rate HZ]
#include <fmt/format.h>

#include <cstdio>
#include <filesystem>
#include <fstream>

#include "apps/commands.h"
#include "core/error.h"
#include "data/rollout.h"
#include "trainer/evaluate.h"

namespace covar::cli {
namespace fs = std::filesystem;

void add_eval_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("eval", "Evaluate a run or checkpoint (video metrics, action error, success)");
  struct Opts {
    std::string path;
    int episodes = -1;
    int clips = 4;
  };
  auto o = std::make_shared<Opts>();
  cmd->add_option("run", o->path, "Run directory or checkpoint directory")->required();
  cmd->add_option("--episodes", o->episodes, "Fresh simulator scenes per task (default: the run's train.eval_episodes)");
  cmd->add_option("--clips", o->clips, "Validation clips for video and action metrics")->capture_default_str();
  cmd->callback([o] {
    OpenedRun run = open_run(o->path);
    EvalSettings es;
    es.clips = o->clips;
    es.episodes_per_task = o->episodes >= 0 ? o->episodes : run.config.train.eval_episodes;
    es.seed = run.config.seed;
    EvalResult r = evaluate(*run.runner, *run.cotrain, run.refine.get(), es);
    r.step = run.step;
    r.stage = run.stage;
    write_eval(run.dir, r, run.weights);
    std::fputs(r.markdown().c_str(), stdout);
    std::printf("\nwritten: %s\n", (run.dir.eval() / fmt::format("step-{:08d}.json", r.step)).c_str());
  });
}

void add_sample_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("sample", "Generate a clip and actions for an instruction");
  struct Opts {
    std::string path, instruction, out;
    int episode = 0;
    uint64_t seed = 0;
    double control_rate = 0;
  };
  auto o = std::make_shared<Opts>();
  cmd->add_option("run", o->path, "Run directory or checkpoint directory")->required();
  cmd->add_option("--instruction", o->instruction, "What the robot should do")->required();
  cmd->add_option("--episode", o->episode, "Validation episode whose first frame and joint state start the clip")
      ->capture_default_str();
  cmd->add_option("--seed", o->seed, "Sampling seed")->capture_default_str();
  cmd->add_option("--out", o->out, "Output directory (default RUN/samples/manual-SEED)");
  cmd->add_option("--control-rate", o->control_rate,
                  "Also write the actions at the simulator's control rate (one row per frame) with "
                  "time stamps at HZ");
  cmd->callback([o] {
    OpenedRun run = open_run(o->path);
    JobRunner& jr = *run.runner;
    const ModelConfig& m = run.config.model;
    data::ClipSampler val(*run.dataset, run.config.job.clip, data::Split::kVal);
    const data::ClipSampler& src = val.episodes().empty() ? jr.train_sampler() : val;
    if (o->episode < 0 || o->episode >= int(src.episodes().size()))
      fail("--episode {}: the run has {} validation episodes (0..{})", o->episode, src.episodes().size(),
           src.episodes().size() - 1);
    const data::Clip clip = src.clip_at(src.episodes()[size_t(o->episode)], 0);
    const fs::path out = o->out.empty() ? run.dir.samples() / fmt::format("manual-{}", o->seed) : fs::path(o->out);
    fs::create_directories(out);
    const SampledClip s = sample_clip(jr, *run.cotrain, run.refine.get(), clip, o->instruction, o->seed);
    write_sampled_clip(out / "clip", jr, clip, s);
    if (o->control_rate > 0 && run.dataset->sim_joints > 0 && !clip.init_state.empty()) {
      const data::Sim sim(data::SimConfig{run.dataset->sim_joints});
      const data::SimState init = data::SimState::from_vector(clip.init_state, run.dataset->sim_joints);
      const auto& acts = s.refined.empty() ? s.raw_actions : s.refined_raw;
      const data::RolloutResult rr = data::rollout(sim, data::find_task(clip.task), init, acts.data(),
                                                   m.action_steps, run.config.job.clip.action_stride);
      std::ofstream f(out / "actions_control.csv");
      f << "time_s";
      for (int l = 0; l < m.action_dim; ++l) f << ",a" << l;
      f << "\n";
      const int L = m.action_dim;
      for (size_t r = 0; r < rr.controls.size() / size_t(L); ++r) {
        f << fmt::format("{:.4f}", double(r) / o->control_rate);
        for (int l = 0; l < L; ++l) f << "," << rr.controls[r * L + l];
        f << "\n";
      }
    }
    std::printf("wrote %s (clip.png, clip.mp4, clip.csv%s)\n", out.c_str(),
                o->control_rate > 0 ? ", actions_control.csv" : "");
  });
}

}  // namespace covar::cli
