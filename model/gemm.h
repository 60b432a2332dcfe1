// Matrix products for every GEMM-shaped piece of work. The output is cut into tiles whose
// sizes depend only on (M, N, K); parallel_for spreads the tiles over threads and each tile is
// one single-threaded product (libxsmm's JIT kernels for float where the build has them, else
// Eigen), so the result is bitwise the same for any thread count.
#pragma once

#include <array>
#include <cstdint>
#include <string>

#include "model/workspace.h"

namespace covar {

// The precision of float products (train.precision). bf16: both operands rounded to bfloat16
// (nearest even), products accumulated in float, the result float (mixed precision: weights,
// gradients, optimizer and loss stay float). Needs a CPU with AVX512-BF16 and a build with
// libxsmm; the same tiles as fp32, so results are bitwise the same for any thread count.
enum class GemmPrecision { kFp32 = 0, kBf16 = 1 };
inline constexpr std::array<const char*, 2> kGemmPrecisionNames = {"fp32", "bf16"};
// Process-wide, set before the first product of a run (trainer, worker, bench). Throws
// covar::Error with one line when bf16 cannot run here (bf16_unavailable()).
void set_gemm_precision(GemmPrecision p);
// True when a float product with a transposed B copies B into its transpose before it multiplies
// (libxsmm's kernels, fp32 products): passing that transpose untransposed gives the same bits,
// so a caller that multiplies by the same Bᵀ many times may keep it (TransposedWeights).
bool gemm_transposes_b();
GemmPrecision gemm_precision();
// Empty when bf16 products can run in this process, else why not (one line).
std::string bf16_unavailable();

// C (M×N, ldc) = op(A) (M×K) · op(B) (K×N), or += when accumulate. Row-major storage:
// A is M×K (lda) or, transposed, K×M (lda); B is K×N (ldb) or, transposed, N×K (ldb). The
// product's scratch (a transposed B, bf16 operands, split-K partials) is borrowed from ws.
template <class T>
void gemm(bool trans_a, bool trans_b, int64_t M, int64_t N, int64_t K, const T* A, int64_t lda, const T* B, int64_t ldb,
          T* C, int64_t ldc, bool accumulate, Workspace& ws);

// Contiguous shorthand: lda/ldb/ldc are the natural row lengths.
template <class T>
void gemm(bool trans_a, bool trans_b, int64_t M, int64_t N, int64_t K, const T* A, const T* B, T* C, bool accumulate,
          Workspace& ws) {
  gemm(trans_a, trans_b, M, N, K, A, trans_a ? M : K, B, trans_b ? K : N, C, N, accumulate, ws);
}

// The same product on the calling thread only (for callers that already run in parallel).
template <class T>
void gemm_serial(bool trans_a, bool trans_b, int64_t M, int64_t N, int64_t K, const T* A, int64_t lda, const T* B,
                 int64_t ldb, T* C, int64_t ldc, bool accumulate, Workspace& ws);

// gemm_serial without adding to the FLOP count (for callers that count their products
// themselves, as attention does).
template <class T>
void product_serial(bool trans_a, bool trans_b, int64_t M, int64_t N, int64_t K, const T* A, int64_t lda, const T* B,
                    int64_t ldb, T* C, int64_t ldc, bool accumulate, Workspace& ws);

// B (K×N, ldb, not transposed) made ready once for several serial products by it (attention's Kᵀ
// and V, the same for every query block of a head): bf16 products round it into their VNNI
// panels here instead of in each product; float products read B as it is. The storage is taken
// from f, which must outlive the PreparedB.
template <class T>
struct PreparedB {
  PreparedB(int64_t K, int64_t N, const T* B, int64_t ldb, Workspace::Frame& f);
  int64_t K, N;
  const T* b;
  int64_t ldb;
  const uint16_t* panels = nullptr;  // bf16: one [Kp/2][nt][2] panel per 256 columns, else null
};

// product_serial(false, false, M, B.N, B.K, A, lda, B.b, B.ldb, C, ldc, accumulate, ws), the same
// bits, without preparing B again.
template <class T>
void product_serial(int64_t M, const T* A, int64_t lda, const PreparedB<T>& B, T* C, int64_t ldc, bool accumulate,
                    Workspace& ws);

// dst (cols × rows, ldd) = srcᵀ, or += when acc; src is rows × cols (lds). On the calling thread;
// float goes through 16×16 blocks transposed in registers where the build has AVX-512.
template <class T>
void transpose_into(const T* src, int64_t rows, int64_t cols, int64_t lds, T* dst, int64_t ldd, bool acc);

// Multiply-add FLOPs (2·M·N·K per product) of every gemm and attention product since the last
// reset, for checking `covar plan`'s analytic counts. Counting costs one relaxed atomic add.
void reset_flop_count();
uint64_t flop_count();
void add_flops(uint64_t n);

}  // namespace covar
