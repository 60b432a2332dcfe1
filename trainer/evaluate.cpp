#include "trainer/evaluate.h"

#include <fmt/format.h>

#include <algorithm>
#include <ctime>

#include <cmath>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>
#include <set>

#include "checkpoints/checkpoint.h"
#include "checkpoints/init_from.h"
#include "checkpoints/weights_hash.h"
#include "core/error.h"
#include "core/rng.h"
#include "data/preview.h"
#include "data/rollout.h"
#include "data/video.h"
#include "model/layers.h"
#include "optim/ema.h"

namespace covar {
namespace fs = std::filesystem;

SuccessCount total(const SuccessTable& t) {
  SuccessCount all;
  for (const auto& [g, c] : t) all.successes += c.successes, all.trials += c.trials;
  return all;
}

nlohmann::json EvalResult::to_json() const {
  nlohmann::json j = {{"step", step},
                      {"stage", stage},
                      {"video_clips", video_clips},
                      {"psnr", psnr},
                      {"ssim", ssim},
                      {"action_mse", action_mse},
                      {"action_l1", action_l1},
                      {"action_mse_raw", action_mse_raw},
                      {"action_l1_raw", action_l1_raw},
                      {"mode", mode}};
  if (oracle) j["oracle"] = true;
  if (image_sensitivity) j["image_sensitivity"] = *image_sensitivity;
  if (instruction_sensitivity) j["instruction_sensitivity"] = *instruction_sensitivity;
  if (refined_error)
    j["action_error_refined"] = {{"mse", refined_error->mse},
                                 {"l1", refined_error->l1},
                                 {"mse_raw", refined_error->mse_raw},
                                 {"l1_raw", refined_error->l1_raw}};
  auto table = [](const SuccessTable& m) {
    nlohmann::json t = nlohmann::json::object();
    for (const auto& [g, c] : m) t[g] = {{"successes", c.successes}, {"trials", c.trials}, {"rate", c.rate()}};
    const SuccessCount a = total(m);
    t["all"] = {{"successes", a.successes}, {"trials", a.trials}, {"rate", a.rate()}};
    return t;
  };
  auto sets = [&](const std::map<std::string, SuccessTable>& by_set) {
    nlohmann::json o = nlohmann::json::object();
    for (const auto& [set, t] : by_set) o[set] = table(t);
    return o;
  };
  j["success"] = sets(success);
  if (!success_refined.empty()) j["success_refined"] = sets(success_refined);
  return j;
}

nlohmann::json EvalResult::metrics_line() const {
  nlohmann::json j = {{"step", step}, {"stage", stage}, {"eval", true}};
  auto add = [&](const std::string& prefix, const std::map<std::string, SuccessTable>& by_set) {
    for (const auto& [set, t] : by_set) {
      j[prefix + "_" + set] = total(t).rate();
      for (const auto& [g, c] : t) j[prefix + "_" + set + "/" + g] = c.rate();
    }
  };
  add("success", success);
  add("success_refined", success_refined);
  if (image_sensitivity) j["image_sensitivity"] = *image_sensitivity;
  if (instruction_sensitivity) j["instruction_sensitivity"] = *instruction_sensitivity;
  return j;
}

std::string EvalResult::markdown() const {
  std::string s = oracle ? fmt::format("## Oracle: the expert's actions through the action path ({})\n\n", mode)
                         : fmt::format("## Evaluation at step {} ({}, {})\n\n", step, stage, mode);
  // Columns: each phrasing set, then each again with refinement.
  std::vector<std::pair<std::string, const SuccessTable*>> cols;
  auto label = [](const std::string& set) {
    return set == kPhrasingTrain ? std::string("training phrasings") : std::string("held-out phrasings");
  };
  for (const char* set : {kPhrasingTrain, kPhrasingHeldOut})
    if (success.count(set)) cols.emplace_back(label(set), &success.at(set));
  for (const char* set : {kPhrasingTrain, kPhrasingHeldOut})
    if (success_refined.count(set)) cols.emplace_back(label(set) + ", refined", &success_refined.at(set));
  std::set<std::string> groups;
  for (const auto& c : cols)
    for (const auto& [g, n] : *c.second) groups.insert(g);
  s += "| task group |";
  for (const auto& c : cols) s += " " + c.first + " |";
  s += "\n|---|";
  for (size_t i = 0; i < cols.size(); ++i) s += "---|";
  s += "\n";
  auto cell = [](const SuccessCount& c) { return fmt::format(" {:.2f} ({}/{}) |", c.rate(), c.successes, c.trials); };
  for (const std::string& g : groups) {
    s += "| " + g + " |";
    for (const auto& c : cols) s += c.second->count(g) ? cell(c.second->at(g)) : std::string(" – |");
    s += "\n";
  }
  s += "| **all** |";
  for (const auto& c : cols) {
    const SuccessCount a = total(*c.second);
    s += fmt::format(" **{:.2f}** ({}/{}) |", a.rate(), a.successes, a.trials);
  }
  s += "\n\n";
  if (!oracle && video_clips > 0)
    s += fmt::format(
        "| video PSNR | video SSIM | action MSE | action L1 | action MSE (raw) | action L1 (raw) |\n"
        "|---|---|---|---|---|---|\n| {:.2f} dB | {:.3f} | {:.4f} | {:.4f} | {:.5f} | {:.4f} |\n"
        "\n({} validation clips; success over fresh scenes, each with a training and a held-out phrasing)\n",
        psnr, ssim, action_mse, action_l1, action_mse_raw, action_l1_raw, video_clips);
  if (!oracle && image_sensitivity)
    s += fmt::format(
        "\nImage sensitivity {:.2f} (action change when the condition frame is another clip's, over the "
        "demonstrations' own difference; 0 = the image is ignored)\n",
        *image_sensitivity);
  if (!oracle && instruction_sensitivity)
    s += fmt::format(
        "\nInstruction sensitivity {:.2f} (the same with another clip's instruction; 0 = the instruction "
        "is ignored)\n",
        *instruction_sensitivity);
  if (!oracle && refined_error)
    s += fmt::format("\nRefined actions on the same clips: MSE {:.4f}, L1 {:.4f}, MSE (raw) {:.5f}, L1 (raw) {:.4f}\n",
                     refined_error->mse, refined_error->l1, refined_error->mse_raw, refined_error->l1_raw);
  return s;
}

namespace {

// (F, 3, H, W) in [-1, 1] -> one frame as an 8-bit RGB image.
cv::Mat frame_image(const std::vector<float>& video, int f, int H, int W) {
  cv::Mat img(H, W, CV_8UC3);
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x)
      for (int c = 0; c < 3; ++c) {
        const float v = video[((size_t(f) * 3 + c) * H + y) * W + x];
        img.at<cv::Vec3b>(y, x)[c] = cv::saturate_cast<uint8_t>((v + 1.0f) * 127.5f);
      }
  return img;
}

// SSIM (Wang et al. 2004) on [0, 1] images with an 11×11 Gaussian window, σ = 1.5.
double ssim_channel(const cv::Mat& a, const cv::Mat& b) {
  const double C1 = 0.01 * 0.01, C2 = 0.03 * 0.03;
  cv::Mat mu_a, mu_b, aa, bb, ab;
  cv::GaussianBlur(a, mu_a, cv::Size(11, 11), 1.5);
  cv::GaussianBlur(b, mu_b, cv::Size(11, 11), 1.5);
  cv::GaussianBlur(a.mul(a), aa, cv::Size(11, 11), 1.5);
  cv::GaussianBlur(b.mul(b), bb, cv::Size(11, 11), 1.5);
  cv::GaussianBlur(a.mul(b), ab, cv::Size(11, 11), 1.5);
  const cv::Mat va = aa - mu_a.mul(mu_a), vb = bb - mu_b.mul(mu_b), cov = ab - mu_a.mul(mu_b);
  const cv::Mat num = (2 * mu_a.mul(mu_b) + C1).mul(2 * cov + C2);
  const cv::Mat den = (mu_a.mul(mu_a) + mu_b.mul(mu_b) + C1).mul(va + vb + C2);
  cv::Mat q;
  cv::divide(num, den, q);
  return cv::mean(q)[0];
}

// Frames 1..F-1 of two clips: PSNR (dB, data range 1) and mean SSIM over frames and channels.
std::pair<double, double> video_metrics(const std::vector<float>& gen, const std::vector<float>& gt, int F, int H,
                                        int W) {
  double se = 0, ssim = 0;
  int64_t n = 0;
  for (int f = 1; f < F; ++f)
    for (int c = 0; c < 3; ++c) {
      cv::Mat a(H, W, CV_64F), b(H, W, CV_64F);
      for (int y = 0; y < H; ++y)
        for (int x = 0; x < W; ++x) {
          const size_t i = ((size_t(f) * 3 + c) * H + y) * W + x;
          a.at<double>(y, x) = std::clamp((gen[i] + 1.0) / 2.0, 0.0, 1.0);
          b.at<double>(y, x) = (gt[i] + 1.0) / 2.0;
          se += (a.at<double>(y, x) - b.at<double>(y, x)) * (a.at<double>(y, x) - b.at<double>(y, x));
          ++n;
        }
      ssim += ssim_channel(a, b);
    }
  const double mse = se / double(n);
  return {10.0 * std::log10(1.0 / std::max(mse, 1e-12)), ssim / double((F - 1) * 3)};
}

struct Generated {
  std::vector<float> video;    // (F, 3, H, W)
  std::vector<float> actions;  // (T, L) normalised
};

// The sampling seeds of requests 0..n-1 of round `round` (a closed-loop episode's k-th plan).
std::vector<uint64_t> sample_seeds(uint64_t seed, int round, size_t n) {
  std::vector<uint64_t> s(n);
  for (size_t i = 0; i < n; ++i) s[i] = CounterRng(seed, RngStream::kSampler, 9, uint64_t(round), i).draw(0);
  return s;
}

std::string mode_text(const EvalConfig& e) {
  return e.replan_every > 0 ? fmt::format("closed loop, replanning every {} frames", e.replan_every) : "open loop";
}

data::ExecConfig exec_config(const EvalConfig& e, int action_stride) {
  data::ExecConfig x;
  x.action_stride = action_stride;
  x.replan_every = e.replan_every;
  x.max_frames = e.max_frames;
  x.hold_frames = e.hold_frames >= 0 ? e.hold_frames : action_stride * 4;
  x.binary_gripper = e.binary_gripper;
  return x;
}

void tally(const EvalScenes& sc, const std::vector<data::RolloutResult>& res, bool refined, EvalResult& r) {
  auto& out = refined ? r.success_refined : r.success;
  for (size_t i = 0; i < res.size(); ++i) {
    const data::EvalEpisode& ep = sc.episodes[i];
    SuccessCount& c = out[sc.set[i]][data::group_name(ep.task->group)];
    c.trials++;
    c.successes += res[i].success ? 1 : 0;
    r.episodes.push_back({{"set", sc.set[i]},
                          {"refined", refined},
                          {"task", ep.task->name},
                          {"group", data::group_name(ep.task->group)},
                          {"instruction", ep.instruction},
                          {"success", res[i].success},
                          {"success_frame", res[i].success_frame},
                          {"frames", res[i].frames},
                          {"plans", res[i].plans},
                          {"init_state", ep.init.to_vector()},
                          {"final_state", res[i].final_state.to_vector()},
                          {"controls", res[i].controls}});
  }
}

std::vector<std::string> eval_tasks(const data::ClipConfig& clip) {
  std::vector<std::string> tasks;
  for (const auto& t : data::all_tasks()) tasks.push_back(t.name);
  return clip.tasks.empty() ? tasks : data::expand_tasks(clip.tasks);
}

// One batch of sampling requests from observations, states and instructions.
std::vector<Generated> generate(const SamplingContext& ctx, CovarModel<float>& model,
                                const std::vector<std::vector<float>>& first_frames,  // (3, H, W)
                                const std::vector<std::vector<float>>& a0,            // (L) normalised
                                const std::vector<std::string>& texts, const std::vector<uint64_t>& seeds) {
  const ModelConfig& m = ctx.job.model;
  const int Lt = m.text.tokens;
  std::vector<std::vector<float>> tok, pre;
  std::vector<std::vector<int32_t>> ids;
  std::vector<std::vector<uint8_t>> masks;
  std::vector<SampleRequest> reqs;
  for (size_t i = 0; i < first_frames.size(); ++i) {
    tok.emplace_back(size_t(m.tokens_per_frame()) * m.patch_dim());
    patchify(PatchGrid{1, 1, m.channels, m.height, m.width, m.patch}, first_frames[i].data(), tok.back().data());
    ids.emplace_back(Lt);
    masks.emplace_back(Lt);
    pre.push_back(ctx.encode(texts[i], ids.back().data(), masks.back().data()));
  }
  for (size_t i = 0; i < first_frames.size(); ++i)
    reqs.push_back({tok[i].data(), a0[i].data(), ids[i].data(), masks[i].data(),
                    pre[i].empty() ? nullptr : pre[i].data(), seeds[i]});
  const auto res = flow_sample(model, ctx.job.flow, ctx.job.sample, reqs);
  std::vector<Generated> out;
  for (const auto& r : res) {
    Generated g;
    g.video.resize(size_t(m.frames) * m.channels * m.height * m.width);
    unpatchify(PatchGrid{1, m.frames, m.channels, m.height, m.width, m.patch}, r.video.data(), g.video.data());
    g.actions = r.actions;
    out.push_back(std::move(g));
  }
  return out;
}

std::vector<float> refine_actions(const SamplingContext& ctx, RefineModel<float>& refine,
                                  const std::vector<float>& first_frame, const std::vector<float>& coarse,
                                  const std::string& text) {
  const ModelConfig& m = ctx.job.model;
  std::vector<float> tok(size_t(m.tokens_per_frame()) * m.patch_dim());
  patchify(PatchGrid{1, 1, m.channels, m.height, m.width, m.patch}, first_frame.data(), tok.data());
  std::vector<int32_t> ids(m.text.tokens);
  std::vector<uint8_t> mask(m.text.tokens);
  ctx.tokenizer.encode(text, m.text.tokens, ids.data(), mask.data());
  refine.forward(1, coarse.data(), tok.data(), ids.data(), mask.data());
  return std::vector<float>(refine.refined().begin(), refine.refined().end());
}

}  // namespace

