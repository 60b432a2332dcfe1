#include "model/refine.h"

#include <cmath>

#include "core/error.h"
#include "core/rng.h"
#include "model/init.h"

namespace covar {

void read_config(const ConfigNode& n, RefineConfig& c) {
  n.read_in_range("hidden", c.hidden, 2, 16384);
  n.read_in_range("depth", c.depth, 1, 64);
  n.read_in_range("heads", c.heads, 1, 256);
  n.read_in_range("mlp_ratio", c.mlp_ratio, 0.25, 16.0);
  n.check_unknown();
  if (c.hidden % c.heads != 0) n.fail("heads", fmt::format("{} does not divide hidden {}", c.heads, c.hidden));
}

template <class T>
struct RefineModel<T>::Impl {
  struct Block {
    LayerNorm<T> norm1, norm2, norm3;
    SelfAttention<T> attn;
    CrossAttention<T> cross_attn;
    Mlp<T> mlp;
    Buf<T> x1, m1, r1, n1, x2, m2, r2, n2, x3, m3, r3, n3;
  };
  const RefineConfig& cfg;
  const ModelConfig& m;
  ParamArena<T>& arena;
  TextEncoder<T> text;
  Linear<T> action_embed, image_embed, out;
  int pos = -1;  // (T + S, C) learned positions over the concatenated tokens
  std::vector<Block> blocks;
  LayerNorm<T> norm_final;
  int B = 0;
  Buf<T> coarse_in, image_in, x, mean, rstd, h, act_h;

  Impl(const RefineConfig& c, const ModelConfig& mc, ParamArena<T>& a) : cfg(c), m(mc), arena(a) {}
  int n() const { return m.action_steps + m.tokens_per_frame(); }

