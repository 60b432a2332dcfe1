// Gradient checks (central differences in double) for every layer of the numerical core, plus
// closed-form forward checks. Each gradient test projects the layer output onto a fixed random
// vector w, so loss = Σ y·w and dy = w.
#include <gtest/gtest.h>

#include <cmath>
#include <numeric>

#include "model/attention.h"
#include "model/conv1d.h"
#include "model/keypoints.h"
#include "model/layers.h"
#include "model/vecmath.h"
#include "testing/gradcheck.h"

namespace covar {
namespace {

using testing::check_gradients;
using testing::fill_random;
using testing::GradTensor;
using testing::random_values;
using V = std::vector<double>;

// Randomises every parameter of an arena and returns the arena's tensors as GradTensors.
std::vector<GradTensor> arena_tensors(ParamArena<double>& a, uint64_t seed, double scale = 0.5) {
  fill_random(a.params().data(), a.size(), seed, scale);
  std::vector<GradTensor> out;
  for (int i = 0; i < int(a.entries().size()); ++i)
    out.push_back({a.entry(i).name, a.param(i), a.grad(i), a.entry(i).numel});
  return out;
}

// An elementwise activation: x (n) -> y (n).
template <class Fwd, class Bwd>
void check_activation(const char* name, Fwd fwd, Bwd bwd) {
  const int n = 40;
  V x = random_values(n, 11, 3.0), dx(n), y(n);
  const V w = random_values(n, 12);
  auto r = check_gradients(
      name, {{"x", x.data(), dx.data(), x.size()}},
      [&] {
        fwd(x.data(), y.data(), n);
        return testing::dot(y, w);
      },
      [&] { bwd(x.data(), w.data(), dx.data(), n); });
  EXPECT_GRADIENTS_OK(r);
}

TEST(GradCheck, GeluTanh) {
  check_activation("gelu_tanh", gelu_tanh_forward<double>, gelu_tanh_backward<double>);
}
TEST(GradCheck, SiLU) {
  check_activation("silu", silu_forward<double>, silu_backward<double>);
}
TEST(GradCheck, Mish) {
  check_activation("mish", mish_forward<double>, mish_backward<double>);
}

void check_linear(bool bias) {
  ParamArena<double> a;
  Linear<double> lin;
  lin.init(a, "fc", 7, 5, bias);
  a.allocate();
  auto tensors = arena_tensors(a, 3);
  const int rows = 6;
  V x = random_values(rows * 7, 4), dx(x.size()), y(rows * 5);
  const V w = random_values(y.size(), 5);
  tensors.push_back({"x", x.data(), dx.data(), x.size()});
  auto r = check_gradients(
      bias ? "linear" : "linear_no_bias", tensors,
      [&] {
        lin.forward(x.data(), y.data(), rows);
        return testing::dot(y, w);
      },
      [&] { lin.backward(x.data(), w.data(), dx.data(), rows); });
  EXPECT_GRADIENTS_OK(r);
}
TEST(GradCheck, Linear) {
  check_linear(true);
}
TEST(GradCheck, LinearNoBias) {
  check_linear(false);
}

// Large enough that the product is cut into several tiles (rows > 256).
TEST(GradCheck, LinearTiled) {
  ParamArena<double> a;
  Linear<double> lin;
  lin.init(a, "fc", 9, 300, true);
  a.allocate();
  auto tensors = arena_tensors(a, 3);
  const int rows = 520;
  V x = random_values(rows * 9, 4), dx(x.size()), y(rows * 300);
  const V w = random_values(y.size(), 5);
  tensors.push_back({"x", x.data(), dx.data(), x.size()});
  auto r = check_gradients(
      "linear_tiled", tensors,
      [&] {
        lin.forward(x.data(), y.data(), rows);
        return testing::dot(y, w);
      },
      [&] { lin.backward(x.data(), w.data(), dx.data(), rows); });
  EXPECT_GRADIENTS_OK(r);
}

void check_layernorm(bool affine) {
  ParamArena<double> a;
  LayerNorm<double> ln;
  ln.init(a, "norm", 8, affine);
  a.allocate();
  auto tensors = arena_tensors(a, 6);
  const int rows = 5;
  V x = random_values(rows * 8, 7, 2.0), dx(x.size()), y(x.size()), mean(rows), rstd(rows);
  const V w = random_values(y.size(), 8);
  tensors.push_back({"x", x.data(), dx.data(), x.size()});
  auto r = check_gradients(
      affine ? "layernorm" : "layernorm_no_affine", tensors,
      [&] {
        ln.forward(x.data(), y.data(), mean.data(), rstd.data(), rows);
        return testing::dot(y, w);
      },
      [&] { ln.backward(x.data(), mean.data(), rstd.data(), w.data(), dx.data(), rows); });
  EXPECT_GRADIENTS_OK(r);
}
TEST(GradCheck, LayerNorm) {
  check_layernorm(true);
}
TEST(GradCheck, LayerNormNoAffine) {
  check_layernorm(false);
}

TEST(GradCheck, RMSNorm) {
  ParamArena<double> a;
  RMSNorm<double> n;
  n.init(a, "q_norm", 8);
  a.allocate();
  auto tensors = arena_tensors(a, 9);
  const int rows = 5;
  V x = random_values(rows * 8, 10, 2.0), dx(x.size()), y(x.size()), rr(rows);
  const V w = random_values(y.size(), 11);
  tensors.push_back({"x", x.data(), dx.data(), x.size()});
  auto r = check_gradients(
      "rmsnorm", tensors,
      [&] {
        n.forward(x.data(), y.data(), rr.data(), rows);
        return testing::dot(y, w);
      },
      [&] { n.backward(x.data(), rr.data(), w.data(), dx.data(), rows); });
  EXPECT_GRADIENTS_OK(r);
}

TEST(GradCheck, GroupNorm) {
  ParamArena<double> a;
  GroupNorm<double> gn;
  gn.init(a, "norm", 2, 6);
  a.allocate();
  auto tensors = arena_tensors(a, 12);
  const int B = 2, len = 5;
  V x = random_values(B * 6 * len, 13, 2.0), dx(x.size()), y(x.size()), mean(B * 2), rstd(B * 2);
  const V w = random_values(y.size(), 14);
  tensors.push_back({"x", x.data(), dx.data(), x.size()});
  auto r = check_gradients(
      "groupnorm", tensors,
      [&] {
        gn.forward(x.data(), y.data(), mean.data(), rstd.data(), B, len);
        return testing::dot(y, w);
      },
      [&] { gn.backward(x.data(), mean.data(), rstd.data(), w.data(), dx.data(), B, len); });
  EXPECT_GRADIENTS_OK(r);
}

struct ConvCase {
  int kernel, stride, pad;
};
class Conv1dGrad : public ::testing::TestWithParam<ConvCase> {};

TEST_P(Conv1dGrad, InputAndParameters) {
  const auto c = GetParam();
  ParamArena<double> a;
  Conv1d<double> conv;
  conv.init(a, "conv", 3, 4, c.kernel, c.stride, c.pad);
  a.allocate();
  auto tensors = arena_tensors(a, 15);
  const int B = 2, tin = 9, tout = conv.out_len(tin);
  V x = random_values(B * 3 * tin, 16), dx(x.size()), y(B * 4 * tout);
  const V w = random_values(y.size(), 17);
  Buf<double> cols;
  tensors.push_back({"x", x.data(), dx.data(), x.size()});
  auto r = check_gradients(
      "conv1d_k" + std::to_string(c.kernel) + "_s" + std::to_string(c.stride) + "_p" + std::to_string(c.pad), tensors,
      [&] {
        conv.forward(x.data(), y.data(), B, tin, cols);
        return testing::dot(y, w);
      },
      [&] { conv.backward(x.data(), w.data(), dx.data(), B, tin, cols); });
  EXPECT_GRADIENTS_OK(r);
}
INSTANTIATE_TEST_SUITE_P(Shapes, Conv1dGrad,
                         ::testing::Values(ConvCase{3, 1, 1}, ConvCase{5, 1, 2}, ConvCase{3, 2, 1}, ConvCase{1, 1, 0}));

TEST(GradCheck, ConvTranspose1dUpsample) {
  ParamArena<double> a;
  ConvTranspose1d<double> up;
  up.init(a, "up", 4, 3, 4, 2, 1);  // Diffusion Policy's Upsample1d
  a.allocate();
  auto tensors = arena_tensors(a, 18);
  const int B = 2, tin = 4, tout = up.out_len(tin);
  ASSERT_EQ(tout, 2 * tin);
  V x = random_values(B * 4 * tin, 19), dx(x.size()), y(B * 3 * tout);
  const V w = random_values(y.size(), 20);
  Buf<double> cols;
  tensors.push_back({"x", x.data(), dx.data(), x.size()});
  auto r = check_gradients(
      "conv_transpose1d_upsample", tensors,
      [&] {
        up.forward(x.data(), y.data(), B, tin, cols);
        return testing::dot(y, w);
      },
      [&] { up.backward(x.data(), w.data(), dx.data(), B, tin, cols); });
  EXPECT_GRADIENTS_OK(r);
}

TEST(GradCheck, SpatialSoftmaxKeypoints) {
  ParamArena<double> a;
  Keypoints<double> kp;
  kp.init(a, "kp", 2, 5, 4, 6, 3);
  a.allocate();
  auto tensors = arena_tensors(a, 31);
  const int B = 2;
  const V frame = random_values(size_t(B) * 2 * 5 * 4, 32, 1.5);
  const V w = random_values(size_t(B) * kp.out_dim(), 33);
  auto r = check_gradients(
      "keypoints", tensors,
      [&] {
        kp.forward(frame.data(), B);
        return testing::dot(V(kp.out.begin(), kp.out.end()), w);
      },
      [&] { kp.backward(w.data(), B); });
  EXPECT_GRADIENTS_OK(r);
}

// The same with the hidden features FiLM-modulated by a text vector (model.keypoint_film): the
// gradients of the FiLM weights and of the text input.
TEST(GradCheck, SpatialSoftmaxKeypointsWithTextFilm) {
  ParamArena<double> a;
  Keypoints<double> kp;
  kp.init(a, "kp", 2, 5, 4, 6, 3, 7);
  a.allocate();
  auto tensors = arena_tensors(a, 34);
  const int B = 2;
  const V frame = random_values(size_t(B) * 2 * 5 * 4, 35, 1.5);
  V text = random_values(size_t(B) * 7, 36);
  const V w = random_values(size_t(B) * kp.out_dim(), 37);
  V dtext(text.size(), 0.0);
  tensors.push_back({"text", text.data(), dtext.data(), text.size()});
  auto r = check_gradients(
      "keypoints_film", tensors,
      [&] {
        kp.forward(frame.data(), B, text.data());
        return testing::dot(V(kp.out.begin(), kp.out.end()), w);
      },
      [&] {
        kp.backward(w.data(), B);
        for (size_t i = 0; i < dtext.size(); ++i) dtext[i] += kp.dtext[i];
      });
  EXPECT_GRADIENTS_OK(r);
}

// One bright pixel and a feature that responds to brightness: with a sharp enough softmax the
// keypoint sits on that pixel's centre, in [-1, 1] image coordinates (x along the width).
TEST(Forward, KeypointFindsTheBrightPixel) {
  ParamArena<double> a;
  Keypoints<double> kp;
  const int H = 6, W = 8;
  kp.init(a, "kp", 1, H, W, 1, 1);
  a.allocate();
  a.param(kp.conv.weight)[4] = 1.0;  // the centre tap of the 3×3 neighbourhood
  a.param(kp.features.weight)[0] = 1.0;
  a.param(kp.log_scale)[0] = std::log(40.0);
  V frame(size_t(H) * W, 0.0);
  const int y = 4, x = 1;
  frame[size_t(y) * W + x] = 1.0;
  kp.forward(frame.data(), 1);
  EXPECT_NEAR(kp.out[0], 2.0 * (x + 0.5) / W - 1.0, 1e-6);
  EXPECT_NEAR(kp.out[1], 2.0 * (y + 0.5) / H - 1.0, 1e-6);
  // A uniform frame gives the image centre.
  std::fill(frame.begin(), frame.end(), 0.3);
  kp.forward(frame.data(), 1);
  EXPECT_NEAR(kp.out[0], 0.0, 1e-12);
  EXPECT_NEAR(kp.out[1], 0.0, 1e-12);
}

TEST(GradCheck, Embedding) {
  ParamArena<double> a;
  Embedding<double> emb;
  emb.init(a, "tok", 6, 4);
  a.allocate();
  auto tensors = arena_tensors(a, 21);
  const std::vector<int32_t> ids = {3, 0, 3, 5, 1};
  V y(ids.size() * 4);
  const V w = random_values(y.size(), 22);
  auto r = check_gradients(
      "embedding", tensors,
      [&] {
        emb.forward(ids.data(), y.data(), int64_t(ids.size()));
        return testing::dot(y, w);
      },
      [&] { emb.backward(ids.data(), w.data(), int64_t(ids.size())); });
  EXPECT_GRADIENTS_OK(r);
}

TEST(GradCheck, ModulateAndGatedResidual) {
  Workspace ws;
  const int rows = 6, C = 5, M = 3, ld = 3 * C;  // table rows hold [shift | scale | gate]
  const std::vector<int32_t> mod_row = {0, 0, 1, 2, 2, 1};
  V x = random_values(rows * C, 23), dx(x.size()), table = random_values(M * ld, 24), dtable(table.size()),
    ybr = random_values(rows * C, 25), dybr(ybr.size());
  V h(rows * C), out(rows * C);
  const V w = random_values(out.size(), 26);
  auto r = check_gradients(
      "modulate_gated_residual",
      {{"x", x.data(), dx.data(), x.size()},
       {"shift_scale_gate", table.data(), dtable.data(), table.size()},
       {"branch", ybr.data(), dybr.data(), ybr.size()}},
      [&] {
        // out = h + gate·branch with h = x·(1+scale)+shift
        modulate_forward(x.data(), table.data(), table.data() + C, ld, mod_row.data(), h.data(), rows, C);
        out = h;
        gated_residual_forward(ybr.data(), table.data() + 2 * C, ld, mod_row.data(), out.data(), rows, C);
        return testing::dot(out, w);
      },
      [&] {
        gated_residual_backward(ybr.data(), table.data() + 2 * C, ld, mod_row.data(), w.data(), dybr.data(),
                                dtable.data() + 2 * C, rows, C, ws);
        modulate_backward(x.data(), table.data() + C, ld, mod_row.data(), w.data(), dx.data(), dtable.data(),
                          dtable.data() + C, rows, C, ws);
      });
  EXPECT_GRADIENTS_OK(r);
}

TEST(GradCheck, TimestepEmbedding) {
  const int n = 4, dim = 8;
  V t = {0.1, 0.5, 0.9, 0.33}, dt(n), y(n * dim);
  const V w = random_values(y.size(), 27);
  auto r = check_gradients(
      "timestep_embedding", {{"t", t.data(), dt.data(), t.size()}},
      [&] {
        // Open-Sora feeds t·1000; a smaller period keeps the check well conditioned.
        timestep_embedding_forward(t.data(), y.data(), n, dim, 100.0);
        return testing::dot(y, w);
      },
      [&] { timestep_embedding_backward(t.data(), w.data(), dt.data(), n, dim, 100.0); });
  EXPECT_GRADIENTS_OK(r);
}

TEST(GradCheck, PatchifyUnpatchify) {
  const PatchGrid g{2, 2, 3, 4, 6, 2};
  const size_t n = 2 * 2 * 3 * 4 * 6;
  V video = random_values(n, 28), dvideo(n), tok(n), back(n), dtok(n), tok_in = random_values(n, 30), dtok_in(n);
  const V w = random_values(n, 29);
  auto r = check_gradients(
      "patchify", {{"video", video.data(), dvideo.data(), n}},
      [&] {
        patchify(g, video.data(), tok.data());
        return testing::dot(tok, w);
      },
      [&] { patchify_backward(g, w.data(), dvideo.data()); });
  EXPECT_GRADIENTS_OK(r);
  auto r2 = check_gradients(
      "unpatchify", {{"tokens", tok_in.data(), dtok_in.data(), n}},
      [&] {
        unpatchify(g, tok_in.data(), back.data());
        return testing::dot(back, w);
      },
      [&] { unpatchify_backward(g, w.data(), dtok_in.data()); });
  EXPECT_GRADIENTS_OK(r2);
}

TEST(GradCheck, MaskedMse) {
  const int rows = 5, D = 3;
  V p = random_values(rows * D, 31), dp(p.size());
  const V t = random_values(rows * D, 32), mask = {1, 0, 1, 1, 0};
  auto r = check_gradients(
      "masked_mse", {{"pred", p.data(), dp.data(), p.size()}},
      [&] { return masked_mse_forward(p.data(), t.data(), mask.data(), rows, D); },
      [&] { masked_mse_backward(p.data(), t.data(), mask.data(), rows, D, 1.0, dp.data()); });
  EXPECT_GRADIENTS_OK(r);
  EXPECT_EQ(dp[1 * D], 0.0);  // masked rows get no gradient
}

TEST(GradCheck, Rope) {
  Workspace ws;
  const int rows = 4, heads = 2, D = 4, ld = heads * D;
  const std::vector<int32_t> pos = {0, 1, 2, 5};
  V x = random_values(rows * ld, 33), dx(x.size()), y(x.size());
  const V w = random_values(y.size(), 34);
  auto r = check_gradients(
      "rope", {{"x", x.data(), dx.data(), x.size()}},
      [&] {
        y = x;
        rope_apply(y.data(), rows, ld, heads, D, pos.data(), false, ws);
        return testing::dot(y, w);
      },
      [&] {
        V g = w;
        rope_apply(g.data(), rows, ld, heads, D, pos.data(), true, ws);
        for (size_t i = 0; i < g.size(); ++i) dx[i] += g[i];
      });
  EXPECT_GRADIENTS_OK(r);
}

// Bare SDPA with a key-padding mask, strided (temporal-style) groups and different q/kv lengths.
TEST(GradCheck, SdpaMaskedStrided) {
  Workspace ws;
  const int heads = 2, D = 3, C = heads * D;
  // q: 2 groups of 3 tokens interleaved (token stride 2); kv: 2 contiguous groups of 4 tokens.
  SdpaShape s;
  s.q = {1, 2, 0, 1, 2, 3};
  s.kv = TokenGroups::contiguous(2, 4);
  s.heads = heads;
  s.head_dim = D;
  s.ldq = s.ldk = s.ldv = s.ldo = C;
  const std::vector<uint8_t> mask = {1, 1, 0, 1, 1, 1, 1, 0};
  V q = random_values(6 * C, 35), k = random_values(8 * C, 36), v = random_values(8 * C, 37);
  V dq(q.size()), dk(k.size()), dv(v.size()), o(6 * C);
  Buf<double> probs;
  const V w = random_values(o.size(), 38);
  auto r = check_gradients(
      "sdpa_masked_strided",
      {{"q", q.data(), dq.data(), q.size()},
       {"k", k.data(), dk.data(), k.size()},
       {"v", v.data(), dv.data(), v.size()}},
      [&] {
        sdpa_forward(s, q.data(), k.data(), v.data(), mask.data(), o.data(), &probs, ws);
        return testing::dot(o, w);
      },
      [&] { sdpa_backward(s, q.data(), k.data(), v.data(), probs, w.data(), dq.data(), dk.data(), dv.data(), ws); });
  EXPECT_GRADIENTS_OK(r);
  // A masked key receives no gradient.
  for (int c = 0; c < C; ++c) EXPECT_EQ(dk[2 * C + c], 0.0);
}

void check_self_attention(bool qk_norm, bool rope, bool temporal) {
  ParamArena<double> a;
  SelfAttention<double> att;
  const int C = 8, heads = 2, B = 2, F = 3, S = 2, rows = B * F * S;
  att.init(a, "attn", C, heads, qk_norm);
  a.allocate();
  auto tensors = arena_tensors(a, 39);
  const TokenGroups g = temporal ? TokenGroups{B, S, F * S, 1, S, F} : TokenGroups{B * F, 1, S, 0, 1, S};
  std::vector<int32_t> pos(rows);
  for (int r = 0; r < rows; ++r) pos[r] = (r / S) % F;  // frame index
  V x = random_values(rows * C, 40), dx(x.size()), y(x.size());
  const V w = random_values(y.size(), 41);
  tensors.push_back({"x", x.data(), dx.data(), x.size()});
  std::string name = std::string("self_attention_") + (temporal ? "temporal" : "spatial") + (qk_norm ? "_qknorm" : "") +
                     (rope ? "_rope" : "");
  auto r = check_gradients(
      name, tensors,
      [&] {
        att.forward(x.data(), y.data(), rows, g, rope ? pos.data() : nullptr);
        return testing::dot(y, w);
      },
      [&] { att.backward(x.data(), w.data(), dx.data(), rows, g, rope ? pos.data() : nullptr); });
  EXPECT_GRADIENTS_OK(r);
}
TEST(GradCheck, SelfAttentionSpatial) {
  check_self_attention(true, false, false);
}
TEST(GradCheck, SelfAttentionTemporalRope) {
  check_self_attention(true, true, true);
}
TEST(GradCheck, SelfAttentionNoQkNorm) {
  check_self_attention(false, false, false);
}

TEST(GradCheck, CrossAttentionMasked) {
  ParamArena<double> a;
  CrossAttention<double> att;
  const int C = 8, Cc = 6, heads = 2, B = 2, nq = 3, nc = 4;
  att.init(a, "cross_attn", C, Cc, heads);
  a.allocate();
  auto tensors = arena_tensors(a, 42);
  const std::vector<uint8_t> mask = {1, 1, 1, 0, 1, 1, 0, 0};  // text padding
  V x = random_values(B * nq * C, 43), dx(x.size()), ctx = random_values(B * nc * Cc, 44), dctx(ctx.size()),
    y(x.size());
  const V w = random_values(y.size(), 45);
  tensors.push_back({"x", x.data(), dx.data(), x.size()});
  tensors.push_back({"context", ctx.data(), dctx.data(), ctx.size()});
  const auto qg = TokenGroups::contiguous(B, nq), cg = TokenGroups::contiguous(B, nc);
  auto r = check_gradients(
      "cross_attention_masked", tensors,
      [&] {
        att.forward(x.data(), B * nq, ctx.data(), B * nc, qg, cg, mask.data(), y.data());
        return testing::dot(y, w);
      },
      [&] { att.backward(x.data(), B * nq, ctx.data(), B * nc, qg, cg, w.data(), dx.data(), dctx.data()); });
  EXPECT_GRADIENTS_OK(r);
}

TEST(GradCheck, JointAttention) {
  ParamArena<double> a;
  JointAttention<double> att;
  const int C = 8, Cb = 6, heads = 2, B = 2, na = 4, nb = 3;
  att.init(a, "bridge", "video", "action", C, Cb, heads, true);
  a.allocate();
  auto tensors = arena_tensors(a, 46);
  V xa = random_values(B * na * C, 47), dxa(xa.size()), xb = random_values(B * nb * Cb, 48), dxb(xb.size()),
    ya(xa.size()), yb(xb.size());
  const V wa = random_values(ya.size(), 49), wb = random_values(yb.size(), 50);
  tensors.push_back({"x_video", xa.data(), dxa.data(), xa.size()});
  tensors.push_back({"x_action", xb.data(), dxb.data(), xb.size()});
  auto r = check_gradients(
      "joint_attention", tensors,
      [&] {
        att.forward(xa.data(), xb.data(), B, na, nb, ya.data(), yb.data());
        return testing::dot(ya, wa) + testing::dot(yb, wb);
      },
      [&] { att.backward(xa.data(), xb.data(), B, na, nb, wa.data(), wb.data(), dxa.data(), dxb.data()); });
  EXPECT_GRADIENTS_OK(r);
}

// ---- closed-form forward checks -------------------------------------------------------------

TEST(Forward, AttentionMatchesHandSoftmax) {
  // One head, D = 2, one query, three keys (the last masked out).
  SdpaShape s;
  s.q = TokenGroups::contiguous(1, 1);
  s.kv = TokenGroups::contiguous(1, 3);
  s.heads = 1;
  s.head_dim = 2;
  s.ldq = s.ldk = s.ldv = s.ldo = 2;
  const V q = {1.0, 2.0}, k = {1.0, 0.0, 0.0, 1.0, 5.0, 5.0}, v = {1.0, 10.0, 2.0, 20.0, 9.0, 9.0};
  const std::vector<uint8_t> mask = {1, 1, 0};
  V o(2);
  Buf<double> probs;
  Workspace ws;
  sdpa_forward(s, q.data(), k.data(), v.data(), mask.data(), o.data(), &probs, ws);
  // scores 1/√2, 2/√2: softmax weights p0 = 1/(1+e^{1/√2}), p1 = 1 − p0.
  const double p0 = 1.0 / (1.0 + std::exp(1.0 / std::sqrt(2.0))), p1 = 1.0 - p0;
  EXPECT_NEAR(o[0], p0 * 1.0 + p1 * 2.0, 1e-12);
  EXPECT_NEAR(o[1], p0 * 10.0 + p1 * 20.0, 1e-12);
  EXPECT_EQ(probs[2], 0.0);
}

// The float exp of model/vecmath.h, against the double one: within 1 ulp (with FMA) wherever e^x is
// a normal float (2²¹ points evenly over [−87.34, 88.72], plus [−1, 1] in steps of 2⁻²⁰), 0 far
// below, ∞ above, NaN kept.
TEST(Forward, FloatExpWithinOneUlp) {
  double worst = 0;
  float at = 0;
  alignas(64) float in[vm::kLanes], out[vm::kLanes];
  int64_t counted = 0;
  const int64_t wide = int64_t(1) << 21, narrow = int64_t(1) << 21;
  for (int64_t i = 0; i < wide + narrow; i += vm::kLanes) {
    for (int l = 0; l < vm::kLanes; ++l) {
      const int64_t k = i + l;
      in[l] = k < wide ? float(-87.34 + 176.06 * double(k) / double(wide)) : float(-1.0 + double(k - wide) / 1048576.0);
    }
    vm::store(out, vm::exp(vm::load(in)));
    for (int l = 0; l < vm::kLanes; ++l) {
      const double ref = std::exp(double(in[l]));
      if (ref < 1.17549435e-38 || ref > 3.40282347e38) continue;
      int e;
      std::frexp(ref, &e);
      const double ulps = std::abs(double(out[l]) - ref) / std::ldexp(1.0, e - 24);
      ++counted;
      if (ulps > worst) worst = ulps, at = in[l];
    }
  }
  EXPECT_GT(counted, 4000000);
#if defined(__FMA__)
  EXPECT_LE(worst, 1.0) << "at x = " << at;
#else
  EXPECT_LE(worst, 1.5) << "at x = " << at;  // without FMA each polynomial step rounds twice
#endif
  const float inf = std::numeric_limits<float>::infinity();
  const float special[] = {-inf, -200.f, 89.f, inf, std::nanf("")};
  float got[5];
  for (int i = 0; i < 5; ++i) {
    std::fill(in, in + vm::kLanes, special[i]);
    vm::store(out, vm::exp(vm::load(in)));
    got[i] = out[0];
  }
  EXPECT_EQ(got[0], 0.f);
  EXPECT_EQ(got[1], 0.f);
  EXPECT_EQ(got[2], inf);
  EXPECT_EQ(got[3], inf);
  EXPECT_TRUE(std::isnan(got[4]));
}

// The float softmax of a row against the double one, for rows shorter than a packet, whole
// packets and ragged tails, with and without masked keys, and a row whose keys are all masked.
TEST(Forward, FloatSoftmaxRowMatchesDouble) {
  for (const int n : {1, 5, 8, 16, 17, 64, 100, 528})
    for (const int masked : {0, 1}) {
      SCOPED_TRACE(::testing::Message() << "n " << n << " masked " << masked);
      const V x = random_values(n, 61 + n, 6.0);
      std::vector<uint8_t> mask(n, 1);
      if (masked)
        for (int j = 0; j < n; j += 3) mask[j] = 0;
      if (masked && n == 1) mask[0] = 1;
      std::vector<float> row(x.begin(), x.end());
      const float scale = 0.7f;
      ASSERT_TRUE(vm::softmax_row(row.data(), n, scale, masked ? mask.data() : nullptr));
      double mx = -1e300, sum = 0;
      for (int j = 0; j < n; ++j)
        if (mask[j]) mx = std::max(mx, double(float(x[j])) * scale);
      for (int j = 0; j < n; ++j) sum += mask[j] ? std::exp(double(float(x[j])) * scale - mx) : 0.0;
      for (int j = 0; j < n; ++j) {
        const double want = mask[j] ? std::exp(double(float(x[j])) * scale - mx) / sum : 0.0;
        if (!mask[j])
          EXPECT_EQ(row[j], 0.f);
        else
          EXPECT_NEAR(row[j], want, 1e-6 * want + 1e-9) << "j " << j;
      }
    }
  std::vector<float> row(20, 1.f);
  const std::vector<uint8_t> none(20, 0);
  EXPECT_FALSE(vm::softmax_row(row.data(), 20, 1.f, none.data()));
  for (const float r : row) EXPECT_EQ(r, 0.f);
}

// Float attention against double: the direct path of small groups (packets when the head width
// is a multiple of the packet's, loops otherwise) and the blocked path, with a key mask, keeping
// the probabilities or not (a forward-only pass), agree to float rounding; so do their backward
// passes (small groups' sums in packets or in loops, and the blocked path).
TEST(Forward, FloatSdpaMatchesDouble) {
  struct Case {
    int64_t groups, nq, nk;
    int D;
  };
  for (const Case c :
       {Case{3, 5, 5, 16}, Case{3, 8, 8, 32}, Case{2, 7, 6, 12}, Case{2, 70, 70, 32}, Case{2, 9, 40, 16}})
    for (const int keep : {1, 0}) {
      SCOPED_TRACE(::testing::Message() << "nq " << c.nq << " nk " << c.nk << " D " << c.D << " keep " << keep);
      const int heads = 2, C = heads * c.D;
      SdpaShape s;
      s.q = TokenGroups::contiguous(c.groups, c.nq);
      s.kv = TokenGroups::contiguous(c.groups, c.nk);
      s.heads = heads;
      s.head_dim = c.D;
      s.ldq = s.ldk = s.ldv = s.ldo = C;
      const V q = random_values(c.groups * c.nq * C, 71, 2.0), k = random_values(c.groups * c.nk * C, 72, 2.0),
              v = random_values(c.groups * c.nk * C, 73);
      std::vector<uint8_t> mask(c.groups * c.nk, 1);
      for (size_t j = 1; j < mask.size(); j += 4) mask[j] = 0;
      V od(c.groups * c.nq * C);
      Buf<double> pd;
      Workspace ws;
      sdpa_forward(s, q.data(), k.data(), v.data(), mask.data(), od.data(), &pd, ws);
      const std::vector<float> qf(q.begin(), q.end()), kf(k.begin(), k.end()), vf(v.begin(), v.end());
      std::vector<float> of(od.size(), std::nanf(""));
      Buf<float> pf;
      sdpa_forward<float>(s, qf.data(), kf.data(), vf.data(), mask.data(), of.data(), keep ? &pf : nullptr, ws);
      double worst = 0;
      for (size_t i = 0; i < od.size(); ++i) worst = std::max(worst, std::abs(od[i] - double(of[i])));
      EXPECT_LT(worst, 2e-5);
      if (keep) {
        ASSERT_EQ(pf.size(), pd.size());
        double wp = 0;
        for (size_t i = 0; i < pd.size(); ++i) wp = std::max(wp, std::abs(pd[i] - double(pf[i])));
        EXPECT_LT(wp, 2e-6);
        // Backward, adding into gradients that already hold values (as a layer's do).
        const V dout = random_values(od.size(), 74), dq0 = random_values(q.size(), 75),
                dk0 = random_values(k.size(), 76), dv0 = random_values(v.size(), 77);
        V dqd = dq0, dkd = dk0, dvd = dv0;
        sdpa_backward(s, q.data(), k.data(), v.data(), pd, dout.data(), dqd.data(), dkd.data(), dvd.data(), ws);
        const std::vector<float> doutf(dout.begin(), dout.end());
        std::vector<float> dqf(dq0.begin(), dq0.end()), dkf(dk0.begin(), dk0.end()), dvf(dv0.begin(), dv0.end());
        sdpa_backward<float>(s, qf.data(), kf.data(), vf.data(), pf, doutf.data(), dqf.data(), dkf.data(), dvf.data(),
                             ws);
        for (const auto& [d, f] : {std::pair{&dqd, &dqf}, std::pair{&dkd, &dkf}, std::pair{&dvd, &dvf}}) {
          double wg = 0;
          for (size_t i = 0; i < d->size(); ++i) wg = std::max(wg, std::abs((*d)[i] - double((*f)[i])));
          EXPECT_LT(wg, 1e-4);
        }
      }
    }
}

TEST(Forward, LayerNormStatistics) {
  ParamArena<double> a;
  LayerNorm<double> ln;
  ln.init(a, "n", 4, false, 0.0);
  a.allocate();
  const V x = {1, 2, 3, 4, -2, 0, 2, 4};
  V y(8), mean(2), rstd(2);
  ln.forward(x.data(), y.data(), mean.data(), rstd.data(), 2);
  EXPECT_DOUBLE_EQ(mean[0], 2.5);
  EXPECT_NEAR(rstd[0], 1.0 / std::sqrt(1.25), 1e-12);
  for (int r = 0; r < 2; ++r) {
    double m = 0, v = 0;
    for (int c = 0; c < 4; ++c) m += y[r * 4 + c] / 4;
    for (int c = 0; c < 4; ++c) v += (y[r * 4 + c] - m) * (y[r * 4 + c] - m) / 4;
    EXPECT_NEAR(m, 0.0, 1e-12);
    EXPECT_NEAR(v, 1.0, 1e-12);
  }
}

// The float norms run on packets (model/vecmath.h) and the double ones (checked above by finite
// differences) on scalars: the two agree to float rounding, for rows that are whole packets
// (128, the bench model's width; 32, a head) and rows with a tail (37, 5), with and without the
// affine part, forward and backward (dx accumulated onto what it held).
TEST(Forward, FloatNormsOnPacketsMatchTheDoubleNorms) {
  for (const int dim : {128, 32, 37, 5})
    for (const int affine : {1, 0}) {
      SCOPED_TRACE(::testing::Message() << "dim " << dim << " affine " << affine);
      const int rows = 9;
      ParamArena<double> ad;
      ParamArena<float> af;
      LayerNorm<double> lnd;
      LayerNorm<float> lnf;
      RMSNorm<double> rmd;
      RMSNorm<float> rmf;
      lnd.init(ad, "ln", dim, affine != 0);
      lnf.init(af, "ln", dim, affine != 0);
      rmd.init(ad, "rms", dim);
      rmf.init(af, "rms", dim);
      ad.allocate();
      af.allocate();
      fill_random(ad.params().data(), ad.size(), 5, 0.5);
      for (auto& p : ad.params()) p += 1.0;
      for (size_t i = 0; i < ad.size(); ++i) af.params()[i] = float(ad.params()[i]);
      const V x = random_values(size_t(rows) * dim, 6, 2.0), dy = random_values(size_t(rows) * dim, 7);
      const V dx0 = random_values(size_t(rows) * dim, 8);
      const std::vector<float> xf(x.begin(), x.end()), dyf(dy.begin(), dy.end()), dx0f(dx0.begin(), dx0.end());
      auto near = [&](const V& d, const std::vector<float>& f, const char* what) {
        double worst = 0;
        for (size_t i = 0; i < d.size(); ++i) worst = std::max(worst, std::abs(d[i] - double(f[i])));
        EXPECT_LT(worst, 2e-5) << what;
      };
      V yd(x.size()), md(rows), sd(rows), dxd = dx0;
      std::vector<float> yf(x.size()), mf(rows), sf(rows), dxf = dx0f;
      lnd.forward(x.data(), yd.data(), md.data(), sd.data(), rows);
      lnf.forward(xf.data(), yf.data(), mf.data(), sf.data(), rows);
      near(yd, yf, "layernorm y");
      near(md, mf, "layernorm mean");
      lnd.backward(x.data(), md.data(), sd.data(), dy.data(), dxd.data(), rows);
      lnf.backward(xf.data(), mf.data(), sf.data(), dyf.data(), dxf.data(), rows);
      near(dxd, dxf, "layernorm dx");
      dxd = dx0, dxf = dx0f;
      rmd.forward(x.data(), yd.data(), sd.data(), rows);
      rmf.forward(xf.data(), yf.data(), sf.data(), rows);
      near(yd, yf, "rmsnorm y");
      rmd.backward(x.data(), sd.data(), dy.data(), dxd.data(), rows);
      rmf.backward(xf.data(), sf.data(), dyf.data(), dxf.data(), rows);
      near(dxd, dxf, "rmsnorm dx");
      near(V(ad.grads().begin(), ad.grads().end()), std::vector<float>(af.grads().begin(), af.grads().end()),
           "weight gradients");
    }
}

TEST(Forward, Conv1dMatchesDirectSum) {
  ParamArena<double> a;
  Conv1d<double> conv;
  conv.init(a, "c", 2, 3, 3, 2, 1);
  a.allocate();
  fill_random(a.params().data(), a.size(), 51);
  const int B = 2, tin = 7, tout = conv.out_len(tin);
  const V x = random_values(B * 2 * tin, 52);
  V y(B * 3 * tout);
  Buf<double> cols;
  conv.forward(x.data(), y.data(), B, tin, cols);
  const double* w = a.param(conv.weight);
  const double* bias = a.param(conv.bias);
  for (int b = 0; b < B; ++b)
    for (int o = 0; o < 3; ++o)
      for (int t = 0; t < tout; ++t) {
        double s = bias[o];
        for (int i = 0; i < 2; ++i)
          for (int k = 0; k < 3; ++k) {
            const int src = t * 2 - 1 + k;
            if (src >= 0 && src < tin) s += w[(o * 2 + i) * 3 + k] * x[(b * 2 + i) * tin + src];
          }
        EXPECT_NEAR(y[(b * 3 + o) * tout + t], s, 1e-12);
      }
}

TEST(Forward, ConvTransposeMatchesDirectSum) {
  ParamArena<double> a;
  ConvTranspose1d<double> up;
  up.init(a, "u", 2, 3, 4, 2, 1);
  a.allocate();
  fill_random(a.params().data(), a.size(), 53);
  const int B = 1, tin = 3, tout = up.out_len(tin);
  const V x = random_values(B * 2 * tin, 54);
  V y(B * 3 * tout);
  Buf<double> cols;
  up.forward(x.data(), y.data(), B, tin, cols);
  const double* w = a.param(up.weight);
  const double* bias = a.param(up.bias);
  for (int o = 0; o < 3; ++o)
    for (int t = 0; t < tout; ++t) {
      double s = bias[o];
      for (int i = 0; i < 2; ++i)
        for (int j = 0; j < tin; ++j)
          for (int k = 0; k < 4; ++k)
            if (j * 2 - 1 + k == t) s += x[i * tin + j] * w[(i * 3 + o) * 4 + k];
      EXPECT_NEAR(y[o * tout + t], s, 1e-12);
    }
}

TEST(Forward, PatchifyRoundTripAndLayout) {
  const PatchGrid g{1, 1, 3, 4, 4, 2};
  V video(48);
  std::iota(video.begin(), video.end(), 0.0);
  V tok(48), back(48);
  patchify(g, video.data(), tok.data());
  unpatchify(g, tok.data(), back.data());
  EXPECT_EQ(back, video);
  // Token 1 is the patch at (row 0, col 1): its first element is channel 0, pixel (0, 2).
  EXPECT_EQ(tok[1 * 12 + 0], 2.0);
  // Channel 1 of token 0 starts at pixel (0, 0) of the second plane.
  EXPECT_EQ(tok[0 * 12 + 4], 16.0);
}

TEST(Forward, RopePreservesNormAndRotatesByPosition) {
  V x = {1, 0, 0, 1};
  const std::vector<int32_t> pos = {1};
  Workspace ws;
  rope_apply(x.data(), 1, 4, 1, 4, pos.data(), false, ws);
  // Pair 0 rotates by 1 radian, pair 1 by 1/100 (θ^(−2/4) with θ = 10⁴).
  EXPECT_NEAR(x[0], std::cos(1.0), 1e-12);
  EXPECT_NEAR(x[1], std::sin(1.0), 1e-12);
  EXPECT_NEAR(x[2], -std::sin(0.01), 1e-12);
  EXPECT_NEAR(x[3], std::cos(0.01), 1e-12);
}

}  // namespace
}  // namespace covar

namespace covar {
namespace {

// The harness itself must fail on a wrong gradient, or every check above proves nothing.
TEST(GradCheckHarness, CatchesAWrongGradient) {
  V x = random_values(10, 60), dx(10), y(10);
  const V w = random_values(10, 61);
  auto r = check_gradients(
      "deliberately_wrong_silu", {{"x", x.data(), dx.data(), x.size()}},
      [&] {
        silu_forward(x.data(), y.data(), 10);
        return testing::dot(y, w);
      },
      [&] {
        silu_backward(x.data(), w.data(), dx.data(), 10);
        dx[3] *= 1.001;  // a 0.1% error in one coordinate
      });
  EXPECT_FALSE(r.ok);
  EXPECT_GT(r.worst, 1e-4);
}

}  // namespace
}  // namespace covar