EvalResult evaluate(JobRunner& runner, CovarModel<float>& model, RefineModel<float>* refine, const EvalSettings& st) {
  const SamplingContext ctx = sampling_context(runner);
  const ModelConfig& m = runner.config().model;
  const data::Dataset& ds = runner.dataset();
  const int T = m.action_steps, L = m.action_dim, F = m.frames, H = m.height, W = m.width;
  EvalResult r;
  // Video and action metrics on validation clips (episode start).
  data::ClipSampler val(ds, runner.config().clip, data::Split::kVal);
  const auto& veps = val.episodes().empty() ? runner.train_sampler().episodes() : val.episodes();
  const data::ClipSampler& src = val.episodes().empty() ? runner.train_sampler() : val;
  std::vector<data::Clip> clips;
  for (int i = 0; i < std::min<int>(st.clips, int(veps.size())); ++i)
    clips.push_back(src.clip_at(veps[size_t(int64_t(i) * veps.size() / std::min<int>(st.clips, int(veps.size())))], 0));
  if (!clips.empty()) {
    std::vector<std::vector<float>> ff, a0;
    std::vector<std::string> texts;
    for (const auto& c : clips) {
      ff.emplace_back(c.video.begin(), c.video.begin() + size_t(3) * H * W);
      a0.emplace_back(c.actions.begin(), c.actions.begin() + L);
      texts.push_back(c.instruction);
    }
    const auto gen = generate(ctx, model, ff, a0, texts, sample_seeds(st.seed, 0, clips.size()));
    if (clips.size() >= 2) {
      std::vector<std::vector<float>> swapped(ff.size());
      for (size_t i = 0; i < ff.size(); ++i) swapped[i] = ff[(i + 1) % ff.size()];
      const auto other = generate(ctx, model, swapped, a0, texts, sample_seeds(st.seed, 0, clips.size()));
      double moved = 0, differ = 0;
      for (size_t i = 0; i < clips.size(); ++i)
        for (size_t k = size_t(L); k < gen[i].actions.size(); ++k) {
          moved += std::abs(gen[i].actions[k] - other[i].actions[k]);
          differ += std::abs(clips[i].actions[k] - clips[(i + 1) % clips.size()].actions[k]);
        }
      if (differ > 0) r.image_sensitivity = moved / differ;
      // Each clip with the instruction of the next clip that has a different one.
      std::vector<std::string> told(texts.size());
      std::vector<size_t> partner(texts.size(), texts.size());
      for (size_t i = 0; i < texts.size(); ++i)
        for (size_t d = 1; d < texts.size() && partner[i] == texts.size(); ++d)
          if (texts[(i + d) % texts.size()] != texts[i]) partner[i] = (i + d) % texts.size();
      for (size_t i = 0; i < texts.size(); ++i) told[i] = partner[i] < texts.size() ? texts[partner[i]] : texts[i];
      if (std::any_of(partner.begin(), partner.end(), [&](size_t p) { return p < texts.size(); })) {
        const auto retold = generate(ctx, model, ff, a0, told, sample_seeds(st.seed, 0, clips.size()));
        double tmoved = 0, tdiffer = 0;
        for (size_t i = 0; i < clips.size(); ++i) {
          if (partner[i] == texts.size()) continue;
          for (size_t k = size_t(L); k < gen[i].actions.size(); ++k) {
            tmoved += std::abs(gen[i].actions[k] - retold[i].actions[k]);
            tdiffer += std::abs(clips[i].actions[k] - clips[partner[i]].actions[k]);
          }
        }
        if (tdiffer > 0) r.instruction_sensitivity = tmoved / tdiffer;
      }
    }
    double psnr = 0, ssim = 0;
    ActionError coarse, refined;
    const auto& norm = runner.train_sampler().normalizer();
    auto add = [&](ActionError& acc, const std::vector<float>& acts, const data::Clip& c) {
      std::vector<float> raw(size_t(T) * L);
      norm.denormalize(acts.data(), raw.data(), T);
      for (int t = 1; t < T; ++t)
        for (int l = 0; l < L; ++l) {
          const size_t k = size_t(t) * L + l;
          const double e = acts[k] - c.actions[k], er = raw[k] - c.raw_actions[k];
          acc.mse += e * e, acc.l1 += std::abs(e), acc.mse_raw += er * er, acc.l1_raw += std::abs(er);
        }
    };
    for (size_t i = 0; i < clips.size(); ++i) {
      const auto [p, s] = video_metrics(gen[i].video, clips[i].video, F, H, W);
      psnr += p, ssim += s;
      add(coarse, gen[i].actions, clips[i]);
      if (refine) add(refined, refine_actions(ctx, *refine, ff[i], gen[i].actions, texts[i]), clips[i]);
    }
    const double n = double(clips.size()), na = n * (T - 1) * L;
    r.video_clips = int(clips.size());
    r.psnr = psnr / n, r.ssim = ssim / n;
    r.action_mse = coarse.mse / na, r.action_l1 = coarse.l1 / na;
    r.action_mse_raw = coarse.mse_raw / na, r.action_l1_raw = coarse.l1_raw / na;
    if (refine)
      r.refined_error = ActionError{refined.mse / na, refined.l1 / na, refined.mse_raw / na, refined.l1_raw / na};
  }
  // Rollout success on fresh scenes, by phrasing set and task group.
  r.mode = mode_text(st.eval);
  if (ds.sim_joints > 0) evaluate_rollouts(ctx, model, refine, sim_setup(ds, runner.config().clip), st, r);
  return r;
}

