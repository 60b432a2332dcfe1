#include "worker/job.h"

#include <algorithm>
#include <limits>

#include "core/error.h"
#include "core/rng.h"
#include "model/layers.h"

namespace covar {

const char* stage_name(StageKind k) {
  return kStageKindNames[size_t(k)];
}

ModelConfig JobConfig::model_for(StageKind k) const {
  ModelConfig m = model;
  m.with_action = k != StageKind::kVideoPretrain;
  return m;
}

void read_clip_config(const ConfigNode& data_node, const ModelConfig& m, data::ClipConfig& clip) {
  const ConfigNode c = data_node.child("clip");
  read_config(c, clip);
  // The clip's shape is the model's: a differing value in [data.clip] is an error, not a choice.
  auto same = [&](const char* key, int got, int want) {
    if (c.has(key) && got != want)
      c.fail(key, fmt::format("{} differs from the model's {} (leave it out: it follows [model])", got, want));
  };
  same("frames", clip.frames, m.frames);
  same("action_steps", clip.action_steps, m.action_steps);
  same("height", clip.height, m.height);
  same("width", clip.width, m.width);
  if (c.has("resolution") && (clip.height != m.height || clip.width != m.width))
    c.fail("resolution", "differs from the model's height/width (leave it out)");
  clip.frames = m.frames;
  clip.action_steps = m.action_steps;
  clip.height = m.height;
  clip.width = m.width;
}

void read_job_config(const ConfigNode& root, const ConfigNode& d, const ConfigNode& t,
                     const std::vector<ConfigNode>& stages, JobConfig& j) {
  root.read("seed", j.seed);
  read_config(root.child("model"), j.model);
  read_config(root.child("flow"), j.flow);
  read_config(root.child("sample"), j.sample);
  read_config(root.child("refine"), j.refine);
  d.read("path", j.data_path);
  d.read("text_embeddings", j.text_embeddings);
  read_clip_config(d, j.model, j.clip);  // validates [data.clip] strictly
  t.read_in_range("global_batch", j.global_batch, 1, 1 << 20);
  t.read_in_range("shards", j.shards, 1, 4096);
  if (j.global_batch % j.shards != 0)
    t.fail("shards", fmt::format("{} shards do not split global_batch {} evenly", j.shards, j.global_batch));
  t.read_in_range("refine_clips", j.refine_clips, 1, 1000000);
  if (t.read_kind("precision", j.precision, kGemmPrecisionNames) && j.precision == GemmPrecision::kBf16)
    if (const std::string why = bf16_unavailable(); !why.empty()) t.fail("precision", why);
  t.read("inject_nonfinite_steps", j.inject_nonfinite_steps);
  for (int64_t s : j.inject_nonfinite_steps)
    if (s < 1) t.fail("inject_nonfinite_steps", fmt::format("{} is not a step (steps count from 1)", s));
  t.read_in_range("inject_nonfinite_shard", j.inject_nonfinite_shard, 0, j.shards - 1);
  t.read("inject_overflow_steps", j.inject_overflow_steps);
  for (int64_t s : j.inject_overflow_steps)
    if (s < 1) t.fail("inject_overflow_steps", fmt::format("{} is not a step (steps count from 1)", s));
  for (const ConfigNode& s : stages) {
    StageKind k = StageKind::kVideoPretrain;
    if (!s.read_kind("name", k, kStageKindNames))
      throw Error(fmt::format("{}: missing required key '{}.name'", s.file(), s.path()));
    j.stage_kinds.push_back(k);
  }
}

JobConfig read_job_config(const toml::table& root_table, const std::string& source) {
  JobConfig j;
  const ConfigNode root(&root_table, "", source);
  read_job_config(root, root.child("data"), root.child("train"), root.children("stages"), j);
  return j;
}

namespace {

// A precomputed text embedding is (rows, width) floats with rows >= 1 (more than
// model.text.tokens rows are cut, fewer are masked); anything else is one line, never a short read.
void check_embedding(const data::FloatTensor& e, const std::string& file, const std::string& text, int width) {
  if (e.shape.size() != 2 || e.shape[0] < 1 || e.shape[1] != width ||
      e.data.size() != size_t(e.shape[0]) * size_t(width)) {
    std::string shape;
    for (int64_t d : e.shape) shape += (shape.empty() ? "" : ", ") + std::to_string(d);
    fail("{}: key '{}': embedding of shape ({}) with {} floats, model.text expects (rows >= 1, {})", file, text, shape,
         e.data.size(), width);
  }
}

}  // namespace

JobRunner::JobRunner(JobConfig cfg, const data::Dataset& ds) : cfg_(std::move(cfg)), ds_(ds) {
  set_gemm_precision(cfg_.precision);  // before any product; one line where bf16 cannot run
  std::vector<std::string> instructions;
  for (const auto& e : ds_.episodes) instructions.push_back(e.instruction);
  tokenizer_ = Tokenizer(instructions, cfg_.model.text.vocab_size);
  if (ds_.action_dim != cfg_.model.action_dim)
    fail("{}: actions have {} dims but model.action_dim is {}", ds_.path, ds_.action_dim, cfg_.model.action_dim);
  train_ = std::make_unique<data::ClipSampler>(ds_, cfg_.clip, data::Split::kTrain);
  if (train_->episodes().empty()) fail("{}: no training episodes (after the validation split)", ds_.path);
  // The refinement stage's (coarse, ground truth) pairs: refine_clips training clips drawn as
  // training clips are (any episode; any start with start = "random"), under the refine stage's
  // own key, each later sampled once with its own seed.
  for (int i = 0; i < cfg_.refine_clips; ++i)
    refine_clips_.push_back(train_->sample(cfg_.seed, uint32_t(StageKind::kRefine), 0, uint64_t(i)));
  if (cfg_.model.text.encoder == TextSource::kPrecomputed) {
    if (cfg_.text_embeddings.empty())
      fail("model.text.encoder = \"precomputed\" needs [data] text_embeddings = \"FILE.safetensors\"");
    text_emb_ = std::make_unique<data::TextEmbeddings>(cfg_.text_embeddings);
    // At load, not at first use: every episode's embedding present and (rows, width) with
    // 1 <= rows (more than model.text.tokens rows are cut, fewer are masked).
    for (const auto& e : ds_.episodes)
      check_embedding(text_emb_->get(e.instruction), cfg_.text_embeddings, e.instruction,
                      cfg_.model.text.precomputed_width());  // get() fails naming a missing one
  }
}

std::vector<float> precomputed_text(const data::TextEmbeddings& emb, const std::string& file, const TextConfig& t,
                                    const std::string& text, uint8_t* mask) {
  const int width = t.precomputed_width(), Lt = t.tokens;
  const data::FloatTensor& e = emb.get(text);
  check_embedding(e, file, text, width);
  std::vector<float> out(size_t(Lt) * width, 0.0f);
  const int n = int(std::min<int64_t>(Lt, e.shape[0]));
  std::copy_n(e.data.begin(), size_t(n) * width, out.begin());
  for (int i = 0; i < Lt; ++i) mask[i] = i < std::max(n, 1) ? 1 : 0;
  return out;
}

std::vector<float> JobRunner::precomputed_text(const std::string& text, uint8_t* mask) const {
  if (!text_emb_) return {};
  return covar::precomputed_text(*text_emb_, cfg_.text_embeddings, cfg_.model.text, text, mask);
}

JobRunner::~JobRunner() = default;

CovarModel<float>& JobRunner::model(StageKind k) {
  loaded_ = {};  // the caller may change its weights
  return built_model(k);
}

RefineModel<float>& JobRunner::refine_model() {
  loaded_ = {};
  return built_refine_model();
}

CovarModel<float>& JobRunner::built_model(StageKind k) {
  auto& slot = k == StageKind::kVideoPretrain ? video_model_ : cotrain_model_;
  if (!slot)
    slot = std::make_unique<CovarModel<float>>(cfg_.model_for(k == StageKind::kRefine ? StageKind::kCotrain : k));
  return *slot;
}

RefineModel<float>& JobRunner::built_refine_model() {
  if (!refine_model_) refine_model_ = std::make_unique<RefineModel<float>>(cfg_.refine, cfg_.model);
  return *refine_model_;
}

size_t JobRunner::coarse_table_floats() const {
  return refine_clips_.size() * size_t(cfg_.model.action_steps) * cfg_.model.action_dim;
}

size_t JobRunner::model_param_count(StageKind k) const {
  auto& self = const_cast<JobRunner&>(*this);
  return k == StageKind::kRefine ? self.built_refine_model().arena().size() : self.built_model(k).arena().size();
}

size_t JobRunner::max_param_count() const {
  size_t p = 0;
  for (StageKind k : cfg_.stage_kinds) {
    p = std::max(p, model_param_count(k));
    if (k == StageKind::kRefine) p = std::max(p, model_param_count(StageKind::kCotrain));  // prep job
  }
  return p;
}

void JobRunner::encode(const std::string& text, int32_t* ids, uint8_t* mask) const {
  tokenizer_.encode(text, cfg_.model.text.tokens, ids, mask);
}

std::vector<float> JobRunner::clip_tokens(const data::Clip& c) const {
  const ModelConfig& m = cfg_.model;
  std::vector<float> tokens(size_t(m.video_tokens()) * m.patch_dim());
  patchify(PatchGrid{1, m.frames, m.channels, m.height, m.width, m.patch}, c.video.data(), tokens.data());
  return tokens;
}

std::vector<float> JobRunner::first_frame_tokens(const data::Clip& c) const {
  const ModelConfig& m = cfg_.model;
  std::vector<float> tokens(size_t(m.tokens_per_frame()) * m.patch_dim());
  patchify(PatchGrid{1, 1, m.channels, m.height, m.width, m.patch}, c.video.data(), tokens.data());
  return tokens;
}

namespace {
// Copies params into an arena (the vector's prefix) and clears its gradients.
void load_params(ParamArena<float>& a, std::span<const float> params) {
  COVAR_ASSERT(params.size() >= a.size(), "parameter vector shorter than the model");
  std::copy_n(params.begin(), a.size(), a.params().begin());
  a.zero_grad();
}

// The arena's gradient into grad (what grad has beyond it is zeroed), or, accumulating, added to
// grad (grad[i] += g[i]: the same bits as copying it out and adding the copy). Returns whether it
// holds a NaN or Inf (nonfinite_bit, the test the step's reduction makes), found in the same pass.
bool copy_gradient(const ParamArena<float>& a, std::span<float> grad, bool accumulate) {
  COVAR_ASSERT(grad.size() >= a.size(), "gradient buffer of {} floats for {} parameters", grad.size(), a.size());
  const float* __restrict src = a.grads().data();
  float* __restrict dst = grad.data();
  const size_t n = a.size();
  uint32_t bad = 0;
  if (accumulate) {
    for (size_t i = 0; i < n; ++i) {
      bad |= nonfinite_bit(src[i]);
      dst[i] += src[i];
    }
    return bad != 0;
  }
  // src + 0: the bits of 0 + src (a -0 becomes +0), so that a sum whose first shard is written
  // rather than added to zeros is bitwise the same as one that is.
  for (size_t i = 0; i < n; ++i) {
    bad |= nonfinite_bit(src[i]);
    dst[i] = src[i] + 0.0f;
  }
  std::fill(grad.begin() + ptrdiff_t(n), grad.end(), 0.0f);
  return bad != 0;
}
}  // namespace

void JobRunner::load_for_step(ParamArena<float>& a, StageKind k, int64_t step, std::span<const float> params) {
  // Every shard of a step trains at the same parameters (one published version per step): the
  // first loads them, the others only clear the gradients. Anyone who could change the weights
  // (model(), refine_model(), the sampling job) forgets what was loaded. Loading is borrowing: the
  // model reads the version where it lies (the worker's buffer or the coordinator's shared slot;
  // in-process, the coordinator's arena), unchanged while the round lasts; a vector not aligned
  // as the arena's own buffer is copied instead.
  const Loaded want{int(k), step, params.data(), params.size()};
  if (loaded_ == want) {
    a.zero_grad();
    return;
  }
  COVAR_ASSERT(params.size() >= a.size(), "parameter vector shorter than the model");
  if (ParamArena<float>::can_lend(params.data())) {
    a.borrow_params(params.data());
    a.zero_grad();
  } else {
    load_params(a, params);
  }
  loaded_ = want;
}

ShardLoss JobRunner::train_shard(StageKind k, int64_t step, uint32_t shard, std::span<const float> params,
                                 std::span<const float> table, std::span<float> grad, bool* grad_nonfinite,
                                 bool accumulate) {
  bool bad = false;
  ShardLoss st = compute_shard(k, step, shard, params, table, grad, bad, accumulate);
  if (grad_nonfinite) *grad_nonfinite = bad;
  const auto& inj = cfg_.inject_nonfinite_steps;
  if (int(shard) == cfg_.inject_nonfinite_shard && std::find(inj.begin(), inj.end(), step + 1) != inj.end()) {
    const double nan = std::numeric_limits<double>::quiet_NaN();
    st.sum[ShardLoss::kTotal] = nan;
    if (k == StageKind::kRefine)
      st.sum[ShardLoss::kRefine] = nan;
    else
      st.sum[ShardLoss::kVideo] = nan;
    if (!grad.empty()) grad[0] = std::numeric_limits<float>::quiet_NaN();  // accumulating too: NaN + x is NaN
    if (grad_nonfinite && !grad.empty()) *grad_nonfinite = true;
  }
  const auto& over = cfg_.inject_overflow_steps;
  if (int(shard) == cfg_.inject_nonfinite_shard && !grad.empty() &&
      std::find(over.begin(), over.end(), step + 1) != over.end())
    grad[0] = 3e38f;  // finite, but its square is not: without clipping the update overflows
  return st;
}

ShardLoss JobRunner::compute_shard(StageKind k, int64_t step, uint32_t shard, std::span<const float> params,
                                   std::span<const float> table, std::span<float> grad, bool& grad_nonfinite,
                                   bool accumulate) {
  const data::ShardRange r = data::shard_range(cfg_.global_batch, cfg_.shards, int(shard));
  const uint32_t stage = uint32_t(k);
  const int Lt = cfg_.model.text.tokens;
  ShardLoss st;
  if (k == StageKind::kRefine) {
    RefineModel<float>& rm = built_refine_model();
    load_for_step(rm.arena(), k, step, params);
    COVAR_ASSERT(table.size() >= coarse_table_floats(), "refine shard: a coarse-action table of {} floats, need {}",
                 table.size(), coarse_table_floats());
    const size_t per = size_t(cfg_.model.action_steps) * cfg_.model.action_dim;
    std::vector<std::vector<float>> frames;
    std::vector<std::vector<int32_t>> ids;
    std::vector<std::vector<uint8_t>> masks;
    std::vector<RefineSample> samples;
    for (int64_t i = r.begin; i < r.end; ++i) {
      const int pair = int(
          CounterRng(cfg_.seed, RngStream::kClip, stage, uint64_t(step), uint64_t(i)).below(0, refine_clips_.size()));
      const data::Clip& c = refine_clips_[pair];
      frames.push_back(first_frame_tokens(c));
      ids.emplace_back(Lt);
      masks.emplace_back(Lt);
      encode(c.instruction, ids.back().data(), masks.back().data());
      samples.push_back(
          {table.data() + pair * per, c.actions.data(), frames.back().data(), ids.back().data(), masks.back().data()});
    }
    const double sum = refine_train_shard(rm, samples, cfg_.global_batch);
    grad_nonfinite = copy_gradient(rm.arena(), grad, accumulate);
    st.sum[ShardLoss::kRefine] = sum;
    st.sum[ShardLoss::kTotal] = sum;
    st.count[ShardLoss::kRefine] = st.count[ShardLoss::kTotal] = double(r.size());
    return st;
  }
  CovarModel<float>& m = built_model(k);
  load_for_step(m.arena(), k, step, params);
  std::vector<data::Clip> clips;
  std::vector<std::vector<float>> tokens, pre;
  std::vector<std::vector<int32_t>> ids;
  std::vector<std::vector<uint8_t>> masks;
  for (int64_t i = r.begin; i < r.end; ++i) {
    clips.push_back(train_->sample(cfg_.seed, stage, uint64_t(step), uint64_t(i)));
    tokens.push_back(clip_tokens(clips.back()));
    ids.emplace_back(Lt);
    masks.emplace_back(Lt);
    encode(clips.back().instruction, ids.back().data(), masks.back().data());
    pre.push_back(precomputed_text(clips.back().instruction, masks.back().data()));
  }
  std::vector<FlowSample> samples;
  for (size_t b = 0; b < clips.size(); ++b)
    samples.push_back({tokens[b].data(), k == StageKind::kCotrain ? clips[b].actions.data() : nullptr, ids[b].data(),
                       masks[b].data(), pre[b].empty() ? nullptr : pre[b].data(), uint64_t(r.begin) + b});
  st = flow_train_shard(m, cfg_.flow, samples, cfg_.global_batch, cfg_.seed, stage, uint64_t(step));
  grad_nonfinite = copy_gradient(m.arena(), grad, accumulate);
  return st;
}

size_t JobRunner::published_floats(StageKind k, bool prep) const {
  return model_param_count(prep ? StageKind::kCotrain : k);
}

size_t JobRunner::result_floats(StageKind k, bool prep) const {
  if (!prep) return model_param_count(k);
  const size_t per = size_t(cfg_.model.action_steps) * cfg_.model.action_dim;
  size_t most = 1;  // never an empty vector
  for (uint32_t s = 0; s < uint32_t(cfg_.shards); ++s) {
    const auto [b, e] = coarse_chunk(s);
    most = std::max(most, size_t(e - b) * per);
  }
  return most;
}

std::pair<int, int> JobRunner::coarse_chunk(uint32_t shard) const {
  const data::ShardRange r = data::shard_range(int64_t(refine_clips_.size()), cfg_.shards, int(shard));
  return {int(r.begin), int(r.end)};
}

int JobRunner::sample_coarse(uint32_t shard, std::span<const float> cotrain_params, std::span<float> out) {
  CovarModel<float>& m = model(StageKind::kCotrain);  // forgets what training loaded
  load_params(m.arena(), cotrain_params);
  const auto [b, e] = coarse_chunk(shard);
  const int Lt = cfg_.model.text.tokens;
  const size_t per = size_t(cfg_.model.action_steps) * cfg_.model.action_dim;
  std::vector<std::vector<float>> frames, pre;
  std::vector<std::vector<int32_t>> ids;
  std::vector<std::vector<uint8_t>> masks;
  std::vector<SampleRequest> reqs;
  for (int i = b; i < e; ++i) {
    const data::Clip& c = refine_clips_[i];
    frames.push_back(first_frame_tokens(c));
    ids.emplace_back(Lt);
    masks.emplace_back(Lt);
    encode(c.instruction, ids.back().data(), masks.back().data());
    pre.push_back(precomputed_text(c.instruction, masks.back().data()));
  }
  for (int i = b; i < e; ++i) {
    const size_t k = size_t(i - b);
    const uint64_t seed =
        CounterRng(cfg_.seed, RngStream::kSampler, uint32_t(StageKind::kRefine), 0, uint64_t(i)).draw(0);
    reqs.push_back({frames[k].data(), refine_clips_[i].actions.data(), ids[k].data(), masks[k].data(),
                    pre[k].empty() ? nullptr : pre[k].data(), seed});
  }
  std::fill(out.begin(), out.end(), 0.0f);
  if (reqs.empty()) return 0;
  const auto res = flow_sample(m, cfg_.flow, cfg_.sample, reqs);
  for (size_t i = 0; i < res.size(); ++i)
    std::copy(res[i].actions.begin(), res[i].actions.end(), out.begin() + i * per);
  return int(res.size());
}

}  // namespace covar
