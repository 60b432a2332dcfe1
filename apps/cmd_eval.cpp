// covar eval RUN_DIR|CHECKPOINT [--episodes N] [--replan-every K] [--phrasings SET]
// covar eval --oracle RUN_DIR|CONFIG [--episodes N] [--replan-every K]
// covar sample RUN_DIR|CHECKPOINT --instruction TEXT [--episode K] [--seed S] [--out DIR]
//              [--control-rate HZ]
#include <fmt/format.h>

#include <cstdio>
#include <filesystem>
#include <fstream>

#include <unistd.h>

#include "apps/commands.h"
#include "core/error.h"
#include "core/file_io.h"
#include "data/generate.h"
#include "data/rollout.h"
#include "trainer/evaluate.h"

namespace covar::cli {
namespace fs = std::filesystem;

namespace {

// The dataset a config trains on, for its action statistics: data.path, or the simulator demos
// the config would generate, made in a temporary directory that is removed afterwards.
data::Dataset dataset_of_config(const RunConfig& rc) {
  data::DatasetOptions o;
  o.load_images = false;
  if (!rc.data.path.empty()) return data::open_dataset(rc.data.path, o);
  const fs::path tmp = fs::temp_directory_path() / fmt::format("covar-oracle-{}", ::getpid());
  struct Cleanup {
    fs::path p;
    ~Cleanup() {
      std::error_code ec;
      fs::remove_all(p, ec);
    }
  } cleanup{tmp};
  data::GenerateOptions g;
  g.out = (tmp / "data").string();
  g.episodes = rc.data.episodes;
  g.seed = rc.data.seed;
  g.tasks = rc.data.tasks;
  g.height = g.width = rc.data.resolution;
  g.sim.action_space = rc.data.action_space;
  g.sim.scenes = rc.data.scenes;
  fs::create_directories(tmp);
  data::generate_dataset(g);
  return data::open_dataset(g.out, o);
}

}  // namespace

void add_eval_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("eval", "Evaluate a run or checkpoint (video metrics, action error, success)");
  struct Opts {
    std::string path;
    int episodes = -1;
    int clips = 4;
    int replan_every = -1;
    std::string phrasings;
    bool oracle = false;
    std::vector<std::string> overrides;
  };
  auto o = std::make_shared<Opts>();
  cmd->add_option("run", o->path, "Run directory or checkpoint directory (with --oracle: or a config file)")->required();
  cmd->add_option("--episodes", o->episodes, "Fresh simulator scenes per task (default: the run's train.eval_episodes)");
  cmd->add_option("--clips", o->clips, "Validation clips for video and action metrics")->capture_default_str();
  cmd->add_option("--replan-every", o->replan_every, "Closed loop: control frames per plan, 0 = open loop (default: eval.replan_every)");
  cmd->add_option("--phrasings", o->phrasings, "both | train | held_out (default: eval.phrasings)")
      ->check(CLI::IsMember({"both", "train", "held_out"}));
  cmd->add_option("overrides", o->overrides, "With --oracle CONFIG: key=value overrides of the config");
  cmd->add_flag("--oracle", o->oracle,
                "Score the scripted expert's actions through the same action path (the ceiling a model can reach)");
  cmd->callback([o] {
    auto settings = [&](const RunConfig& rc) {
      EvalSettings es;
      es.clips = o->clips;
      es.episodes_per_task = o->episodes >= 0 ? o->episodes : rc.train.eval_episodes;
      es.seed = rc.seed;
      es.eval = rc.eval;
      if (o->replan_every >= 0) es.eval.replan_every = o->replan_every;
      if (!o->phrasings.empty()) es.eval.phrasings = o->phrasings;
      return es;
    };
    if (!o->overrides.empty() && !(o->oracle && fs::is_regular_file(o->path)))
      fail("key=value overrides are for --oracle CONFIG (a run is evaluated with its own config)");
    if (o->oracle) {
      const bool is_config = fs::is_regular_file(o->path);
      if (is_config) {
        const RunConfig rc = load_run_config(o->path, o->overrides);
        const data::Dataset ds = dataset_of_config(rc);
        const data::ClipSampler all(ds, rc.job.clip, data::Split::kAll);
        std::fputs(evaluate_oracle(rc, all.normalizer(), ds, settings(rc)).markdown().c_str(), stdout);
      } else {
        OpenedRun run = open_run(o->path);
        const EvalResult r = evaluate_oracle(run.config, run.runner->train_sampler().normalizer(),
                                             *run.dataset, settings(run.config));
        std::fputs(r.markdown().c_str(), stdout);
      }
      return;
    }
    OpenedRun run = open_run(o->path);
    EvalResult r = evaluate(*run.runner, *run.cotrain, run.refine.get(), settings(run.config));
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
      const data::Sim sim(run.dataset->sim_config());
      const data::SimState init = data::SimState::from_vector(clip.init_state, run.dataset->sim_joints);
      const auto& acts = s.refined.empty() ? s.raw_actions : s.refined_raw;
      data::ExecConfig exec;
      exec.action_stride = run.config.job.clip.action_stride;
      exec.binary_gripper = run.config.eval.binary_gripper;
      const data::RolloutResult rr = data::rollout(sim, data::find_task(clip.task), init, acts.data(), m.action_steps, exec);
      std::string csv = "time_s";
      for (int l = 0; l < m.action_dim; ++l) csv += fmt::format(",a{}", l);
      csv += "\n";
      const int L = m.action_dim;
      for (size_t r = 0; r < rr.controls.size() / size_t(L); ++r) {
        csv += fmt::format("{:.4f}", double(r) / o->control_rate);
        for (int l = 0; l < L; ++l) csv += fmt::format(",{}", rr.controls[r * L + l]);
        csv += "\n";
      }
      write_file_atomic(out / "actions_control.csv", csv);
    }
    std::printf("wrote %s (clip.png, clip.mp4, clip.csv%s)\n", out.c_str(),
                o->control_rate > 0 ? ", actions_control.csv" : "");
  });
}

}  // namespace covar::cli