SimSetup sim_setup(const data::Dataset& ds, const data::ClipConfig& clip) {
  COVAR_ASSERT(ds.sim_joints > 0, "sim_setup of non-simulator data");
  SimSetup s;
  s.sim = ds.sim_config();
  s.render_height = ds.episodes.empty() ? clip.height : ds.episodes[0].height;
  s.render_width = ds.episodes.empty() ? clip.width : ds.episodes[0].width;
  s.tasks = data::expand_tasks(eval_tasks(clip));
  return s;
}

EvalScenes eval_scenes(const data::Sim& sim, const std::vector<std::string>& tasks, uint64_t seed, int per_task,
                       const std::string& phrasings) {
  EvalScenes sc;
  for (const char* set : {kPhrasingTrain, kPhrasingHeldOut}) {
    if (phrasings != "both" && phrasings != set) continue;
    for (auto& e : data::make_eval_episodes(sim, tasks, seed, per_task, std::string(set) == kPhrasingHeldOut)) {
      sc.episodes.push_back(std::move(e));
      sc.set.push_back(set);
    }
  }
  return sc;
}

void evaluate_rollouts(const SamplingContext& ctx, CovarModel<float>& model, RefineModel<float>* refine,
                       const SimSetup& setup, const EvalSettings& st, EvalResult& r) {
  const ModelConfig& m = ctx.job.model;
  const int T = m.action_steps, L = m.action_dim, H = m.height, W = m.width;
  r.mode = mode_text(st.eval);
  if (st.episodes_per_task <= 0) return;
  const data::Sim sim(setup.sim);
  const EvalScenes sc = eval_scenes(sim, setup.tasks, st.seed, st.episodes_per_task, st.eval.phrasings);
  const int rh = setup.render_height, rw = setup.render_width;
  const auto& norm = ctx.norm;
  auto planner = [&](bool refined) -> data::Planner {
    return [&, refined](int round, const std::vector<int>& which, const std::vector<data::SimState>& states,
                        std::vector<std::vector<float>>& plans) {
      constexpr size_t kChunk = 32;  // requests generated together
      const std::vector<uint64_t> all_seeds = sample_seeds(st.seed + 1, round, sc.episodes.size());
      for (size_t c0 = 0; c0 < which.size(); c0 += kChunk) {
        const size_t c1 = std::min(which.size(), c0 + kChunk);
        std::vector<std::vector<float>> ff, a0;
        std::vector<std::string> texts;
        std::vector<uint64_t> seeds;
        for (size_t j = c0; j < c1; ++j) {
          ff.push_back(data::observation(sim, states[j], rh, rw, H, W));
          const std::vector<double> held = sim.action_of(states[j]);  // row 0 = a0, the state
          std::vector<float> raw(held.begin(), held.end()), nrm(L);
          norm.normalize(raw.data(), nrm.data(), 1);
          a0.push_back(nrm);
          texts.push_back(sc.episodes[size_t(which[j])].instruction);
          seeds.push_back(all_seeds[size_t(which[j])]);
        }
        const auto gen = generate(ctx, model, ff, a0, texts, seeds);
        for (size_t j = c0; j < c1; ++j) {
          const std::vector<float> acts =
              refined ? refine_actions(ctx, *refine, ff[j - c0], gen[j - c0].actions, texts[j - c0])
                      : gen[j - c0].actions;
          plans[j].resize(size_t(T) * L);
          norm.denormalize(acts.data(), plans[j].data(), T);
        }
      }
    };
  };
  const data::ExecConfig exec = exec_config(st.eval, ctx.job.clip.action_stride);
  tally(sc, data::run_episodes(sim, sc.episodes, T, exec, planner(false)), false, r);
  if (refine) tally(sc, data::run_episodes(sim, sc.episodes, T, exec, planner(true)), true, r);
}