  void build() {
    const int C = cfg.hidden;
    // The refinement model always encodes the instruction itself (learned, from token ids).
    TextConfig tc = m.text;
    tc.encoder = TextSource::kLearned;
    tc.input_width = 0;
    text.init(arena, "refine.text", tc);
    action_embed.init(arena, "refine.action_embed", m.action_dim, C);
    image_embed.init(arena, "refine.image_embed", m.patch_dim(), C);
    pos = arena.add("refine.pos_embed", {n(), C});
    blocks.resize(cfg.depth);
    for (int i = 0; i < cfg.depth; ++i) {
      auto& b = blocks[i];
      const std::string p = "refine.blocks." + std::to_string(i);
      b.norm1.init(arena, p + ".norm1", C, true);
      b.attn.init(arena, p + ".attn", C, cfg.heads, true);
      b.norm2.init(arena, p + ".norm2", C, true);
      b.cross_attn.init(arena, p + ".cross_attn", C, tc.width, cfg.heads);
      b.norm3.init(arena, p + ".norm3", C, true);
      b.mlp.init(arena, p + ".mlp", C, int(C * cfg.mlp_ratio), C);
    }
    norm_final.init(arena, "refine.norm_final", C, true);
    out.init(arena, "refine.out", C, m.action_dim);
  }
};

template <class T>
RefineModel<T>::RefineModel(const RefineConfig& cfg, const ModelConfig& model) : cfg_(cfg), mcfg_(model) {
  impl_ = std::make_unique<Impl>(cfg_, mcfg_, arena_);
  impl_->build();
  arena_.allocate();
}

template <class T>
RefineModel<T>::~RefineModel() = default;

template <class T>
void RefineModel<T>::init_parameters(uint64_t seed) {
  for (int id = 0; id < int(arena_.entries().size()); ++id) {
    const auto& e = arena_.entry(id);
    T* p = arena_.param(id);
    const CounterRng rng(seed, RngStream::kInit, 1, 0, fnv1a64(e.name));
    const bool bias = e.name.size() > 5 && e.name.compare(e.name.size() - 5, 5, ".bias") == 0;
    const bool norm = e.name.find("norm") != std::string::npos;
    InitRule rule = init_xavier();
    if (bias || e.name == "refine.out.weight")
      rule = init_constant(0.0);  // starts as the identity on coarse
    else if (norm)
      rule = init_constant(1.0);
    else if (e.shape.size() < 2 || e.name.find("embedding") != std::string::npos ||
             e.name.find("pos_embed") != std::string::npos)
      rule = init_normal(0.02);
    init_tensor(p, e, rng, rule);
  }
}

template <class T>
void RefineModel<T>::forward(int B, const T* coarse, const T* first_frame, const int32_t* ids, const uint8_t* mask) {
  Impl& im = *impl_;
  im.B = B;
  const int C = cfg_.hidden, Tn = mcfg_.action_steps, L = mcfg_.action_dim, S = mcfg_.tokens_per_frame();
  const int P = mcfg_.patch_dim(), n = im.n(), Lt = mcfg_.text.tokens;
  const int64_t rows = int64_t(B) * n;
  std::vector<uint8_t> no_drop(B, 0);
  im.text.forward(ids, mask, no_drop.data(), B);
  im.coarse_in.assign(coarse, coarse + int64_t(B) * Tn * L);
  im.image_in.assign(first_frame, first_frame + int64_t(B) * S * P);
  Buf<T> ea(int64_t(B) * Tn * C), ei(int64_t(B) * S * C);
  im.action_embed.forward(im.coarse_in.data(), ea.data(), int64_t(B) * Tn);
  im.image_embed.forward(im.image_in.data(), ei.data(), int64_t(B) * S);
  im.x.resize(rows * C);
  const T* pe = arena_.param(im.pos);
  for (int b = 0; b < B; ++b)
    for (int j = 0; j < n; ++j)
      for (int c = 0; c < C; ++c) {
        const T v = j < Tn ? ea[(int64_t(b) * Tn + j) * C + c] : ei[(int64_t(b) * S + j - Tn) * C + c];
        im.x[(int64_t(b) * n + j) * C + c] = v + pe[int64_t(j) * C + c];
      }
  const auto groups = TokenGroups::contiguous(B, n);
  Buf<T> tmp(rows * C);
  auto norm_in = [&](LayerNorm<T>& ln, Buf<T>& xs, Buf<T>& mu, Buf<T>& rs, Buf<T>& nn) {
    xs = im.x;
    mu.resize(rows), rs.resize(rows), nn.resize(rows * C);
    ln.forward(xs.data(), nn.data(), mu.data(), rs.data(), rows);
  };
  for (auto& b : im.blocks) {
    norm_in(b.norm1, b.x1, b.m1, b.r1, b.n1);
    b.attn.forward(b.n1.data(), tmp.data(), rows, groups, nullptr);
    for (int64_t i = 0; i < rows * C; ++i) im.x[i] += tmp[i];
    norm_in(b.norm2, b.x2, b.m2, b.r2, b.n2);
    b.cross_attn.forward(b.n2.data(), rows, im.text.out.data(), int64_t(B) * Lt, groups, TokenGroups::contiguous(B, Lt),
                         im.text.mask.data(), tmp.data());
    for (int64_t i = 0; i < rows * C; ++i) im.x[i] += tmp[i];
    norm_in(b.norm3, b.x3, b.m3, b.r3, b.n3);
    b.mlp.forward(b.n3.data(), tmp.data(), rows);
    for (int64_t i = 0; i < rows * C; ++i) im.x[i] += tmp[i];
  }
  im.mean.resize(rows), im.rstd.resize(rows), im.h.resize(rows * C);
  im.norm_final.forward(im.x.data(), im.h.data(), im.mean.data(), im.rstd.data(), rows);
  im.act_h.resize(int64_t(B) * Tn * C);
  for (int b = 0; b < B; ++b)
    std::copy_n(im.h.data() + int64_t(b) * n * C, int64_t(Tn) * C, im.act_h.data() + int64_t(b) * Tn * C);
  refined_.resize(int64_t(B) * Tn * L);
  im.out.forward(im.act_h.data(), refined_.data(), int64_t(B) * Tn);
  for (size_t i = 0; i < refined_.size(); ++i) refined_[i] += im.coarse_in[i];
}

template <class T>
void RefineModel<T>::backward(const T* dref) {
  Impl& im = *impl_;
  const int B = im.B, C = cfg_.hidden, Tn = mcfg_.action_steps, S = mcfg_.tokens_per_frame();
  const int n = im.n(), Lt = mcfg_.text.tokens;
  const int64_t rows = int64_t(B) * n;
  Buf<T> dact_h(int64_t(B) * Tn * C, T(0));
  im.out.backward(im.act_h.data(), dref, dact_h.data(), int64_t(B) * Tn);
  Buf<T> dh(rows * C, T(0)), dx(rows * C, T(0));
  for (int b = 0; b < B; ++b)
    std::copy_n(dact_h.data() + int64_t(b) * Tn * C, int64_t(Tn) * C, dh.data() + int64_t(b) * n * C);
  im.norm_final.backward(im.x.data(), im.mean.data(), im.rstd.data(), dh.data(), dx.data(), rows);
  const auto groups = TokenGroups::contiguous(B, n);
  Buf<T> dctx(int64_t(B) * Lt * mcfg_.text.width, T(0)), dn(rows * C);
  for (int i = int(im.blocks.size()) - 1; i >= 0; --i) {
    auto& b = im.blocks[i];
    std::fill(dn.begin(), dn.end(), T(0));
    b.mlp.backward(b.n3.data(), dx.data(), dn.data(), rows);
    b.norm3.backward(b.x3.data(), b.m3.data(), b.r3.data(), dn.data(), dx.data(), rows);
    std::fill(dn.begin(), dn.end(), T(0));
    b.cross_attn.backward(b.n2.data(), rows, im.text.out.data(), int64_t(B) * Lt, groups,
                          TokenGroups::contiguous(B, Lt), dx.data(), dn.data(), dctx.data());
    b.norm2.backward(b.x2.data(), b.m2.data(), b.r2.data(), dn.data(), dx.data(), rows);
    std::fill(dn.begin(), dn.end(), T(0));
    b.attn.backward(b.n1.data(), dx.data(), dn.data(), rows, groups, nullptr);
    b.norm1.backward(b.x1.data(), b.m1.data(), b.r1.data(), dn.data(), dx.data(), rows);
  }
  T* dpe = arena_.grad(im.pos);
  Buf<T> dea(int64_t(B) * Tn * C), dei(int64_t(B) * S * C);
  for (int b = 0; b < B; ++b)
    for (int j = 0; j < n; ++j)
      for (int c = 0; c < C; ++c) {
        const T g = dx[(int64_t(b) * n + j) * C + c];
        dpe[int64_t(j) * C + c] += g;
        if (j < Tn)
          dea[(int64_t(b) * Tn + j) * C + c] = g;
        else
          dei[(int64_t(b) * S + j - Tn) * C + c] = g;
      }
  im.action_embed.backward(im.coarse_in.data(), dea.data(), nullptr, int64_t(B) * Tn);
  im.image_embed.backward(im.image_in.data(), dei.data(), nullptr, int64_t(B) * S);
  im.text.backward(dctx.data(), B);
}

template class RefineModel<float>;
template class RefineModel<double>;

namespace {
template <class T>
double train_shard(RefineModel<T>& model, const std::vector<RefineSample>& samples, int global_batch,
                   bool do_backward) {
  const ModelConfig& m = model.model_config();
  const int B = int(samples.size()), Tn = m.action_steps, L = m.action_dim;
  const int S = m.tokens_per_frame(), P = m.patch_dim(), Lt = m.text.tokens;
  Buf<T> coarse(int64_t(B) * Tn * L), target(coarse.size()), img(int64_t(B) * S * P), mask(int64_t(B) * Tn);
  std::vector<int32_t> ids(int64_t(B) * Lt);
  std::vector<uint8_t> tmask(int64_t(B) * Lt);
  for (int b = 0; b < B; ++b) {
    const auto& s = samples[b];
    for (int64_t i = 0; i < int64_t(Tn) * L; ++i) {
      coarse[b * Tn * L + i] = T(s.coarse[i]);
      target[b * Tn * L + i] = T(s.target[i]);
    }
    for (int64_t i = 0; i < int64_t(S) * P; ++i) img[b * S * P + i] = T(s.first_frame[i]);
    for (int t = 0; t < Tn; ++t) mask[b * Tn + t] = T(t > 0 ? 1 : 0);
    std::copy_n(s.text_ids, Lt, ids.data() + int64_t(b) * Lt);
    std::copy_n(s.text_mask, Lt, tmask.data() + int64_t(b) * Lt);
  }
  model.forward(B, coarse.data(), img.data(), ids.data(), tmask.data());
  const double loss = masked_mse_forward(model.refined().data(), target.data(), mask.data(), int64_t(B) * Tn, L);
  if (do_backward) {
    Buf<T> d(coarse.size(), T(0));
    masked_mse_backward(model.refined().data(), target.data(), mask.data(), int64_t(B) * Tn, L,
                        double(B) / global_batch, d.data());
    model.backward(d.data());
  }
  return loss * B;
}
}  // namespace

double refine_train_shard(RefineModel<float>& model, const std::vector<RefineSample>& samples, int global_batch,
                          bool backward) {
  return train_shard(model, samples, global_batch, backward);
}
double refine_train_shard(RefineModel<double>& model, const std::vector<RefineSample>& samples, int global_batch,
                          bool backward) {
  return train_shard(model, samples, global_batch, backward);
}

}  // namespace covar
