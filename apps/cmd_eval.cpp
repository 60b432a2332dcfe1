// covar eval RUN_DIR|CHECKPOINT [--episodes N] [--replan-every K] [--phrasings SET]
// covar eval --oracle RUN_DIR|CONFIG [--episodes N] [--replan-every K]
// covar eval BUNDLE [--episodes N] [--replan-every K] [--phrasings SET]   (rollout success only)
// covar sample RUN_DIR|CHECKPOINT|BUNDLE [--instruction TEXT]
//              [--episode K | --scene K | --image FILE --state V,V,...] [--seed S] [--out DIR]
//              [--control-rate HZ]
#include <fmt/format.h>

#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <optional>
#include <sstream>

#include <unistd.h>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "apps/commands.h"
#include "core/error.h"
#include "core/file_io.h"
#include "data/generate.h"
#include "data/numpy_io.h"
#include "data/preview.h"
#include "data/rollout.h"
#include "trainer/bundle.h"
#include "trainer/evaluate.h"

namespace covar::cli {
namespace fs = std::filesystem;

namespace {

// The dataset a config trains on, for its action statistics: data.path, or the simulator demos
// the config would generate, made in a temporary directory that is removed afterwards.
data::Dataset dataset_of_config(const RunConfig& rc) {
  data::DatasetOptions o;
  o.load_images = false;
  if (!rc.data_path.empty()) return data::open_dataset(rc.data_path, o);
  const fs::path tmp = fs::temp_directory_path() / fmt::format("covar-oracle-{}", ::getpid());
  struct Cleanup {
    fs::path p;
    ~Cleanup() {
      std::error_code ec;
      fs::remove_all(p, ec);
    }
  } cleanup{tmp};
  data::GenerateOptions g = rc.data.generate;
  g.out = (tmp / "data").string();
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
  cmd->add_option("run", o->path, "Run directory or checkpoint directory (with --oracle: or a config file)")
      ->required();
  cmd->add_option("--episodes", o->episodes,
                  "Fresh simulator scenes per task (default: the run's train.eval_episodes)");
  cmd->add_option("--clips", o->clips, "Validation clips for video and action metrics")->capture_default_str();
  cmd->add_option("--replan-every", o->replan_every,
                  "Closed loop: control frames per plan, 0 = open loop (default: eval.replan_every)");
  cmd->add_option("--phrasings", o->phrasings, "both | train | held_out (default: eval.phrasings)")
      ->check(CLI::IsMember({"both", "train", "held_out"}));
  overrides_arg(cmd->add_option("overrides", o->overrides, "With --oracle CONFIG: key=value overrides of the config"));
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
        const data::ClipSampler all(ds, rc.clip, data::Split::kAll);
        std::fputs(evaluate_oracle(rc, all.normalizer(), ds, settings(rc)).markdown().c_str(), stdout);
      } else {
        const auto policy = Policy::open(o->path);  // a run, a checkpoint or a bundle
        const EvalResult r =
            evaluate_oracle(policy->config(), policy->normalizer(), policy->layout(), settings(policy->config()));
        std::fputs(r.markdown().c_str(), stdout);
      }
      return;
    }
    if (is_bundle(o->path)) {
      // No dataset: rollout success on the bundle's simulator and scenes, printed, not written.
      const auto policy = Policy::open(o->path);
      if (!policy->sim())
        fail(
            "{}: the policy was not trained on simulator data: a bundle is evaluated by rollouts only (video "
            "and action metrics need the dataset: evaluate the run)",
            o->path);
      EvalResult r;
      evaluate_rollouts(policy->context(), policy->model(), policy->refine(), *policy->sim(),
                        settings(policy->config()), r);
      r.step = policy->step();
      r.stage = policy->stage();
      std::fputs(r.markdown().c_str(), stdout);
      std::printf("Weights: %s (weights_hash %016llx)\n", policy->weights().weights.c_str(),
                  static_cast<unsigned long long>(policy->weights().hash));
      return;
    }
    OpenedRun run = open_run(o->path);
    EvalResult r = evaluate(*run.runner, *run.cotrain, run.refine.get(), settings(run.config));
    r.step = run.step;
    r.stage = run.stage;
    // Beside the run's own evaluations, never over them (those are what training measured).
    const fs::path written = write_manual_eval(run.dir, r, run.weights);
    std::fputs(r.markdown().c_str(), stdout);
    std::printf("\nwritten: %s\n", written.c_str());
  });
}