EvalResult evaluate_oracle(const RunConfig& rc, const data::ActionNormalizer& norm, const data::Dataset& ds,
                           const EvalSettings& st) {
  if (ds.sim_joints <= 0) fail("the oracle needs simulator data (the dataset has no simulator states)");
  const data::ClipConfig& clip = rc.clip;
  const data::Sim sim(ds.sim_config());
  const int T = clip.action_steps, L = sim.action_dim();
  if (norm.dims() != L) fail("the oracle: {} action dims in the normaliser, the simulator has {}", norm.dims(), L);
  EvalResult r;
  r.oracle = true;
  r.mode = mode_text(st.eval);
  const EvalScenes sc = eval_scenes(sim, eval_tasks(clip), st.seed, st.episodes_per_task, st.eval.phrasings);
  // Each episode's demo from its initial state; a plan made after `round` rounds of closed loop
  // starts at the demo frame that many control frames in, as a training clip starting there would
  // (the scripted expert is not reactive: rerun from a mid-task state it starts the task over).
  std::vector<std::vector<float>> demos(sc.episodes.size());
  std::vector<int> demo_frames(sc.episodes.size());
  for (size_t i = 0; i < sc.episodes.size(); ++i) {
    const data::Demo d = data::run_expert(sim, *sc.episodes[i].task, sc.episodes[i].init);
    for (const auto& row : d.actions)
      for (double v : row) demos[i].push_back(float(v));
    demo_frames[i] = int(d.actions.size());
  }
  const data::Planner expert = [&](int round, const std::vector<int>& which, const std::vector<data::SimState>& states,
                                   std::vector<std::vector<float>>& plans) {
    for (size_t j = 0; j < which.size(); ++j) {
      const size_t i = size_t(which[j]);
      const int t0 = std::min(demo_frames[i] - 1, round * st.eval.replan_every);
      std::vector<float> raw(size_t(T) * L), nrm(raw.size());
      data::clip_action_rows(demos[i].data(), demo_frames[i], L, t0, T, clip.action_stride, raw.data());
      const std::vector<double> held = sim.action_of(states[j]);  // row 0 = a0, the state
      std::copy(held.begin(), held.end(), raw.begin());
      norm.normalize(raw.data(), nrm.data(), T);
      plans[j].resize(raw.size());
      norm.denormalize(nrm.data(), plans[j].data(), T);
    }
  };
  tally(sc, data::run_episodes(sim, sc.episodes, T, exec_config(st.eval, clip.action_stride), expert), false, r);
  return r;
}

