// Same inputs, same results, bit for bit: run to run with the same thread count, and across
// thread counts (work is split by shape, never by threads).
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <string>

#include "core/parallel.h"
#include "core/rng.h"
#include "model/attention.h"
#include "model/gemm.h"
#include "model/layers.h"

namespace covar {
namespace {

std::vector<float> randf(size_t n, uint64_t seed) {
  const CounterRng rng(seed, RngStream::kTest, 0, 0, 0);
  std::vector<float> v(n);
  for (size_t i = 0; i < n; ++i) v[i] = float(2 * rng.uniform(i) - 1);
  return v;
}

bool bitwise_equal(const std::vector<float>& a, const std::vector<float>& b) {
  return a.size() == b.size() && std::memcmp(a.data(), b.data(), a.size() * sizeof(float)) == 0;
}

// Forward and backward through a joint attention and a linear layer at a size that is cut
// into several tiles; returns outputs, input gradients and parameter gradients concatenated.
std::vector<float> run_block(int threads) {
  set_num_threads(threads);
  ParamArena<float> a;
  JointAttention<float> att;
  Linear<float> fc;
  const int C = 64, heads = 4, B = 3, na = 130, nb = 16;
  att.init(a, "bridge", "video", "action", C, C, heads, true);
  fc.init(a, "fc", C, 3 * C);
  a.allocate();
  const auto p = randf(a.size(), 1);
  std::copy(p.begin(), p.end(), a.params().begin());
  const auto xa = randf(size_t(B) * na * C, 2), xb = randf(size_t(B) * nb * C, 3);
  std::vector<float> ya(xa.size()), yb(xb.size()), z(size_t(B) * na * 3 * C);
  att.forward(xa.data(), xb.data(), B, na, nb, ya.data(), yb.data());
  fc.forward(ya.data(), z.data(), int64_t(B) * na);
  const auto dz = randf(z.size(), 4), dyb = randf(yb.size(), 5);
  std::vector<float> dya(ya.size()), dxa(xa.size()), dxb(xb.size());
  fc.backward(ya.data(), dz.data(), dya.data(), int64_t(B) * na);
  att.backward(xa.data(), xb.data(), B, na, nb, dya.data(), dyb.data(), dxa.data(), dxb.data());
  std::vector<float> out;
  for (const auto* v : {&z, &yb, &dxa, &dxb}) out.insert(out.end(), v->begin(), v->end());
  out.insert(out.end(), a.grads().begin(), a.grads().end());
  set_num_threads(1);
  return out;
}

TEST(Determinism, RunToRunSameThreads) {
  const auto first = run_block(2), second = run_block(2);
  EXPECT_TRUE(bitwise_equal(first, second));
}

TEST(Determinism, OneThreadEqualsTwoThreads) {
  const auto one = run_block(1), two = run_block(2);
  EXPECT_TRUE(bitwise_equal(one, two));
}

TEST(Determinism, TiledGemmIndependentOfThreads) {
  Workspace ws;
  const int M = 700, N = 530, K = 300;
  const auto A = randf(size_t(M) * K, 6), B = randf(size_t(K) * N, 7);
  std::vector<float> c1(size_t(M) * N), c2(c1.size()), c3(c1.size());
  set_num_threads(1);
  gemm(false, false, M, N, K, A.data(), B.data(), c1.data(), false, ws);
  set_num_threads(2);
  gemm(false, false, M, N, K, A.data(), B.data(), c2.data(), false, ws);
  set_num_threads(3);
  gemm(false, false, M, N, K, A.data(), B.data(), c3.data(), false, ws);
  set_num_threads(1);
  EXPECT_TRUE(bitwise_equal(c1, c2));
  EXPECT_TRUE(bitwise_equal(c1, c3));
  // And the tiles really compute the product (spot check against a direct sum in double).
  for (int i : {0, 311, 699})
    for (int j : {0, 257, 529}) {
      double s = 0;
      for (int k = 0; k < K; ++k) s += double(A[size_t(i) * K + k]) * B[size_t(k) * N + j];
      EXPECT_NEAR(c1[size_t(i) * N + j], s, 1e-3);
    }
}

// A weight-gradient shape: small output, long inner dimension, so the product is split along K
// into chunks summed in chunk order. Every transpose combination, with and without accumulate.
TEST(Determinism, SplitKGemmIndependentOfThreadsAndCorrect) {
  Workspace ws;
  const int M = 96, N = 130, K = 3000;  // 1 tile, 3 K-chunks
  const auto A = randf(size_t(M) * K, 8), B = randf(size_t(K) * N, 9), C0 = randf(size_t(M) * N, 10);
  for (int ta = 0; ta < 2; ++ta)
    for (int tb = 0; tb < 2; ++tb)
      for (int acc = 0; acc < 2; ++acc) {
        SCOPED_TRACE(testing::Message() << "ta=" << ta << " tb=" << tb << " acc=" << acc);
        // op(A)(i,k) and op(B)(k,j) from the same values, stored transposed when asked.
        std::vector<float> As(A.size()), Bs(B.size());
        for (int i = 0; i < M; ++i)
          for (int k = 0; k < K; ++k) As[ta ? size_t(k) * M + i : size_t(i) * K + k] = A[size_t(i) * K + k];
        for (int k = 0; k < K; ++k)
          for (int j = 0; j < N; ++j) Bs[tb ? size_t(j) * K + k : size_t(k) * N + j] = B[size_t(k) * N + j];
        std::vector<std::vector<float>> c(3, C0);
        for (int t = 1; t <= 3; ++t) {
          set_num_threads(t);
          gemm(ta, tb, M, N, K, As.data(), Bs.data(), c[t - 1].data(), acc, ws);
        }
        set_num_threads(1);
        EXPECT_TRUE(bitwise_equal(c[0], c[1]));
        EXPECT_TRUE(bitwise_equal(c[0], c[2]));
        for (int i : {0, 50, 95})
          for (int j : {0, 77, 129}) {
            double s = acc ? C0[size_t(i) * N + j] : 0.0;
            for (int k = 0; k < K; ++k) s += double(A[size_t(i) * K + k]) * B[size_t(k) * N + j];
            EXPECT_NEAR(c[0][size_t(i) * N + j], s, 2e-3);
          }
      }
}

// bf16 products (train.precision = "bf16"): every operand rounded to bfloat16 (nearest even),
// accumulated in float. Checked against a double product of the rounded operands, at shapes with
// several tiles, an odd K, a split K, transposes and accumulation; bitwise the same for 1, 2 and
// 3 threads. Skipped with the reason where this CPU or build cannot run them.
float round_bf16(float x) {
  uint32_t u;
  std::memcpy(&u, &x, 4);
  u += 0x7fffu + ((u >> 16) & 1u);
  u &= 0xffff0000u;
  std::memcpy(&x, &u, 4);
  return x;
}

TEST(Determinism, Bf16GemmIndependentOfThreadsAndCorrect) {
  Workspace ws;
  if (const std::string why = bf16_unavailable(); !why.empty()) GTEST_SKIP() << why;
  struct Shape {
    int M, N, K;
  };
  for (const Shape sh : {Shape{300, 270, 67}, Shape{96, 130, 3001}, Shape{17, 5, 3}, Shape{1100, 300, 40}}) {
    const int M = sh.M, N = sh.N, K = sh.K;
    const auto A = randf(size_t(M) * K, 11), B = randf(size_t(K) * N, 12), C0 = randf(size_t(M) * N, 13);
    for (int ta = 0; ta < 2; ++ta)
      for (int tb = 0; tb < 2; ++tb)
        for (int acc = 0; acc < 2; ++acc) {
          SCOPED_TRACE(testing::Message()
                       << M << "x" << N << "x" << K << " ta=" << ta << " tb=" << tb << " acc=" << acc);
          std::vector<float> As(A.size()), Bs(B.size());
          for (int i = 0; i < M; ++i)
            for (int k = 0; k < K; ++k) As[ta ? size_t(k) * M + i : size_t(i) * K + k] = A[size_t(i) * K + k];
          for (int k = 0; k < K; ++k)
            for (int j = 0; j < N; ++j) Bs[tb ? size_t(j) * K + k : size_t(k) * N + j] = B[size_t(k) * N + j];
          std::vector<std::vector<float>> c(4, C0);
          set_gemm_precision(GemmPrecision::kBf16);
          for (int t = 1; t <= 3; ++t) {
            set_num_threads(t);
            gemm(ta, tb, M, N, K, As.data(), Bs.data(), c[t - 1].data(), acc, ws);
          }
          set_num_threads(1);
          gemm_serial(ta, tb, M, N, K, As.data(), ta ? M : K, Bs.data(), tb ? K : N, c[3].data(), N, acc, ws);
          set_gemm_precision(GemmPrecision::kFp32);
          EXPECT_TRUE(bitwise_equal(c[0], c[1]));
          EXPECT_TRUE(bitwise_equal(c[0], c[2]));
          double worst = 0;
          for (int i = 0; i < M; i += 7)
            for (int j = 0; j < N; j += 5) {
              double s = acc ? C0[size_t(i) * N + j] : 0.0;
              for (int k = 0; k < K; ++k)
                s += double(round_bf16(A[size_t(i) * K + k])) * round_bf16(B[size_t(k) * N + j]);
              // float accumulation of K products of magnitude <= 1
              worst = std::max(worst, std::abs(c[0][size_t(i) * N + j] - s));
              EXPECT_NEAR(c[3][size_t(i) * N + j], s, 1e-6 * K + 1e-6);
            }
          EXPECT_LT(worst, 1e-6 * K + 1e-6);
        }
  }
}

// A PreparedB (B rounded into its panels once, for attention's query blocks) gives the bits of
// the product by B itself, in both precisions: panels of 256 columns and a partial one, odd and
// even K, a strided B, written and accumulated.
TEST(Determinism, PreparedBGivesTheBitsOfTheProductByB) {
  std::vector<GemmPrecision> precisions{GemmPrecision::kFp32};
  if (bf16_unavailable().empty()) precisions.push_back(GemmPrecision::kBf16);
  Workspace ws;
  struct Shape {
    int M, N, K, ldb;
  };
  for (const GemmPrecision prec : precisions)
    for (const Shape sh : {Shape{64, 528, 32, 528}, Shape{37, 32, 531, 40}, Shape{5, 300, 7, 301}}) {
      const int M = sh.M, N = sh.N, K = sh.K;
      const auto A = randf(size_t(M) * K, 21), B = randf(size_t(K) * sh.ldb, 22), C0 = randf(size_t(M) * N, 23);
      for (int acc = 0; acc < 2; ++acc) {
        SCOPED_TRACE(testing::Message() << kGemmPrecisionNames[int(prec)] << " " << M << "x" << N << "x" << K
                                        << " acc=" << acc);
        set_gemm_precision(prec);
        std::vector<float> plain = C0, prepared = C0;
        product_serial(false, false, M, N, K, A.data(), K, B.data(), sh.ldb, plain.data(), N, acc, ws);
        {
          Workspace::Frame f(ws);
          const PreparedB<float> pb(K, N, B.data(), sh.ldb, f);
          EXPECT_EQ(pb.panels != nullptr, prec == GemmPrecision::kBf16);
          product_serial(M, A.data(), K, pb, prepared.data(), N, acc, ws);
          // a second product by the same panels: they are not consumed
          std::vector<float> again = C0;
          product_serial(M, A.data(), K, pb, again.data(), N, acc, ws);
          EXPECT_TRUE(bitwise_equal(prepared, again));
        }
        set_gemm_precision(GemmPrecision::kFp32);
        EXPECT_TRUE(bitwise_equal(plain, prepared));
        EXPECT_FALSE(bitwise_equal(plain, C0));
      }
    }
}

// Linear::backward with add_dx = false writes dx over whatever it held (here NaN) and gives the
// bits of adding into zeros, in both precisions; the weight and bias gradients are the same too.
TEST(Determinism, LinearBackwardWritingDxGivesTheBitsOfAddingIntoZeros) {
  std::vector<GemmPrecision> precisions = {GemmPrecision::kFp32};
  if (bf16_unavailable().empty()) precisions.push_back(GemmPrecision::kBf16);
  const int in = 300, out = 270, rows = 520;  // several tiles and ragged edges
  const auto x = randf(size_t(rows) * in, 31), dy = randf(size_t(rows) * out, 32);
  for (const GemmPrecision p : precisions) {
    SCOPED_TRACE(kGemmPrecisionNames[int(p)]);
    set_gemm_precision(p);
    auto run = [&](bool add_dx, float fill) {
      ParamArena<float> a;
      Linear<float> fc;
      fc.init(a, "fc", in, out);
      a.allocate();
      const auto w = randf(a.size(), 33);
      std::copy(w.begin(), w.end(), a.params().begin());
      std::vector<float> dx(size_t(rows) * in, fill);
      fc.backward(x.data(), dy.data(), dx.data(), rows, -1, -1, add_dx);
      dx.insert(dx.end(), a.grads().begin(), a.grads().end());
      return dx;
    };
    const auto added = run(true, 0.0f), written = run(false, std::nanf(""));
    EXPECT_TRUE(bitwise_equal(added, written));
    EXPECT_FALSE(std::isnan(written[0]));
  }
  set_gemm_precision(GemmPrecision::kFp32);
}

// Sampling keeps the transposes of the linear weights (TransposedWeights): a linear layer's
// forward gives the same bits with them as without, whole or sliced (qkv), and once they are
// dropped it reads the parameters again.
TEST(Determinism, KeptTransposedWeightsGiveTheSameBits) {
  ParamArena<float> a;
  Linear<float> fc;
  const int in = 300, out = 3 * 270, rows = 37;  // several tiles, split K, ragged edges
  fc.init(a, "fc", in, out);
  a.allocate();
  const auto p = randf(a.size(), 21), x = randf(size_t(rows) * in, 22);
  std::copy(p.begin(), p.end(), a.params().begin());
  auto forward = [&](int o0, int n) {
    std::vector<float> y(size_t(rows) * n);
    fc.forward_slice(o0, n, x.data(), y.data(), rows, in, n);
    return y;
  };
  for (int threads : {1, 2}) {
    set_num_threads(threads);
    const auto whole = forward(0, out), slice = forward(270, 270);
    {
      const TransposedWeights<float> kept(a);
      EXPECT_EQ(a.transposed(fc.weight) != nullptr, gemm_transposes_b());
      EXPECT_EQ(a.transposed(fc.bias), nullptr);  // only marked weights
      EXPECT_TRUE(bitwise_equal(forward(0, out), whole));
      EXPECT_TRUE(bitwise_equal(forward(270, 270), slice));
    }
    EXPECT_EQ(a.transposed(fc.weight), nullptr);
    a.param(fc.weight)[5] += 1.0f;            // after the guard: the new weight is read
    EXPECT_NE(forward(0, out)[0], whole[0]);  // y[0][0] reads W[0][5] (x[0][5] != 0)
    a.param(fc.weight)[5] -= 1.0f;
  }
  set_num_threads(1);
}

// Sampling's forwards run forward-only (ForwardOnly): attention keeps no probabilities, each
// query block's scores live in the workspace instead, and the outputs are the same bits, for the
// blocked path (joint attention over 146 tokens, a masked cross-attention) and the direct one
// (temporal self-attention over 5 frames), in fp32 and bf16. A backward after a forward-only
// forward stops with an internal error instead of reading stale probabilities.
TEST(Determinism, ForwardOnlyAttentionGivesTheSameBitsAndKeepsNoProbabilities) {
  for (const auto prec : {GemmPrecision::kFp32, GemmPrecision::kBf16}) {
    if (prec == GemmPrecision::kBf16 && !bf16_unavailable().empty()) continue;
    set_gemm_precision(prec);
    ParamArena<float> a;
    JointAttention<float> joint;
    SelfAttention<float> temporal;
    CrossAttention<float> cross;
    const int C = 64, heads = 4, B = 2, na = 130, nb = 16, F = 5, S = 26, L = 7;
    joint.init(a, "bridge", "video", "action", C, C, heads, true);
    temporal.init(a, "temporal", C, heads, true);
    cross.init(a, "cross", C, C, heads);
    a.allocate();
    const auto p = randf(a.size(), 31);
    std::copy(p.begin(), p.end(), a.params().begin());
    const auto xa = randf(size_t(B) * na * C, 32), xb = randf(size_t(B) * nb * C, 33),
               ctx = randf(size_t(B) * L * C, 34);
    const TokenGroups tg{B, S, F * S, 1, S, F};  // per sample, S groups of F frames
    const std::vector<uint8_t> mask = {1, 1, 1, 0, 1, 0, 0, 1, 1, 1, 1, 1, 1, 1};
    auto forward = [&] {
      std::vector<float> ya(xa.size()), yb(xb.size()), yt(xa.size()), yc(xa.size());
      joint.forward(xa.data(), xb.data(), B, na, nb, ya.data(), yb.data());
      temporal.forward(xa.data(), yt.data(), int64_t(B) * na, tg, nullptr);
      cross.forward(xa.data(), int64_t(B) * na, ctx.data(), int64_t(B) * L, TokenGroups::contiguous(B, na),
                    TokenGroups::contiguous(B, L), mask.data(), yc.data());
      std::vector<float> out;
      for (const auto* v : {&ya, &yb, &yt, &yc}) out.insert(out.end(), v->begin(), v->end());
      return out;
    };
    const auto kept = forward();
    EXPECT_FALSE(joint.probs.empty());
    std::vector<float> only;
    {
      const ForwardOnly<float> fo(a);
      only = forward();
      EXPECT_TRUE(joint.probs.empty() && temporal.probs.empty() && cross.probs.empty());
    }
    EXPECT_TRUE(bitwise_equal(kept, only));
    std::vector<float> dy(xa.size(), 1.f), dx(xa.size());
    EXPECT_DEATH(temporal.backward(xa.data(), dy.data(), dx.data(), int64_t(B) * na, tg, nullptr),
                 "without its forward's probabilities");
  }
  set_gemm_precision(GemmPrecision::kFp32);
}

}  // namespace
}  // namespace covar
