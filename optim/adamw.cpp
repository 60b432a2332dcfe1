#include "optim/adamw.h"

#include <algorithm>
#include <bit>
#include <cmath>
#include <cstdint>

#include <fmt/format.h>
#include <spdlog/spdlog.h>

#include "core/config.h"
#include "core/error.h"
#include "core/parallel.h"
#include "optim/glob.h"

namespace covar {

namespace {
// 1 for NaN and +-Inf (all-ones exponent), else 0: branch-free, so loops using it vectorize.
inline uint32_t exponent_all_ones(float x) {
  return uint32_t((std::bit_cast<uint32_t>(x) & 0x7f800000u) == 0x7f800000u);
}
struct AdamConstants {
  double b1, b2, eps, scale;
};
// The update of n elements into np, nm, nv (none aliases another); 1 when an updated value is
// NaN or Inf. Restrict pointers and float temporaries let GCC vectorize it (docs/performance.md).
uint32_t adam_update(const float* __restrict p, const float* __restrict g, const float* __restrict m,
                     const float* __restrict v, float* __restrict np, float* __restrict nm, float* __restrict nv,
                     size_t n, AdamConstants c, double step_size, double inv_sqrt_bc2, double decay) {
  uint32_t nonfinite = 0;
  for (size_t j = 0; j < n; ++j) {
    const double gj = static_cast<double>(g[j]) * c.scale;
    const double mj = c.b1 * m[j] + (1.0 - c.b1) * gj;
    const double vj = c.b2 * v[j] + (1.0 - c.b2) * gj * gj;
    const float fm = static_cast<float>(mj), fv = static_cast<float>(vj);
    // PyTorch: p *= 1 - lr*wd; p -= lr/bc1 * m / (sqrt(v)/sqrt(bc2) + eps)
    const double pj = static_cast<double>(p[j]) * decay;
    const float fp = static_cast<float>(pj - step_size * mj / (std::sqrt(vj) * inv_sqrt_bc2 + c.eps));
    nm[j] = fm, nv[j] = fv, np[j] = fp;
    nonfinite |= exponent_all_ones(fm) | exponent_all_ones(fv) | exponent_all_ones(fp);
  }
  return nonfinite;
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
      tensor_steps_(entries.size(), 0),
      // Touched now, so that the first step that writes one (with workers, the weights' scratch
      // only in a stage's last step) does not pay its page faults.
      next_p_(size, 0.0f),
      next_m_(size, 0.0f),
      next_v_(size, 0.0f) {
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

double sum_of_squares(const float* g, size_t n) {
  // Lane j sums the elements j, j + 8, j + 16, ...; a square of a float is exact in double, so a
  // fused multiply-add gives the same sums as a multiply and an add.
  static_assert(kGradNormLanes == 8, "the lanes are added pairwise below");
  double lane[kGradNormLanes] = {};
  size_t i = 0;
  for (; i + kGradNormLanes <= n; i += kGradNormLanes)
    for (size_t j = 0; j < kGradNormLanes; ++j) lane[j] += static_cast<double>(g[i + j]) * g[i + j];
  for (size_t j = 0; i + j < n; ++j) lane[j] += static_cast<double>(g[i + j]) * g[i + j];
  return ((lane[0] + lane[1]) + (lane[2] + lane[3])) + ((lane[4] + lane[5]) + (lane[6] + lane[7]));
}

double global_grad_norm(const std::vector<TensorEntry>& entries, std::span<const float> grads,
                        const std::vector<bool>* include, std::vector<double>* scratch) {
  std::vector<double> own;
  std::vector<double>& per_tensor = scratch ? *scratch : own;
  per_tensor.assign(entries.size(), 0.0);
  double* const sums = per_tensor.data();
  parallel_for(static_cast<int>(entries.size()), [&](int i) {
    if (!include || (*include)[size_t(i)])
      sums[i] = sum_of_squares(grads.data() + entries[size_t(i)].offset, entries[size_t(i)].numel);
  });
  double sum = 0.0;
  for (size_t i = 0; i < entries.size(); ++i) sum += sums[i];
  return std::sqrt(sum);
}

StepReport AdamW::step(std::span<float> params, std::span<const float> grads, double lr, int64_t step,
                       UpdateSink* sink) {
  COVAR_ASSERT(params.size() == m_.size() && grads.size() == m_.size(),
               "AdamW: buffers of {} / {} elements for an optimizer of {}", params.size(), grads.size(), m_.size());
  StepReport r;
  r.lr = lr;
  std::vector<bool>& train = train_;  // kept: no allocation per step
  train.assign(entries_.size(), false);
  for (size_t i = 0; i < entries_.size(); ++i) train[i] = trainable(i, step);

  // A sum of float squares in double cannot overflow, so it is non-finite iff a grad is.
  r.grad_norm = global_grad_norm(entries_, grads, &train, &norm_sums_);
  if (!std::isfinite(r.grad_norm)) {
    ++skipped_;
    spdlog::warn("step {}: non-finite gradient (norm {}), update skipped ({} skipped so far)", step, r.grad_norm,
                 skipped_);
    return r;
  }
  if (config_.grad_clip > 0.0 && r.grad_norm > config_.grad_clip)
    r.clip_scale = config_.grad_clip / (r.grad_norm + 1e-6);  // as torch.nn.utils.clip_grad_norm_

  // The update is written to scratch buffers of the same layout (next_p_, next_m_, next_v_; the
  // weights to the sink's buffer when it has one) and committed only when every updated weight
  // and moment is finite, so a skipped step changes nothing and a step that is not skipped copies
  // nothing beforehand. The elementwise pass runs in pieces that depend on the tensor sizes only
  // (core/parallel.h): the same bits for any thread count. With a sink the pieces cover the whole
  // vector in order, in bands of sink->band() floats (each band a parallel pass, then ready()).
  std::span<float> dest = sink ? sink->destination() : std::span<float>();
  if (dest.empty()) dest = next_p_;
  COVAR_ASSERT(dest.size() == m_.size(), "AdamW: a sink buffer of {} floats for {}", dest.size(), m_.size());
  constexpr size_t kPiece = size_t{1} << 16;
  std::vector<Piece>& pieces = pieces_;
  pieces.clear();
  const size_t band = std::max<size_t>(sink ? sink->band() : m_.size(), 1);
  auto add = [&](size_t tensor, size_t o, size_t n, bool update) {  // [o, o + n), split at pieces and bands
    for (size_t b = o, e; b < o + n; b = e) {
      e = std::min({o + n, b + kPiece, (b / band + 1) * band});
      pieces.push_back({tensor, b, e, update});
    }
  };
  bool all_train = true;
  size_t covered = 0;  // with a sink: the vector is covered up to here
  for (size_t i = 0; i < entries_.size(); ++i) {
    all_train = all_train && train[i];
    const size_t o = entries_[i].offset, n = entries_[i].numel;
    if (sink) {
      COVAR_ASSERT(o >= covered, "AdamW: tensor {} at {} overlaps the one before (up to {})", i, o, covered);
      add(i, covered, o - covered, false);  // padding
      covered = o + n;
    }
    if (train[i] || sink) add(i, o, n, train[i]);
  }
  if (sink) add(0, covered, m_.size() - covered, false);
  const double b1 = config_.beta1, b2 = config_.beta2, eps = config_.eps, scale = r.clip_scale;
  std::vector<Scalars>& sc = scalars_;
  sc.assign(entries_.size(), {});
  for (size_t i = 0; i < entries_.size(); ++i) {
    if (!train[i]) continue;
    const int gi = group_[i];
    const double lr_t = lr * (gi < 0 ? 1.0 : config_.groups[gi].lr_mult);
    const double wd = gi < 0 ? config_.weight_decay : config_.groups[gi].weight_decay.value_or(config_.weight_decay);
    const double t = static_cast<double>(tensor_steps_[i] + 1);
    const double bc1 = 1.0 - std::pow(b1, t), bc2 = 1.0 - std::pow(b2, t);
    sc[i] = {lr_t / bc1, 1.0 / std::sqrt(bc2), 1.0 - lr_t * wd};
  }
  std::vector<uint32_t>& bad = piece_bad_;  // per piece: an updated weight or moment is NaN/Inf
  bad.assign(pieces.size(), 0);
  auto run = [&](int k) {
    const Piece& pc = pieces[size_t(k)];
    const size_t b = pc.begin, n = pc.end - pc.begin;
    if (!pc.update) {
      std::copy_n(params.data() + b, n, dest.data() + b);
      return;
    }
    const Scalars& s = sc[pc.tensor];
    bad[size_t(k)] = adam_update(params.data() + b, grads.data() + b, m_.data() + b, v_.data() + b, dest.data() + b,
                                 next_m_.data() + b, next_v_.data() + b, n, {b1, b2, eps, scale}, s.step_size,
                                 s.inv_sqrt_bc2, s.decay);
  };
  for (size_t first = 0; first < pieces.size();) {  // one band at a time
    size_t last = first + 1;
    while (last < pieces.size() && pieces[last].begin / band == pieces[first].begin / band) ++last;
    parallel_for(static_cast<int>(last - first), [&](int k) { run(int(first) + k); });
    if (sink) sink->ready(dest, last == pieces.size() ? dest.size() : pieces[last].begin);
    first = last;
  }
  if (std::any_of(bad.begin(), bad.end(), [](uint32_t b) { return b != 0; })) {
    ++skipped_;
    r.nonfinite_update = true;
    spdlog::warn(
        "step {}: the update made a weight or moment non-finite (lr {}), update skipped "
        "({} skipped so far)",
        step, lr, skipped_);
    return r;
  }
  // Commit: the moments by swapping buffers when every tensor trained (the scratch then holds
  // the old moments, whose untouched padding is zero like the new ones'), else range by range;
  // the weights by copying (they live in the caller's arena).
  if (all_train) {
    m_.swap(next_m_);
    v_.swap(next_v_);
  }
  parallel_for(static_cast<int>(pieces.size()), [&](int k) {
    const Piece& pc = pieces[size_t(k)];
    if (!pc.update) return;
    const size_t n = pc.end - pc.begin;
    std::copy_n(dest.data() + pc.begin, n, params.data() + pc.begin);
    if (!all_train) {
      std::copy_n(next_m_.data() + pc.begin, n, m_.data() + pc.begin);
      std::copy_n(next_v_.data() + pc.begin, n, v_.data() + pc.begin);
    }
  });
  for (size_t i = 0; i < entries_.size(); ++i)
    if (train[i]) ++tensor_steps_[i];
  r.applied = true;
  return r;
}

bool all_finite(std::span<const float> x) {
  uint32_t bad = 0;
  for (const float v : x) bad |= exponent_all_ones(v);
  return bad == 0;
}

}  // namespace covar