SamplingContext sampling_context(const JobRunner& runner) {
  return {runner.config(), runner.tokenizer(), runner.train_sampler().normalizer(), runner.text_embeddings(),
          runner.config().text_embeddings};
}

std::vector<float> SamplingContext::encode(const std::string& text, int32_t* ids, uint8_t* mask) const {
  tokenizer.encode(text, job.model.text.tokens, ids, mask);
  if (!text_embeddings) return {};
  return precomputed_text(*text_embeddings, text_embeddings_file, job.model.text, text, mask);
}

SampledClip sample_actions(const SamplingContext& ctx, CovarModel<float>& model, RefineModel<float>* refine,
                           const std::vector<float>& ff, const std::vector<float>& a0, const std::string& instruction,
                           uint64_t seed) {
  const ModelConfig& m = ctx.job.model;
  const int T = m.action_steps, L = m.action_dim;
  COVAR_ASSERT(ff.size() == size_t(3) * m.height * m.width && a0.size() == size_t(L));
  auto gen = generate(ctx, model, {ff}, {a0}, {instruction}, sample_seeds(seed, 0, 1));
  SampledClip s;
  s.video = std::move(gen[0].video);
  s.actions = std::move(gen[0].actions);
  s.instruction = instruction;
  s.raw_actions.resize(size_t(T) * L);
  ctx.norm.denormalize(s.actions.data(), s.raw_actions.data(), T);
  if (refine) {
    s.refined = refine_actions(ctx, *refine, ff, s.actions, instruction);
    s.refined_raw.resize(size_t(T) * L);
    ctx.norm.denormalize(s.refined.data(), s.refined_raw.data(), T);
  }
  return s;
}