namespace {

// "0.1,-0.2,1" -> floats; fails naming the option.
std::vector<float> parse_state(const std::string& text) {
  std::vector<float> out;
  std::stringstream ss(text);
  for (std::string item; std::getline(ss, item, ',');) {
    size_t used = 0;
    float v = 0;
    try {
      v = std::stof(item, &used);
    } catch (const std::exception&) {
      used = 0;
    }
    while (used < item.size() && std::isspace(static_cast<unsigned char>(item[used]))) ++used;
    if (item.empty() || used != item.size())
      fail("--state: '{}' is not a number (want V,V,... : the joint state)", item);
    out.push_back(v);
  }
  return out;
}

void write_npy(const fs::path& path, const std::vector<float>& v, int rows, int cols) {
  data::NpyArray a;
  a.descr = "<f4";
  a.shape = {rows, cols};
  a.data.resize(v.size() * sizeof(float));
  std::memcpy(a.data.data(), v.data(), a.data.size());
  const data::Bytes b = data::make_npy(a);
  write_file_atomic(path, std::string_view(reinterpret_cast<const char*>(b.data()), b.size()));
}

}  // namespace

void add_sample_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("sample", "Generate a clip and actions for an instruction");
  struct Opts {
    std::string path, instruction, out, image, state;
    int episode = -1, scene = -1;
    uint64_t seed = 0;
    double control_rate = 0;
  };
  auto o = std::make_shared<Opts>();
  cmd->add_option("run", o->path, "Run directory, checkpoint directory or policy bundle (covar export)")->required();
  cmd->add_option("--instruction", o->instruction, "What the robot should do (default with --scene: the scene's)");
  cmd->add_option("--episode", o->episode,
                  "Validation episode whose first frame and joint state start the clip (a run's default: 0)");
  cmd->add_option("--scene", o->scene,
                  "Evaluation scene K of the simulator (covar eval's scenes, training phrasings first) starts "
                  "the clip: its rendered frame and joint state");
  cmd->add_option("--image", o->image, "Start from this RGB image (PNG, JPEG; any size), with --state");
  cmd->add_option("--state", o->state, "The joint state a0 with --image: V,V,... (model.action_dim values, raw)");
  cmd->add_option("--seed", o->seed, "Sampling seed")->capture_default_str();
  cmd->add_option("--out", o->out, "Output directory (a run's default RUN/samples/manual-SEED; needed with a bundle)");
  cmd->add_option("--control-rate", o->control_rate,
                  "Also write the actions at the simulator's control rate (one row per frame) with "
                  "time stamps at HZ");
  cmd->callback([o] {
    if ((o->episode >= 0) + (o->scene >= 0) + !o->image.empty() > 1)
      fail("--episode, --scene and --image are alternatives: give one");
    if (o->image.empty() != o->state.empty()) fail("--image and --state go together (the frame and the joint state)");
    const auto policy = Policy::open(o->path);
    const ModelConfig& m = policy->config().model;
    const int H = m.height, W = m.width, T = m.action_steps, L = m.action_dim;
    if (policy->is_bundle() && o->out.empty())
      fail("--out DIR is needed with a bundle (nothing is written into a bundle)");
    const fs::path out =
        o->out.empty() ? policy->run()->dir.samples() / fmt::format("manual-{}", o->seed) : fs::path(o->out);
    // The start: a clip (a validation episode's, with ground truth), or a one-frame start without.
    data::Clip start;
    std::optional<data::SimState> init;
    const data::TaskSpec* task = nullptr;
    std::string instruction = o->instruction;
    std::vector<std::string> extra;  // files written beside the clip
    auto one_frame = [&](const cv::Mat& rgb, const std::vector<float>& state) {
      start.frames = 1, start.height = H, start.width = W, start.action_steps = T, start.action_dim = L;
      start.video.resize(size_t(3) * H * W);
      data::frame_to_tensor(rgb.data, rgb.rows, rgb.cols, H, W, start.video.data());
      start.actions = policy->normalised_state(state);
    };
    if (o->scene >= 0) {
      const data::EvalEpisode ep = policy->scene(o->scene);
      const data::Sim sim(policy->sim()->sim);
      cv::Mat rgb, bgr;
      sim.render(ep.init, policy->sim()->render_height, policy->sim()->render_width, rgb);
      const std::vector<double> held = sim.action_of(ep.init);
      const std::vector<float> state(held.begin(), held.end());
      one_frame(rgb, state);
      init = ep.init;
      task = ep.task;
      if (instruction.empty()) instruction = ep.instruction;
      fs::create_directories(out);
      cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
      data::write_png(out / "observation.png", bgr);
      std::string line;
      for (float v : state) line += fmt::format("{}{}", line.empty() ? "" : ",", v);
      write_file_atomic(out / "state.csv", line + "\n");
      extra = {"observation.png", "state.csv"};
    } else if (!o->image.empty()) {
      const cv::Mat bgr = cv::imread(o->image, cv::IMREAD_COLOR);
      if (bgr.empty()) fail("{}: cannot read the image (--image takes PNG, JPEG, ...)", o->image);
      cv::Mat rgb;
      cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
      one_frame(rgb, parse_state(o->state));
    } else {
      OpenedRun* run = policy->run();
      if (!run)
        fail("{}: a bundle has no dataset: start from --scene K (simulator policies) or --image FILE --state V,V,...",
             o->path);
      const data::ClipSampler val(*run->dataset, run->config.clip, data::Split::kVal);
      const data::ClipSampler& src = val.episodes().empty() ? run->runner->train_sampler() : val;
      const int k = std::max(0, o->episode);
      if (k >= int(src.episodes().size()))
        fail("--episode {}: the run has {} validation episodes (0..{})", k, src.episodes().size(),
             src.episodes().size() - 1);
      start = src.clip_at(src.episodes()[size_t(k)], 0);
      if (run->dataset->sim_joints > 0 && !start.init_state.empty()) {
        init = data::SimState::from_vector(start.init_state, run->dataset->sim_joints);
        task = &data::find_task(start.task);
      }
    }
    if (instruction.empty()) fail("--instruction TEXT is needed (only --scene has an instruction of its own)");
    fs::create_directories(out);
    const SampledClip s =
        sample_clip(policy->context(), policy->model(), policy->refine(), start, instruction, o->seed);
    write_sampled_clip(out / "clip", m, policy->layout(), start, s);
    write_npy(out / "actions.npy", s.raw_actions, T, L);
    if (!s.refined_raw.empty()) write_npy(out / "actions_refined.npy", s.refined_raw, T, L);
    if (o->control_rate > 0) {
      const auto& acts = s.refined.empty() ? s.raw_actions : s.refined_raw;
      data::ExecConfig exec;
      exec.action_stride = policy->config().clip.action_stride;
      exec.binary_gripper = policy->config().eval.binary_gripper;
      // Executed in the simulator from the start's state when there is one (the commands sent,
      // hold frames included); else the plan brought to the control rate.
      std::vector<double> controls;
      if (init && task && policy->sim()) {
        const data::Sim sim(policy->sim()->sim);
        controls = data::rollout(sim, *task, *init, acts.data(), T, exec).controls;
      } else {
        data::SmoothingSpline spline;
        controls = data::plan_to_controls(acts.data(), T, L, exec, spline);
      }
      std::string csv = "time_s";
      for (int l = 0; l < L; ++l) csv += fmt::format(",a{}", l);
      csv += "\n";
      for (size_t r = 0; r < controls.size() / size_t(L); ++r) {
        csv += fmt::format("{:.4f}", double(r) / o->control_rate);
        for (int l = 0; l < L; ++l) csv += fmt::format(",{}", controls[r * L + l]);
        csv += "\n";
      }
      write_file_atomic(out / "actions_control.csv", csv);
    }
    std::string files = "clip.png, clip.mp4, clip.csv, actions.npy";
    if (!s.refined_raw.empty()) files += ", actions_refined.npy";
    for (const auto& f : extra) files += ", " + f;
    if (o->control_rate > 0) files += ", actions_control.csv";
    std::printf("wrote %s (%s)\n", out.c_str(), files.c_str());
  });
}

}  // namespace covar::cli
