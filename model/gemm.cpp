#include "model/gemm.h"

#include <algorithm>
#include <atomic>

#include "core/parallel.h"
#include "model/tensor.h"

namespace covar {
namespace {

std::atomic<uint64_t> g_flops{0};

constexpr int64_t kTileRows = 256;
constexpr int64_t kTileCols = 256;
// Products with a small output and a long inner dimension (weight gradients: K = rows of the
// batch) are also split along K into fixed chunks, whose partial products are summed in chunk
// order, so that threads have work and the result still depends on the shape only.
constexpr int64_t kSplitMaxTiles = 3;
constexpr int64_t kSplitK = 1024;

template <class T>
void product(bool ta, bool tb, int64_t m0, int64_t m, int64_t n0, int64_t n, int64_t K, const T* A,
             int64_t lda, const T* B, int64_t ldb, T* C, int64_t ldc, bool acc) {
  auto c = mat(C + m0 * ldc + n0, m, n, ldc);
  // op(A) rows m0.. and op(B) columns n0.., taken as views of the stored matrices.
  auto run = [&](const auto& a, const auto& b) {
    if (acc) c.noalias() += a * b;
    else c.noalias() = a * b;
  };
  if (!ta && !tb) run(cmat(A + m0 * lda, m, K, lda), cmat(B + n0, K, n, ldb));
  else if (!ta && tb) run(cmat(A + m0 * lda, m, K, lda), cmat(B + n0 * ldb, n, K, ldb).transpose());
  else if (ta && !tb) run(cmat(A + m0, K, m, lda).transpose(), cmat(B + n0, K, n, ldb));
  else run(cmat(A + m0, K, m, lda).transpose(), cmat(B + n0 * ldb, n, K, ldb).transpose());
}

}  // namespace

void reset_flop_count() { g_flops.store(0, std::memory_order_relaxed); }
uint64_t flop_count() { return g_flops.load(std::memory_order_relaxed); }
void add_flops(uint64_t n) { g_flops.fetch_add(n, std::memory_order_relaxed); }

template <class T>
void gemm_serial(bool ta, bool tb, int64_t M, int64_t N, int64_t K, const T* A, int64_t lda,
                 const T* B, int64_t ldb, T* C, int64_t ldc, bool acc) {
  if (M == 0 || N == 0) return;
  if (K == 0) {
    if (!acc) mat(C, M, N, ldc).setZero();
    return;
  }
  add_flops(uint64_t(2 * M * N * K));
  product(ta, tb, 0, M, 0, N, K, A, lda, B, ldb, C, ldc, acc);
}

template <class T>
void gemm(bool ta, bool tb, int64_t M, int64_t N, int64_t K, const T* A, int64_t lda, const T* B,
          int64_t ldb, T* C, int64_t ldc, bool acc) {
  if (M == 0 || N == 0) return;
  if (K == 0) {
    if (!acc) mat(C, M, N, ldc).setZero();
    return;
  }
  add_flops(uint64_t(2 * M * N * K));
  const int64_t tm = (M + kTileRows - 1) / kTileRows, tn = (N + kTileCols - 1) / kTileCols;
  const int64_t tiles = tm * tn, kchunks = (K + kSplitK - 1) / kSplitK;
  auto tile_of = [&](int64_t tile, auto&& run) {
    const int64_t i = tile / tn, j = tile % tn;
    const int64_t m0 = i * kTileRows, n0 = j * kTileCols;
    run(m0, std::min(kTileRows, M - m0), n0, std::min(kTileCols, N - n0));
  };
  if (tiles <= kSplitMaxTiles && kchunks >= 2) {
    thread_local Buf<T> scratch;  // (kchunks, M, N); tasks on other threads see it through `partial`
    scratch.resize(size_t(kchunks * M * N));
    T* const partial = scratch.data();
    parallel_for(static_cast<int>(tiles * kchunks), [&](int task) {
      const int64_t kc = task % kchunks, k0 = kc * kSplitK, kn = std::min(kSplitK, K - k0);
      // op(A) columns k0.. and op(B) rows k0..
      const T* a = ta ? A + k0 * lda : A + k0;
      const T* b = tb ? B + k0 : B + k0 * ldb;
      tile_of(task / kchunks, [&](int64_t m0, int64_t m, int64_t n0, int64_t n) {
        product(ta, tb, m0, m, n0, n, kn, a, lda, b, ldb, partial + kc * M * N, N, false);
      });
    });
    parallel_for_chunks(M, 32, [&](int64_t r0, int64_t r1) {
      for (int64_t r = r0; r < r1; ++r) {
        T* c = C + r * ldc;
        const T* p0 = partial + r * N;
        for (int64_t x = 0; x < N; ++x) {
          T sum = p0[x];
          for (int64_t kc = 1; kc < kchunks; ++kc) sum += p0[kc * M * N + x];
          c[x] = acc ? c[x] + sum : sum;
        }
      }
    });
    return;
  }
  if (tiles == 1) {
    product(ta, tb, 0, M, 0, N, K, A, lda, B, ldb, C, ldc, acc);
    return;
  }
  parallel_for(static_cast<int>(tiles), [&](int tile) {
    tile_of(tile, [&](int64_t m0, int64_t m, int64_t n0, int64_t n) {
      product(ta, tb, m0, m, n0, n, K, A, lda, B, ldb, C, ldc, acc);
    });
  });
}

template void gemm<float>(bool, bool, int64_t, int64_t, int64_t, const float*, int64_t, const float*,
                          int64_t, float*, int64_t, bool);
template void gemm<double>(bool, bool, int64_t, int64_t, int64_t, const double*, int64_t,
                           const double*, int64_t, double*, int64_t, bool);
template void gemm_serial<float>(bool, bool, int64_t, int64_t, int64_t, const float*, int64_t,
                                 const float*, int64_t, float*, int64_t, bool);
template void gemm_serial<double>(bool, bool, int64_t, int64_t, int64_t, const double*, int64_t,
                                  const double*, int64_t, double*, int64_t, bool);

}  // namespace covar