SampledClip sample_clip(const SamplingContext& ctx, CovarModel<float>& model, RefineModel<float>* refine,
                        const data::Clip& start, const std::string& instruction, uint64_t seed) {
  const ModelConfig& m = ctx.job.model;
  const std::vector<float> ff(start.video.begin(), start.video.begin() + size_t(3) * m.height * m.width);
  const std::vector<float> a0(start.actions.begin(), start.actions.begin() + m.action_dim);
  return sample_actions(ctx, model, refine, ff, a0, instruction, seed);
}

void write_sampled_clip(const fs::path& base_path, const ModelConfig& m, const data::Dataset& ds, const data::Clip& gt,
                        const SampledClip& s) {
  const int F = m.frames, H = m.height, W = m.width, T = m.action_steps, L = m.action_dim;
  const int tile = std::max(96, H * 2);
  const auto gen_path = data::action_path(s.raw_actions.data(), T, L, ds, tile, tile);
  // A start without ground truth (a scene or an image) has one frame and no raw actions.
  const bool has_gt = gt.raw_actions.size() == size_t(T) * L;
  const int gt_frames = int(gt.video.size() / (size_t(3) * H * W));
  const auto gt_path =
      has_gt ? data::action_path(gt.raw_actions.data(), T, L, ds, tile, tile) : std::vector<cv::Point2f>{};
  // Row 0: ground-truth frames; row 1: generated frames; both with both trajectories
  // (generated blue, ground truth red; the images here are RGB).
  cv::Mat sheet(2 * tile, F * tile, CV_8UC3, cv::Scalar(255, 255, 255));
  std::vector<cv::Mat> video_frames;
  for (int f = 0; f < F; ++f)
    for (int row = 0; row < 2; ++row) {
      if (row == 0 && f >= gt_frames) continue;
      cv::Mat img = frame_image(row == 0 ? gt.video : s.video, f, H, W), big;
      cv::resize(img, big, cv::Size(tile, tile), 0, 0, cv::INTER_NEAREST);
      const int cur = std::min(T - 1, int(int64_t(f) * (T - 1) / std::max(1, F - 1)));
      data::draw_path(big, gt_path, cv::Scalar(220, 30, 30), cur);
      data::draw_path(big, gen_path, cv::Scalar(30, 60, 230), cur);
      big.copyTo(sheet(cv::Rect(f * tile, row * tile, tile, tile)));
      if (row == 1) video_frames.push_back(big);
    }
  const std::string base = base_path.string();
  cv::Mat bgr;
  cv::cvtColor(sheet, bgr, cv::COLOR_RGB2BGR);
  data::write_png(base + ".png", bgr);
  // H.264, so the run report can show it (data/video.h; a fallback or a failure logs one line).
  cv::VideoWriter vw = data::open_mp4(base + ".mp4", 4.0, cv::Size(tile, tile));
  if (vw.isOpened())
    for (auto& fr : video_frames) {
      cv::cvtColor(fr, bgr, cv::COLOR_RGB2BGR);
      vw.write(bgr);
    }
  std::string csv = "row";
  for (int l = 0; l < L; ++l) csv += fmt::format(",a{}", l);
  if (!s.refined_raw.empty())
    for (int l = 0; l < L; ++l) csv += fmt::format(",refined_a{}", l);
  csv += "\n";
  for (int t = 0; t < T; ++t) {
    csv += std::to_string(t);
    for (int l = 0; l < L; ++l) csv += fmt::format(",{:.6f}", s.raw_actions[size_t(t) * L + l]);
    if (!s.refined_raw.empty())
      for (int l = 0; l < L; ++l) csv += fmt::format(",{:.6f}", s.refined_raw[size_t(t) * L + l]);
    csv += "\n";
  }
  write_file_atomic(base + ".csv", csv);
  write_file_atomic(base + ".txt", s.instruction + "\n");
}

