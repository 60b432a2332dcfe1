#include "model/gemm.h"

#include <algorithm>
#include <atomic>
#include <mutex>

#if COVAR_HAVE_LIBXSMM
#include <libxsmm.h>
#endif

#include "core/parallel.h"
#include "model/tensor.h"

namespace covar {
namespace {

std::atomic<uint64_t> g_flops{0};

#if COVAR_HAVE_LIBXSMM
// float tiles go through libxsmm's JIT kernels (docs/performance.md, "GEMM kernels"). Its target
// is pinned to the instruction set this build was compiled for, not the CPU it runs on, so that
// one build computes the same bits on every CPU that runs it (a worker on an AMX machine and one
// on an older AVX-512 machine agree).
void init_libxsmm() {
  static std::once_flag once;
  std::call_once(once, [] {
    libxsmm_init();
#if defined(__AVX512F__)
    libxsmm_set_target_arch("skx");
#else
    libxsmm_set_target_arch("hsw");
#endif
  });
}

// C (m×n, ldc) = op(A) · B for one tile, B not transposed (gemm() transposes a transposed B
// first): in libxsmm's column-major terms C^T (n×m) = B^T · op(A)^T, where B's row-major storage
// is B^T (n×K, ld ldb) and op(A)^T is A's storage (K×m, ld lda) or, for a transposed A, its
// transpose (libxsmm's TRANS_B). False when libxsmm has no kernel for the shape (Eigen does it).
bool xsmm_tile(bool ta, int64_t m, int64_t n, int64_t K, const float* A, int64_t lda, const float* B,
               int64_t ldb, float* C, int64_t ldc, bool acc) {
  const float alpha = 1.0f, beta = acc ? 1.0f : 0.0f;
  const libxsmm_blasint xlda = libxsmm_blasint(ldb), xldb = libxsmm_blasint(lda), xldc = libxsmm_blasint(ldc);
  const int flags = ta ? LIBXSMM_GEMM_FLAG_TRANS_B : LIBXSMM_GEMM_FLAG_NONE;
  // A long inner dimension is done in blocks of 256 (the tile's panels stay in L2), accumulated
  // in block order: the blocks depend on K only.
  const int64_t kb = K > 512 ? 256 : K;
  const libxsmm_smmfunction f = libxsmm_smmdispatch(libxsmm_blasint(n), libxsmm_blasint(m), libxsmm_blasint(kb),
                                                    &xlda, &xldb, &xldc, &alpha, &beta, &flags, nullptr);
  if (!f) return false;
  libxsmm_smmfunction f_acc = f, f_last = f;
  const int64_t last = K - (K - 1) / kb * kb;  // the last block's length
  if (kb < K) {
    const float one = 1.0f;
    f_acc = libxsmm_smmdispatch(libxsmm_blasint(n), libxsmm_blasint(m), libxsmm_blasint(kb), &xlda, &xldb, &xldc,
                                &alpha, &one, &flags, nullptr);
    f_last = libxsmm_smmdispatch(libxsmm_blasint(n), libxsmm_blasint(m), libxsmm_blasint(last), &xlda, &xldb, &xldc,
                                 &alpha, &one, &flags, nullptr);
    if (!f_acc || !f_last) return false;
  }
  for (int64_t k0 = 0; k0 < K; k0 += kb) {
    // B's rows k0.. and op(A)'s columns k0.. (A's rows k0.. when transposed)
    const float* b = B + k0 * ldb;
    const float* a = ta ? A + k0 * lda : A + k0;
    (k0 == 0 ? f : k0 + kb >= K ? f_last : f_acc)(b, a, C);
  }
  return true;
}
#endif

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
#if COVAR_HAVE_LIBXSMM
  if constexpr (std::is_same_v<T, float>) {
    if (!tb && xsmm_tile(ta, m, n, K, ta ? A + m0 : A + m0 * lda, lda, B + n0, ldb, C + m0 * ldc + n0, ldc, acc))
      return;
  }
#endif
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


// libxsmm has no kernel for a transposed B (its transposed A): B (N×K) is transposed into
// `into` (K×N) once per product, which costs N·K copies against 2·M·N·K FLOPs.
template <class T>
void untranspose_b(bool& tb, int64_t N, int64_t K, const T*& B, int64_t& ldb, Buf<T>& into) {
#if COVAR_HAVE_LIBXSMM
  if constexpr (std::is_same_v<T, float>) {
    if (!tb) return;
    init_libxsmm();
    if (into.size() < size_t(N * K)) into.resize(size_t(N * K));  // grows only: no refill per call
    mat(into.data(), K, N, N) = cmat(B, N, K, ldb).transpose();
    B = into.data();
    ldb = N;
    tb = false;
  }
#else
  (void)tb, (void)N, (void)K, (void)B, (void)ldb, (void)into;
#endif
}

}  // namespace

void reset_flop_count() { g_flops.store(0, std::memory_order_relaxed); }
uint64_t flop_count() { return g_flops.load(std::memory_order_relaxed); }
void add_flops(uint64_t n) { g_flops.fetch_add(n, std::memory_order_relaxed); }

template <class T>
void product_serial(bool ta, bool tb, int64_t M, int64_t N, int64_t K, const T* A, int64_t lda,
                    const T* B, int64_t ldb, T* C, int64_t ldc, bool acc) {
  if (M == 0 || N == 0) return;
  if (K == 0) {
    if (!acc) mat(C, M, N, ldc).setZero();
    return;
  }
  thread_local Buf<T> bt;  // this call's B transposed (untranspose_b); calls do not nest
  untranspose_b(tb, N, K, B, ldb, bt);
  product(ta, tb, 0, M, 0, N, K, A, lda, B, ldb, C, ldc, acc);
}

template <class T>
void gemm_serial(bool ta, bool tb, int64_t M, int64_t N, int64_t K, const T* A, int64_t lda,
                 const T* B, int64_t ldb, T* C, int64_t ldc, bool acc) {
  if (M > 0 && N > 0) add_flops(uint64_t(2 * M * N * K));
  product_serial(ta, tb, M, N, K, A, lda, B, ldb, C, ldc, acc);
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
  // Read by the tasks on other threads through B until parallel_for returns; calls do not nest.
  thread_local Buf<T> bt;
  untranspose_b(tb, N, K, B, ldb, bt);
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
template void product_serial<float>(bool, bool, int64_t, int64_t, int64_t, const float*, int64_t,
                                    const float*, int64_t, float*, int64_t, bool);
template void product_serial<double>(bool, bool, int64_t, int64_t, int64_t, const double*, int64_t,
                                     const double*, int64_t, double*, int64_t, bool);
template void gemm_serial<double>(bool, bool, int64_t, int64_t, int64_t, const double*, int64_t,
                                  const double*, int64_t, double*, int64_t, bool);

}  // namespace covar
