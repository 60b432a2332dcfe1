#include "model/plan.h"

namespace covar {
namespace {

// Forward and backward product FLOPs, per sample.
struct Count {
  double fwd = 0, bwd = 0;
  // Linear over `rows` rows; backward computes dW always and dX unless the input needs none.
  void lin(double rows, double in, double out, bool dx = true) {
    const double f = 2 * rows * in * out;
    fwd += f;
    bwd += dx ? 2 * f : f;
  }
  // Attention over groups×(nq×nk) with total width C (heads × head dim).
  void att(double groups, double nq, double nk, double C) {
    fwd += 4 * groups * nq * nk * C;
    bwd += 8 * groups * nq * nk * C;
  }
  void self_attn(double rows, double C, double groups, double len) {
    lin(rows, C, 3 * C);
    att(groups, len, len, C);
    lin(rows, C, C);
  }
  void cross_attn(double rows_q, double C, double rows_c, double Cc, double nq, double nk, double groups) {
    lin(rows_q, C, C);
    lin(rows_c, Cc, 2 * C);
    att(groups, nq, nk, C);
    lin(rows_q, C, C);
  }
  void mlp(double rows, double C, double hidden) {
    lin(rows, C, hidden);
    lin(rows, hidden, C);
  }
  // Conv1d as products: per sample one (Cout × Cin·K) · (Cin·K × Tout) GEMM.
  void conv(double cin, double cout, double k, double tout, bool dx = true) { lin(tout, cin * k, cout, dx); }
  void timestep(double C, double freq) {  // on 2 rows per sample (t and 0)
    lin(2, freq, C, false);
    lin(2, C, C);
    lin(2, C, 6 * C);
  }
};

void count_text(Count& c, const TextConfig& t) {
  if (t.encoder != TextSource::kLearned) {
    if (t.input_width > 0) c.mlp(t.tokens, t.input_width, t.width);  // y_proj, no input gradient
    if (t.input_width > 0) c.bwd -= 2.0 * t.tokens * t.input_width * t.width;
    return;
  }
  const double Lt = t.tokens, Ct = t.width;
  for (int i = 0; i < t.depth; ++i) {
    c.self_attn(Lt, Ct, 1, Lt);
    c.mlp(Lt, Ct, int(Ct * t.mlp_ratio));
  }
}

void count_resblock(Count& c, double cin, double cout, double cond, double k, double len) {
  c.conv(cin, cout, k, len);
  c.conv(cout, cout, k, len);
  c.lin(1, cond, 2 * cout);
  if (cin != cout) c.conv(cin, cout, 1, len);
}

Count count_model(const ModelConfig& m) {
  Count c;
  const double N = m.video_tokens(), S = m.tokens_per_frame(), F = m.frames, C = m.hidden;
  const double P = m.patch_dim(), Lt = m.text.tokens, Ct = m.text.width;
  const double hid = int(C * m.mlp_ratio);
  count_text(c, m.text);
  c.lin(N, P, C, false);
  c.timestep(C, m.freq_dim);
  for (int i = 0; i < m.depth; ++i) {
    c.self_attn(N, C, F, S);  // spatial: F groups of S
    c.self_attn(N, C, S, F);  // temporal: S groups of F
    c.cross_attn(N, C, Lt, Ct, N, Lt, 1);
    c.mlp(N, C, hid);
  }
  c.lin(N, C, P);
  if (!m.with_action) return c;
  const double Ta = m.action_steps, Ca = m.action_hidden, L = m.action_dim;
  const double ahid = int(Ca * m.mlp_ratio);
  c.lin(Ta, L, Ca, false);
  c.lin(Ta, Ca, Ca);
  c.timestep(Ca, m.freq_dim);
  const bool none = m.coupling == Coupling::kNone;
  const double nctx = none ? Lt + S : Lt;
  if (none) c.lin(S, P, Ct, false);
  for (int i = 0; i < m.depth; ++i) {
    if (none) {
      c.self_attn(Ta, Ca, 1, Ta);
    } else if (m.coupling == Coupling::kBridge) {
      c.lin(N, C, 3 * C);
      c.lin(Ta, Ca, 3 * C);
      c.att(1, N + Ta, N + Ta, C);
      c.lin(N, C, C);
      c.lin(Ta, C, Ca);
    } else if (m.coupling == Coupling::kSelf) {
      c.self_attn(N + Ta, C, 1, N + Ta);
    } else {
      c.cross_attn(N, C, Ta, Ca, N, Ta, 1);
      c.cross_attn(Ta, Ca, N, C, Ta, N, 1);
    }
    c.cross_attn(Ta, Ca, nctx, Ct, Ta, nctx, 1);
    c.mlp(Ta, Ca, ahid);
  }
  if (m.action_head == ActionHead::kUnet) {
    const auto& u = m.unet;
    const int levels = int(u.dims.size());
    double len = Ta, prev = Ca;
    std::vector<double> lens;
    for (int i = 0; i < levels; ++i) {
      count_resblock(c, prev, u.dims[i], Ca, u.kernel, len);
      count_resblock(c, u.dims[i], u.dims[i], Ca, u.kernel, len);
      lens.push_back(len);
      if (i + 1 < levels) {
        const double lo = std::floor((len + 2 - 3) / 2) + 1;
        c.conv(u.dims[i], u.dims[i], 3, lo);
        len = lo;
      }
      prev = u.dims[i];
    }
    count_resblock(c, prev, prev, Ca, u.kernel, len);
    count_resblock(c, prev, prev, Ca, u.kernel, len);
    for (int j = 0; j + 1 < levels; ++j) {
      const double din = u.dims[levels - 2 - j], dout = u.dims[levels - 1 - j];
      count_resblock(c, 2 * dout, din, Ca, u.kernel, len);
      count_resblock(c, din, din, Ca, u.kernel, len);
      c.lin(len, din, din * 4);  // ConvTranspose1d(K = 4): (Cout·K × Cin) · (Cin × Tin)
      len = (len - 1) * 2 - 2 + 4;
    }
    c.conv(u.dims[0], u.dims[0], u.kernel, len);  // final Conv1dBlock
    c.conv(u.dims[0], L, 1, len);
  } else {
    for (int i = 0; i < m.resnet_blocks; ++i) c.mlp(Ta, Ca, Ca);
    c.lin(Ta, Ca, L);
  }
  if (m.keypoints > 0) {  // per-pixel 3×3 conv and feature maps (pixels need no gradient)
    const double pixels = double(m.height) * m.width;
    c.lin(pixels, m.channels * 9.0, m.keypoint_hidden, false);
    c.lin(pixels, m.keypoint_hidden, m.keypoints);
    c.lin(1, 2.0 * m.keypoints, Ca);  // the projection into the action tokens
  }
  return c;
}

Count count_refine(const RefineConfig& r, const ModelConfig& m) {
  Count c;
  const double Ta = m.action_steps, S = m.tokens_per_frame(), n = Ta + S, C = r.hidden;
  count_text(c, m.text);
  c.lin(Ta, m.action_dim, C, false);
  c.lin(S, m.patch_dim(), C, false);
  for (int i = 0; i < r.depth; ++i) {
    c.self_attn(n, C, 1, n);
    c.cross_attn(n, C, m.text.tokens, m.text.width, n, m.text.tokens, 1);
    c.mlp(n, C, int(C * r.mlp_ratio));
  }
  c.lin(Ta, C, m.action_dim);
  return c;
}

// Floats forward keeps per sample for backward, by the main caches of each block.
double activation_floats(const ModelConfig& m) {
  const double N = m.video_tokens(), S = m.tokens_per_frame(), F = m.frames, C = m.hidden;
  const double Lt = m.text.tokens, H = m.heads, hid = C * m.mlp_ratio;
  // per attention: input norm (x, n, h) 3NC, qkv 3NC, q/k normed 2NC, output NC, branch NC
  const double attn = 10 * N * C;
  double per_block = 2 * attn + H * (F * S * S + S * F * F);  // + spatial/temporal probs
  per_block += 5 * N * C + H * N * Lt;                        // cross-attention
  per_block += 4 * N * C + 2 * N * hid;                       // MLP and its norm
  double total = m.depth * per_block + 4 * N * C;
  if (m.with_action) {
    const double Ta = m.action_steps, Ca = m.action_hidden, ahid = Ca * m.mlp_ratio;
    double ab = 10 * Ta * Ca + 5 * Ta * Ca + 4 * Ta * Ca + 2 * Ta * ahid;
    if (m.coupling != Coupling::kNone) ab += 3 * N * C + 6 * (N + Ta) * C + H * (N + Ta) * (N + Ta);
    total += m.depth * ab;
  }
  return total;
}

}  // namespace

ModelPlan plan_model(const ModelConfig& m, const RefineConfig* refine) {
  ModelPlan p;
  const CovarModel<float> model(m, false);
  for (const auto& e : model.arena().entries()) {
    p.params[component_of(e.name)] += int64_t(e.numel);
    p.total_params += int64_t(e.numel);
  }
  if (refine) {
    const RefineModel<float> r(*refine, m);
    for (const auto& e : r.arena().entries()) {
      p.params["refine"] += int64_t(e.numel);
      p.total_params += int64_t(e.numel);
    }
    const Count rc = count_refine(*refine, m);
    p.refine_train_flops_per_sample = rc.fwd + rc.bwd;
  }
  const Count c = count_model(m);
  p.forward_flops_per_sample = c.fwd;
  p.train_flops_per_sample = c.fwd + c.bwd;
  p.activation_bytes_per_sample = 4 * activation_floats(m);
  p.state_bytes = 4.0 * 5 * double(p.total_params);
  return p;
}

}  // namespace covar