void write_samples(const RunDir& dir, JobRunner& runner, CovarModel<float>& model, int64_t step, int episodes) {
  data::ClipSampler val(runner.dataset(), runner.config().clip, data::Split::kVal);
  const data::ClipSampler& src = val.episodes().empty() ? runner.train_sampler() : val;
  const int n = std::min<int>(episodes, int(src.episodes().size()));
  for (int i = 0; i < n; ++i) {
    const data::Clip clip = src.clip_at(src.episodes()[size_t(i)], 0);
    const SampledClip s =
        sample_clip(sampling_context(runner), model, nullptr, clip, clip.instruction, 7 + uint64_t(i));
    write_sampled_clip(dir.samples() / fmt::format("step-{:08d}-{}", step, i), runner.config().model, runner.dataset(),
                       clip, s);
  }
}

nlohmann::json EvaluatedWeights::to_json() const {
  nlohmann::json j = {{"weights", weights}, {"weights_hash", fmt::format("{:016x}", hash)}};
  if (!refine_weights.empty()) {
    j["refine_weights"] = refine_weights;
    j["refine_weights_hash"] = fmt::format("{:016x}", refine_hash);
  }
  return j;
}

namespace {
// base.json, base.md and base-episodes.jsonl in `into`; returns the JSON and Markdown texts.
std::pair<std::string, std::string> write_eval_files(const fs::path& into, const std::string& base, const EvalResult& r,
                                                     const EvaluatedWeights& w) {
  nlohmann::json j = r.to_json();
  j.update(w.to_json());
  const std::string md =
      r.markdown() + fmt::format("Weights: {} (weights_hash {})\n", w.weights, j["weights_hash"].get<std::string>());
  write_file_atomic(into / (base + ".json"), j.dump(2) + "\n");
  write_file_atomic(into / (base + ".md"), md);
  if (!r.episodes.empty()) {
    std::string lines;
    for (const nlohmann::json& e : r.episodes) lines += e.dump() + "\n";
    write_file_atomic(into / (base + "-episodes.jsonl"), lines);
  }
  return {j.dump(2) + "\n", md};
}
}  // namespace

void write_eval(const RunDir& dir, const EvalResult& r, const EvaluatedWeights& w) {
  const auto [json, md] = write_eval_files(dir.eval(), fmt::format("step-{:08d}", r.step), r, w);
  write_file_atomic(dir.eval() / "latest.json", json);
  write_file_atomic(dir.eval() / "latest.md", md);
}

fs::path write_manual_eval(const RunDir& dir, const EvalResult& r, const EvaluatedWeights& w) {
  const fs::path into = dir.eval() / "manual";
  fs::create_directories(into);
  const std::time_t now = std::time(nullptr);
  std::tm t{};
  gmtime_r(&now, &t);
  char stamp[32];
  std::strftime(stamp, sizeof stamp, "%Y%m%dT%H%M%SZ", &t);
  std::string base = fmt::format("{}-step-{:08d}", stamp, r.step);
  for (int k = 2; fs::exists(into / (base + ".json")); ++k)  // two in the same second
    base = fmt::format("{}-step-{:08d}-{}", stamp, r.step, k);
  write_eval_files(into, base, r, w);
  return into / (base + ".json");
}

CovarModel<float>& load_cotrain_weights(const RunConfig& rc, const RunDir& dir, JobRunner& runner,
                                        std::string* weights) {
  CovarModel<float>& model = runner.model(StageKind::kCotrain);
  InitFromConfig ic;
  if (fs::exists(dir.stages() / "cotrain")) {
    ic = inference_weights(dir.stages() / "cotrain", rc.ema.for_inference());
  } else if (!rc.init.from.empty()) {
    ic.from = rc.init.from;  // a run that starts at refine: init.weights says which file
    ic.weights = rc.init.weights;
  } else {
    fail("{}: no co-trained weights (stages/cotrain) and no init.from", dir.root.string());
  }
  init_from(ic, model.arena());
  if (weights) *weights = ic.weights;
  return model;
}

namespace {
EvalResult eval_and_write(const RunConfig& rc, const RunDir& dir, JobRunner& runner, CovarModel<float>& model,
                          RefineModel<float>* refine, const EvaluatedWeights& w, int64_t step,
                          const std::string& stage) {
  EvalSettings es;
  es.clips = rc.train.sample_episodes > 0 ? std::max(2, rc.train.sample_episodes) : 2;
  es.episodes_per_task = rc.train.eval_episodes;
  es.seed = rc.seed;
  es.eval = rc.eval;
  EvalResult r = evaluate(runner, model, refine, es);
  r.step = step;
  r.stage = stage;
  write_eval(dir, r, w);
  std::fprintf(stderr, "\n%s\n", r.markdown().c_str());
  return r;  // the trainer logs it and refreshes report.html
}

// The stage's weights an evaluation takes: the EMA shadow when there is one and
// ema.use_for_inference says so, else the raw weights.
std::span<const float> inference_params(const RunConfig& rc, const ParamArena<float>& trained, const Ema* ema,
                                        std::string& which) {
  const bool use_ema = ema && rc.ema.use_for_inference;
  which = use_ema ? "ema" : "model";
  return use_ema ? ema->weights() : trained.params();
}

// The runner's co-generation model holding the co-training stage's inference weights.
CovarModel<float>& cotrain_eval_model(const RunConfig& rc, JobRunner& runner, const CovarModel<float>& trained,
                                      const Ema* ema, EvaluatedWeights& w) {
  CovarModel<float>& eval_model = runner.model(StageKind::kCotrain);
  const auto p = inference_params(rc, trained.arena(), ema, w.weights);
  COVAR_ASSERT(p.size() == eval_model.arena().size());
  std::copy(p.begin(), p.end(), eval_model.arena().params().begin());
  w.hash = weights_hash(eval_model.arena());
  return eval_model;
}
}  // namespace

