#include "model/flow.h"

#include <cmath>

#include "core/error.h"
#include "core/parallel.h"
#include "core/rng.h"
#include "model/layers.h"

namespace covar {

void read_config(const ConfigNode& n, FlowConfig& c) {
  n.read_kind("timestep_sampling", c.timestep_sampling, kTimestepSamplingNames);
  n.read("logit_mean", c.logit_mean);
  n.read_in_range("logit_std", c.logit_std, 1e-3, 100.0);
  n.read("shift", c.shift);
  n.read_in_range("shift_base_tokens", c.shift_base_tokens, 1.0, 1e9);
  n.read_in_range("shift_base_frames", c.shift_base_frames, 1.0, 1e6);
  n.read_in_range("shift_scale", c.shift_scale, 1e-3, 1e3);
  n.read_in_range("video_weight", c.video_weight, 0.0, 1e6);
  n.read_in_range("action_weight", c.action_weight, 0.0, 1e6);
  n.read_in_range("text_dropout", c.text_dropout, 0.0, 1.0);
  n.read_kind("action_timestep", c.action_timestep, kActionTimestepNames);
  n.read_kind("action_timestep_sampling", c.action_timestep_sampling, kActionTimestepSamplingNames);
  if (c.action_timestep_sampling != ActionTimestepSampling::kVideo && c.action_timestep != ActionTimestep::kIndependent)
    n.fail("action_timestep_sampling", "needs action_timestep = \"independent\" (shared times are the video's)");
  n.check_unknown();
}

void read_config(const ConfigNode& n, SampleConfig& c) {
  n.read_in_range("steps", c.steps, 1, 10000);
  n.read_in_range("cfg_video", c.cfg_video, 0.0, 100.0);
  n.read_in_range("cfg_action", c.cfg_action, 0.0, 100.0);
  n.check_unknown();
}

double shift_ratio(const FlowConfig& f, const ModelConfig& m) {
  if (!f.shift) return 1.0;
  return std::sqrt(m.tokens_per_frame() / f.shift_base_tokens) * std::sqrt(m.frames / f.shift_base_frames) *
         f.shift_scale;
}

double shift_timestep(double t, double r) {
  return r * t / (1.0 + (r - 1.0) * t);
}

double sample_timestep(const FlowConfig& f, const ModelConfig& m, uint64_t seed, uint32_t stage, uint64_t step,
                       uint64_t sample, int draw) {
  const CounterRng rng(seed, RngStream::kTimestep, stage, step, sample);
  if (draw == 1 && f.action_timestep_sampling == ActionTimestepSampling::kUniform) return rng.uniform(draw);
  if (draw == 1 && f.action_timestep_sampling == ActionTimestepSampling::kBeta)
    return std::pow(rng.uniform(draw), 2.0 / 3.0);  // CDF t^1.5
  double t = f.timestep_sampling == TimestepSampling::kUniform
                 ? rng.uniform(draw)
                 : 1.0 / (1.0 + std::exp(-(f.logit_mean + f.logit_std * rng.normal(draw))));
  return shift_timestep(t, shift_ratio(f, m));
}

namespace {

template <class T>
ShardLoss train_shard(CovarModel<T>& model, const FlowConfig& flow, const std::vector<FlowSample>& samples,
                      int global_batch, uint64_t seed, uint32_t stage, uint64_t step, bool do_backward) {
  const ModelConfig& m = model.config();
  const int B = int(samples.size());
  const int S = m.tokens_per_frame(), P = m.patch_dim(), F = m.frames;
  const int Tn = m.action_steps, L = m.action_dim, Lt = m.text.tokens;
  const int Ct = m.text.precomputed_width();  // precomputed text rows (input_width or width)
  const int64_t nv = int64_t(F) * S * P, na = int64_t(Tn) * L;
  const bool act = m.with_action;
  // The action-only ablation (coupling none, the paper's "w/o video") has no video model: the
  // video stream still runs and its loss is reported, but it is not trained, so the text encoder
  // the action stream reads learns from the action loss alone (docs/training.md, "Ablations").
  const double video_weight = act && m.coupling == Coupling::kNone ? 0.0 : flow.video_weight;
  // Inputs and targets, from the model's workspace (no allocation per step once the shard size
  // is seen); the parallel tasks below write through these pointers.
  Workspace::Frame f(model.arena().workspace());
  const bool own_action_time = act && flow.action_timestep == ActionTimestep::kIndependent;
  T* const xt = f.take<T>(B * nv);
  T* const target = f.take<T>(B * nv);
  T* const t = f.take<T>(B);
  T* const ta = own_action_time ? f.take<T>(B) : nullptr;
  T* const at = act ? f.take<T>(B * na) : nullptr;
  T* const atarget = act ? f.take<T>(B * na) : nullptr;
  T* const vmask = f.take<T>(int64_t(B) * F * S);
  T* const amask = act ? f.take<T>(int64_t(B) * Tn) : nullptr;
  int32_t* const ids = f.take<int32_t>(int64_t(B) * Lt);
  uint8_t* const mask = f.take<uint8_t>(int64_t(B) * Lt);
  uint8_t* const drop = f.take<uint8_t>(B);
  T* const pre = m.text.encoder == TextSource::kPrecomputed ? f.take<T>(int64_t(B) * Lt * Ct) : nullptr;
  // Samples in parallel: each writes only its own rows, from draws keyed by its index.
  parallel_for(B, [&](int b) {
    const FlowSample& s = samples[b];
    const double tb = sample_timestep(flow, m, seed, stage, step, s.index);
    t[b] = T(tb);
    const CounterRng noise(seed, RngStream::kNoise, stage, step, s.index);
    noise.for_each_normal(0, nv, [&](int64_t i, double x1) {
      const double x0 = s.video[i];
      const bool cond = i < int64_t(S) * P;  // frame 0
      xt[b * nv + i] = T(cond ? x0 : tb * x1 + (1 - tb) * x0);
      target[b * nv + i] = T(x1 - x0);
    });
    for (int64_t r = 0; r < int64_t(F) * S; ++r) vmask[int64_t(b) * F * S + r] = T(r >= S ? 1 : 0);
    if (act) {
      const double tab = own_action_time ? sample_timestep(flow, m, seed, stage, step, s.index, 1) : tb;
      if (own_action_time) ta[b] = T(tab);
      noise.for_each_normal(nv, na, [&](int64_t i, double x1) {
        const double x0 = s.actions[i];
        const bool cond = i < L;  // a0
        at[b * na + i] = T(cond ? x0 : tab * x1 + (1 - tab) * x0);
        atarget[b * na + i] = T(x1 - x0);
      });
      for (int r = 0; r < Tn; ++r) amask[int64_t(b) * Tn + r] = T(r >= 1 ? 1 : 0);
    }
    std::copy_n(s.text_ids, Lt, ids + int64_t(b) * Lt);
    std::copy_n(s.text_mask, Lt, mask + int64_t(b) * Lt);
    drop[b] = CounterRng(seed, RngStream::kTextDrop, stage, step, s.index).uniform(0) < flow.text_dropout;
    if (pre)
      for (int64_t i = 0; i < int64_t(Lt) * Ct; ++i) pre[int64_t(b) * Lt * Ct + i] = T(s.text_precomputed[i]);
  });
  ModelInput<T> in{B, xt, at, t, ids, mask, drop, pre};
  if (own_action_time) in.t_action = ta;
  model.forward(in);

  // Per-sample losses, summed; the shard's mean over samples equals masked MSE over all its
  // rows because every sample has the same mask count.
  ShardLoss st;
  st.count[ShardLoss::kVideo] = st.count[ShardLoss::kTotal] = double(B);
  const double lv = masked_mse_forward(model.video_pred().data(), target, vmask, int64_t(B) * F * S, P);
  st.sum[ShardLoss::kVideo] = lv * B;
  double la = 0;
  if (act) {
    la = masked_mse_forward(model.action_pred().data(), atarget, amask, int64_t(B) * Tn, L);
    st.sum[ShardLoss::kAction] = la * B;
    st.count[ShardLoss::kAction] = double(B);
  }
  st.sum[ShardLoss::kTotal] = (video_weight * lv + (act ? flow.action_weight * la : 0.0)) * B;
  if (!do_backward) return st;
  // d(global mean loss)/d(shard mean) = B / global_batch
  const double scale = double(B) / double(global_batch);
  T* const dv = f.zeros<T>(B * nv);
  T* const da = act ? f.zeros<T>(B * na) : nullptr;
  masked_mse_backward(model.video_pred().data(), target, vmask, int64_t(B) * F * S, P, video_weight * scale, dv);
  if (act)
    masked_mse_backward(model.action_pred().data(), atarget, amask, int64_t(B) * Tn, L, flow.action_weight * scale, da);
  model.backward(dv, da);
  return st;
}

}  // namespace

ShardLoss flow_train_shard(CovarModel<float>& model, const FlowConfig& flow, const std::vector<FlowSample>& samples,
                           int global_batch, uint64_t seed, uint32_t stage, uint64_t step, bool backward) {
  return train_shard(model, flow, samples, global_batch, seed, stage, step, backward);
}
ShardLoss flow_train_shard(CovarModel<double>& model, const FlowConfig& flow, const std::vector<FlowSample>& samples,
                           int global_batch, uint64_t seed, uint32_t stage, uint64_t step, bool backward) {
  return train_shard(model, flow, samples, global_batch, seed, stage, step, backward);
}

std::vector<SampleResult> flow_sample(CovarModel<float>& model, const FlowConfig& flow, const SampleConfig& sc,
                                      const std::vector<SampleRequest>& reqs) {
  const ModelConfig& m = model.config();
  const int B = int(reqs.size());
  const int S = m.tokens_per_frame(), P = m.patch_dim(), F = m.frames;
  const int Tn = m.action_steps, L = m.action_dim, Lt = m.text.tokens;
  const int Ct = m.text.precomputed_width();  // precomputed text rows (input_width or width)
  const int64_t nv = int64_t(F) * S * P, na = int64_t(Tn) * L;
  const bool act = m.with_action;
  Buf<float> x(B * nv), a(act ? B * na : 0), t(B);
  std::vector<int32_t> ids(int64_t(B) * Lt);
  std::vector<uint8_t> mask(int64_t(B) * Lt), cond(B, 0), uncond(B, 1);
  Buf<float> pre(m.text.encoder == TextSource::kPrecomputed ? int64_t(B) * Lt * Ct : 0);
  for (int b = 0; b < B; ++b) {
    const auto& r = reqs[b];
    const CounterRng noise(r.seed, RngStream::kSampler, 0, 0, 0);
    noise.for_each_normal(
        0, nv, [&](int64_t i, double z) { x[b * nv + i] = i < int64_t(S) * P ? r.first_frame[i] : float(z); });
    if (act) noise.for_each_normal(nv, na, [&](int64_t i, double z) { a[b * na + i] = i < L ? r.a0[i] : float(z); });
    std::copy_n(r.text_ids, Lt, ids.data() + int64_t(b) * Lt);
    std::copy_n(r.text_mask, Lt, mask.data() + int64_t(b) * Lt);
    if (!pre.empty()) std::copy_n(r.text_precomputed, int64_t(Lt) * Ct, pre.data() + int64_t(b) * Lt * Ct);
  }
  const double ratio = shift_ratio(flow, m);
  const TransposedWeights<float> kept(model.arena());   // every forward below has the same weights
  const ForwardOnly<float> no_backward(model.arena());  // and none is followed by a backward pass
  const bool need_uncond = sc.cfg_video != 1.0 || (act && sc.cfg_action != 1.0);
  Buf<float> vc, ac;
  for (int k = 0; k < sc.steps; ++k) {
    const double t0 = shift_timestep(1.0 - double(k) / sc.steps, ratio);
    const double t1 = shift_timestep(1.0 - double(k + 1) / sc.steps, ratio);
    std::fill(t.begin(), t.end(), float(t0));
    ModelInput<float> in{B,           x.data(),    act ? a.data() : nullptr,          t.data(), ids.data(),
                         mask.data(), cond.data(), pre.empty() ? nullptr : pre.data()};
    model.forward(in);
    vc = model.video_pred();
    if (act) ac = model.action_pred();
    if (need_uncond) {
      in.text_drop = uncond.data();
      model.forward(in);
      const auto& vu = model.video_pred();
      for (size_t i = 0; i < vc.size(); ++i) vc[i] = vu[i] + float(sc.cfg_video) * (vc[i] - vu[i]);
      if (act) {
        const auto& au = model.action_pred();
        for (size_t i = 0; i < ac.size(); ++i) ac[i] = au[i] + float(sc.cfg_action) * (ac[i] - au[i]);
      }
    }
    const float dt = float(t1 - t0);  // negative: from noise (t = 1) to data (t = 0)
    for (int b = 0; b < B; ++b) {
      for (int64_t i = int64_t(S) * P; i < nv; ++i) x[b * nv + i] += dt * vc[b * nv + i];
      if (act)
        for (int64_t i = L; i < na; ++i) a[b * na + i] += dt * ac[b * na + i];
    }
  }
  std::vector<SampleResult> out(B);
  for (int b = 0; b < B; ++b) {
    out[b].video.assign(x.begin() + b * nv, x.begin() + (b + 1) * nv);
    if (act) out[b].actions.assign(a.begin() + b * na, a.begin() + (b + 1) * na);
  }
  return out;
}

}  // namespace covar
