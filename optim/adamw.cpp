#include "optim/adamw.h"

#include <algorithm>
#include <bit>
#include <cmath>
#include <cstdint>

#include <fmt/format.h>
#include <spdlog/spdlog.h>

#include "core/config.h"
#include "core/error.h"
#include "optim/glob.h"

namespace covar {

namespace {
// 1 for NaN and +-Inf (all-ones exponent), else 0: branch-free, so loops using it vectorize.
inline uint32_t exponent_all_ones(float x) {
  return uint32_t((std::bit_cast<uint32_t>(x) & 0x7f800000u) == 0x7f800000u);
}
}  // namespace

void read_config(const ConfigNode& n, OptimConfig& c) {
  n.read_in_range("lr", c.lr, 0.0, 1e3);
  std::vector<double> betas = {c.beta1, c.beta2};
  if (n.read("betas", betas)) {
    if (betas.size() != 2) n.fail("betas", fmt::format("expected 2 values, got {}", betas.size()));
    for (double b : betas)
      if (!(b >= 0.0 && b < 1.0)) n.fail("betas", fmt::format("{} is out of range [0, 1)", b));
    c.beta1 = betas[0], c.beta2 = betas[1];
  }
  n.read_in_range("eps", c.eps, 0.0, 1.0);
  n.read_in_range("weight_decay", c.weight_decay, 0.0, 1e3);
  n.read_in_range("grad_clip", c.grad_clip, 0.0, 1e12);
  for (const ConfigNode& g : n.children("groups")) {
    ParamGroupConfig pg;
    g.require("pattern", pg.pattern);
    g.read_in_range("lr_mult", pg.lr_mult, 0.0, 1e6);
    double wd = 0;
    if (g.read_in_range("weight_decay", wd, 0.0, 1e3)) pg.weight_decay = wd;
    g.read("frozen", pg.frozen);
    g.read_in_range<int64_t>("frozen_until_step", pg.frozen_until_step, 0, INT64_MAX);
    g.check_unknown();
    c.groups.push_back(std::move(pg));
  }
  n.check_unknown();
}

AdamW::AdamW(OptimConfig config, const std::vector<TensorEntry>& entries, size_t size)
    : config_(std::move(config)),
      entries_(entries),
      group_(entries.size(), -1),
      m_(size, 0.0f),
      v_(size, 0.0f),
      tensor_steps_(entries.size(), 0) {
  std::vector<size_t> hits(config_.groups.size(), 0);
  for (size_t i = 0; i < entries_.size(); ++i) {
    COVAR_ASSERT(entries_[i].offset + entries_[i].numel <= size);
    for (size_t g = 0; g < config_.groups.size(); ++g)
      if (glob_match(config_.groups[g].pattern, entries_[i].name)) {
        group_[i] = static_cast<int>(g);
        ++hits[g];
        break;
      }
  }
  for (size_t g = 0; g < hits.size(); ++g)
    if (hits[g] == 0)
      spdlog::warn(
          "optim.groups[{}]: pattern '{}' matches no parameter (or only ones an earlier "
          "group took)",
          g, config_.groups[g].pattern);
}

bool AdamW::trainable(size_t tensor, int64_t step) const {
  const int g = group_[tensor];
  if (g < 0) return true;
  const ParamGroupConfig& pg = config_.groups[g];
  return !pg.frozen && step >= pg.frozen_until_step;
}

std::vector<std::string> AdamW::describe() const {
  std::vector<std::string> out;
  for (int g = -1; g < static_cast<int>(config_.groups.size()); ++g) {
    size_t tensors = 0, params = 0;
    for (size_t i = 0; i < entries_.size(); ++i)
      if (group_[i] == g) ++tensors, params += entries_[i].numel;
    if (g < 0) {
      out.push_back(fmt::format("default: lr_mult 1 weight_decay {} ({} tensors, {} params)", config_.weight_decay,
                                tensors, params));
      continue;
    }
    const ParamGroupConfig& pg = config_.groups[g];
    out.push_back(fmt::format(
        "'{}': lr_mult {} weight_decay {}{}{} ({} tensors, {} params)", pg.pattern, pg.lr_mult,
        pg.weight_decay.value_or(config_.weight_decay), pg.frozen ? " frozen" : "",
        pg.frozen_until_step > 0 ? fmt::format(" frozen_until_step {}", pg.frozen_until_step) : std::string(), tensors,
        params));
  }
  return out;
}

double global_grad_norm(const std::vector<TensorEntry>& entries, std::span<const float> grads,
                        const std::vector<bool>* include) {
  double sum = 0.0;
  for (size_t i = 0; i < entries.size(); ++i) {
    if (include && !(*include)[i]) continue;
    const float* g = grads.data() + entries[i].offset;
    for (size_t j = 0; j < entries[i].numel; ++j) sum += static_cast<double>(g[j]) * g[j];
  }
  return std::sqrt(sum);
}

StepReport AdamW::step(std::span<float> params, std::span<const float> grads, double lr, int64_t step) {
  COVAR_ASSERT(params.size() == m_.size() && grads.size() == m_.size(),
               "AdamW: buffers of {} / {} elements for an optimizer of {}", params.size(), grads.size(), m_.size());
  StepReport r;
  r.lr = lr;
  std::vector<bool>& train = train_;  // kept: no allocation per step
  train.assign(entries_.size(), false);
  for (size_t i = 0; i < entries_.size(); ++i) train[i] = trainable(i, step);

  // A sum of float squares in double cannot overflow, so it is non-finite iff a grad is.
  r.grad_norm = global_grad_norm(entries_, grads, &train);
  if (!std::isfinite(r.grad_norm)) {
    ++skipped_;
    spdlog::warn("step {}: non-finite gradient (norm {}), update skipped ({} skipped so far)", step, r.grad_norm,
                 skipped_);
    return r;
  }
  if (config_.grad_clip > 0.0 && r.grad_norm > config_.grad_clip)
    r.clip_scale = config_.grad_clip / (r.grad_norm + 1e-6);  // as torch.nn.utils.clip_grad_norm_

  // What the update may change (trainable tensors), kept to undo a non-finite update.
  undo_p_.resize(m_.size()), undo_m_.resize(m_.size()), undo_v_.resize(m_.size());
  auto save_or_restore = [&](bool restore) {
    for (size_t i = 0; i < entries_.size(); ++i) {
      if (!train[i]) continue;
      const size_t o = entries_[i].offset, n = entries_[i].numel;
      for (auto [live, kept] : {std::pair{params.data(), undo_p_.data()}, std::pair{m_.data(), undo_m_.data()},
                                std::pair{v_.data(), undo_v_.data()}})
        restore ? std::copy_n(kept + o, n, live + o) : std::copy_n(live + o, n, kept + o);
    }
  };
  save_or_restore(false);
  undo_steps_ = tensor_steps_;
  const double b1 = config_.beta1, b2 = config_.beta2, eps = config_.eps;
  uint32_t nonfinite = 0;  // an updated weight or moment is NaN/Inf
  for (size_t i = 0; i < entries_.size(); ++i) {
    if (!train[i]) continue;
    const int gi = group_[i];
    const double lr_t = lr * (gi < 0 ? 1.0 : config_.groups[gi].lr_mult);
    const double wd = gi < 0 ? config_.weight_decay : config_.groups[gi].weight_decay.value_or(config_.weight_decay);
    const int64_t t = ++tensor_steps_[i];
    const double bc1 = 1.0 - std::pow(b1, static_cast<double>(t));
    const double bc2 = 1.0 - std::pow(b2, static_cast<double>(t));
    const double step_size = lr_t / bc1, inv_sqrt_bc2 = 1.0 / std::sqrt(bc2);
    const double decay = 1.0 - lr_t * wd, scale = r.clip_scale;
    float* p = params.data() + entries_[i].offset;
    const float* g = grads.data() + entries_[i].offset;
    float* m = m_.data() + entries_[i].offset;
    float* v = v_.data() + entries_[i].offset;
    for (size_t j = 0; j < entries_[i].numel; ++j) {
      const double gj = static_cast<double>(g[j]) * scale;
      const double mj = b1 * m[j] + (1.0 - b1) * gj;
      const double vj = b2 * v[j] + (1.0 - b2) * gj * gj;
      m[j] = static_cast<float>(mj);
      v[j] = static_cast<float>(vj);
      // PyTorch: p *= 1 - lr*wd; p -= lr/bc1 * m / (sqrt(v)/sqrt(bc2) + eps)
      const double pj = static_cast<double>(p[j]) * decay;
      p[j] = static_cast<float>(pj - step_size * mj / (std::sqrt(vj) * inv_sqrt_bc2 + eps));
      nonfinite |= exponent_all_ones(m[j]) | exponent_all_ones(v[j]) | exponent_all_ones(p[j]);
    }
  }
  if (nonfinite) {
    save_or_restore(true);
    tensor_steps_.swap(undo_steps_);
    ++skipped_;
    r.nonfinite_update = true;
    spdlog::warn(
        "step {}: the update made a weight or moment non-finite (lr {}), update skipped "
        "({} skipped so far)",
        step, lr, skipped_);
    return r;
  }
  r.applied = true;
  return r;
}

bool all_finite(std::span<const float> x) {
  uint32_t bad = 0;
  for (const float v : x) bad |= exponent_all_ones(v);
  return bad == 0;
}

}  // namespace covar