std::optional<EvalResult> EvalHooks::during_training(const RunConfig& rc, const RunDir& dir, JobRunner& runner,
                                                     CovarModel<float>* model, RefineModel<float>* refine,
                                                     const Ema* ema, const std::vector<float>&, int64_t step,
                                                     const std::string& stage) {
  EvaluatedWeights w;
  if (model) {
    CovarModel<float>& eval_model = cotrain_eval_model(rc, runner, *model, ema, w);
    return eval_and_write(rc, dir, runner, eval_model, nullptr, w, step, stage);
  } else if (refine) {
    CovarModel<float>& cotrain = load_cotrain_weights(rc, dir, runner, &w.weights);
    w.hash = weights_hash(cotrain.arena());
    // The runner's refinement model is reloaded from the published parameters at every shard,
    // so it can hold the evaluated weights meanwhile.
    RefineModel<float>& eval_refine = runner.refine_model();
    const auto p = inference_params(rc, refine->arena(), ema, w.refine_weights);
    COVAR_ASSERT(p.size() == eval_refine.arena().size());
    std::copy(p.begin(), p.end(), eval_refine.arena().params().begin());
    w.refine_hash = weights_hash(eval_refine.arena());
    return eval_and_write(rc, dir, runner, cotrain, &eval_refine, w, step, stage);
  }
  return std::nullopt;
}

std::optional<EvalResult> EvalHooks::after_stage(const RunConfig& rc, const RunDir& dir, JobRunner& runner,
                                                 CovarModel<float>* model, RefineModel<float>* refine, const Ema* ema,
                                                 const std::vector<float>& coarse, int64_t step,
                                                 const std::string& stage) {
  if (stage == "video_pretrain") return std::nullopt;
  if (model && rc.train.sample_episodes > 0) {
    EvaluatedWeights w;
    write_samples(dir, runner, cotrain_eval_model(rc, runner, *model, ema, w), step, rc.train.sample_episodes);
  }
  return during_training(rc, dir, runner, model, refine, ema, coarse, step, stage);
}

}  // namespace covar

namespace covar {

OpenedRun open_run(const std::string& path_in) {
  OpenedRun r;
  fs::path p = path_in;
  std::optional<fs::path> ckpt;
  if (fs::exists(p / "state.json")) {  // a checkpoint directory: RUN/checkpoints/step-X or RUN/stages/S/step-X
    ckpt = p;
    p = p.parent_path().parent_path();
    if (p.filename() == "stages") p = p.parent_path();
  }
  r.dir.root = p;
  if (!fs::exists(r.dir.config())) fail("{}: not a run directory (no config.toml)", p.string());
  r.config = load_run_config(r.dir.config().string());
  r.dataset = std::make_unique<data::Dataset>(data::open_dataset(r.config.data_path));
  r.runner = std::make_unique<JobRunner>(r.config.job(), *r.dataset);
  CovarModel<float>& model = r.runner->model(StageKind::kCotrain);
  const bool ema = r.config.ema.for_inference();
  TrainState st;
  if (ckpt) st = read_checkpoint_state(*ckpt);
  if (ckpt && st.stage == "cotrain") {
    const InitFromConfig ic = inference_weights(*ckpt, ema);
    init_from(ic, model.arena());
    r.weights.weights = ic.weights;
  } else {
    load_cotrain_weights(r.config, r.dir, *r.runner, &r.weights.weights);
  }
  r.weights.hash = weights_hash(model.arena());
  r.cotrain = &model;
  const bool has_refine = fs::exists(r.dir.stages() / "refine") || (ckpt && st.stage == "refine");
  if (has_refine) {
    r.refine = std::make_unique<RefineModel<float>>(r.config.refine, r.config.model);
    const fs::path src = ckpt && st.stage == "refine" ? *ckpt : resolve_checkpoint(r.dir.stages() / "refine");
    const InitFromConfig ic = inference_weights(src, ema);
    init_from(ic, r.refine->arena());
    r.weights.refine_weights = ic.weights;
    r.weights.refine_hash = weights_hash(r.refine->arena());
    if (!ckpt) st = read_checkpoint_state(src);
  } else if (!ckpt) {
    st = read_checkpoint_state(resolve_checkpoint(r.dir.stages() / "cotrain"));
  }
  r.step = st.step;
  r.stage = st.stage;
  return r;
}

}  // namespace covar
