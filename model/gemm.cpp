#include "model/gemm.h"

#include <algorithm>
#include <atomic>
#include <cstdlib>
#include <cstring>
#include <iterator>
#include <mutex>

#if defined(__AVX512F__)
#include <immintrin.h>
#endif

#if COVAR_HAVE_LIBXSMM
#include <libxsmm.h>
#endif

#include "core/error.h"
#include "core/parallel.h"
#include "model/tensor.h"

namespace covar {
namespace {

std::atomic<uint64_t> g_flops{0};
std::atomic<int> g_precision{0};  // GemmPrecision

#if COVAR_HAVE_LIBXSMM
// float tiles go through libxsmm's JIT kernels (docs/performance.md, "GEMM kernels"). Its target
// is pinned to the instruction set this build was compiled for, not the CPU it runs on, so that
// one build computes the same bits on every CPU that runs it (a worker on an AMX machine and one
// on an older AVX-512 machine agree).
// bf16 products need the AVX512-BF16 kernels ("cpx"); float products keep the build's target.
const char* xsmm_target(GemmPrecision p) {
#if defined(__AVX512F__)
  return p == GemmPrecision::kBf16 ? "cpx" : "skx";
#else
  return p == GemmPrecision::kBf16 ? "cpx" : "hsw";
#endif
}

// libxsmm_init() puts OMP_PROC_BIND=TRUE and I_MPI_SHM_HEAP=1 into the process environment
// when they are unset (libxsmm 1.17, src/libxsmm_main.c). covar uses no OpenMP of its own, but
// every process it starts inherits the environment, and libgomp (loaded with OpenBLAS) then binds
// each child's main thread to the first CPU when it starts: all local workers of a run shared one
// core while the others idled (the distributed bench step was 2x slower than its shards). So
// what libxsmm added is taken out again; a value the user set is left alone.
void init_libxsmm() {
  static std::once_flag once;
  std::call_once(once, [] {
    constexpr const char* kAdded[] = {"OMP_PROC_BIND", "I_MPI_SHM_HEAP"};
    bool had[std::size(kAdded)];
    for (size_t i = 0; i < std::size(kAdded); ++i) had[i] = std::getenv(kAdded[i]) != nullptr;
    libxsmm_init();
    for (size_t i = 0; i < std::size(kAdded); ++i)
      if (!had[i]) ::unsetenv(kAdded[i]);
    libxsmm_set_target_arch(xsmm_target(GemmPrecision(g_precision.load())));
  });
}

// C (m×n, ldc) = op(A) · B for one tile, B not transposed (gemm() transposes a transposed B
// first): in libxsmm's column-major terms C^T (n×m) = B^T · op(A)^T, where B's row-major storage
// is B^T (n×K, ld ldb) and op(A)^T is A's storage (K×m, ld lda) or, for a transposed A, its
// transpose (libxsmm's TRANS_B). False when libxsmm has no kernel for the shape (Eigen does it).
bool xsmm_tile(bool ta, int64_t m, int64_t n, int64_t K, const float* A, int64_t lda, const float* B, int64_t ldb,
               float* C, int64_t ldc, bool acc) {
  const float alpha = 1.0f, beta = acc ? 1.0f : 0.0f;
  const libxsmm_blasint xlda = libxsmm_blasint(ldb), xldb = libxsmm_blasint(lda), xldc = libxsmm_blasint(ldc);
  const int flags = ta ? LIBXSMM_GEMM_FLAG_TRANS_B : LIBXSMM_GEMM_FLAG_NONE;
  // A long inner dimension is done in blocks of 256 (the tile's panels stay in L2), accumulated
  // in block order: the blocks depend on K only.
  const int64_t kb = K > 512 ? 256 : K;
  const libxsmm_smmfunction f = libxsmm_smmdispatch(libxsmm_blasint(n), libxsmm_blasint(m), libxsmm_blasint(kb), &xlda,
                                                    &xldb, &xldc, &alpha, &beta, &flags, nullptr);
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

// ---- bf16 products -------------------------------------------------------------------------
// op(A) is rounded into a row-major M×Kp bf16 copy and op(B) into VNNI panels (libxsmm's
// layout for AVX512-BF16: for each pair of rows k, k+1 of op(B), the two values of a column side
// by side), one panel per 256-column tile: [Kp/2][nt][2]. Kp is K rounded up to even (a zero
// row pads it). The kernels (libxsmm's bsmm, VNNI_A) accumulate in float.

#if defined(__AVX512BF16__)
// n floats to bfloat16 (the CPU's round-to-nearest-even conversion, VCVTNEPS2BF16; a tail through
// masked loads, so that every element of a product is rounded the same way).
void round_row(const float* src, int64_t n, uint16_t* dst) {
  int64_t j = 0;
  for (; j + 16 <= n; j += 16)
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(dst + j), (__m256i)_mm512_cvtneps_pbh(_mm512_loadu_ps(src + j)));
  if (j < n) {
    const __mmask16 m = __mmask16((1u << (n - j)) - 1);
    _mm256_mask_storeu_epi16(dst + j, m, (__m256i)_mm512_cvtneps_pbh(_mm512_maskz_loadu_ps(m, src + j)));
  }
}

// (row k | row k+1) of 16 columns, as _mm512_cvtne2ps_pbh gives them, to 16 pairs (row k, row k+1): the
// VNNI order, one 32-bit lane per column.
inline __m512i interleave_pairs(__m512i both) {
  const __m512i order = _mm512_set_epi16(31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21,
                                         5, 20, 4, 19, 3, 18, 2, 17, 1, 16, 0);
  return _mm512_permutexvar_epi16(order, both);
}

// Rows r0 and r1 (null: zeros) of n floats into n bfloat16 pairs (r0[j], r1[j]).
void pack_pair(const float* r0, const float* r1, int64_t n, uint16_t* dst) {
  for (int64_t j = 0; j < n; j += 16) {
    const int64_t c = std::min<int64_t>(16, n - j);
    const __mmask16 m = __mmask16(c == 16 ? 0xffffu : (1u << c) - 1);
    const __m512 lo = _mm512_maskz_loadu_ps(m, r0 + j),
                 hi = r1 ? _mm512_maskz_loadu_ps(m, r1 + j) : _mm512_setzero_ps();
    const __m512i pairs = interleave_pairs((__m512i)_mm512_cvtne2ps_pbh(hi, lo));
    _mm512_mask_storeu_epi16(dst + 2 * j, c == 16 ? ~__mmask32(0) : __mmask32((1u << (2 * c)) - 1), pairs);
  }
}
#endif

#if defined(__AVX512F__)
// r[0..15] (16 rows of 16 lanes) transposed in registers: r[i] becomes column i. Only moves bits.
inline void transpose16(__m512 r[16]) {
  __m512 t[16];
  for (int i = 0; i < 16; i += 2) {
    t[i] = _mm512_unpacklo_ps(r[i], r[i + 1]);
    t[i + 1] = _mm512_unpackhi_ps(r[i], r[i + 1]);
  }
  auto lo = [](__m512 a, __m512 b) {
    return _mm512_castpd_ps(_mm512_unpacklo_pd(_mm512_castps_pd(a), _mm512_castps_pd(b)));
  };
  auto hi = [](__m512 a, __m512 b) {
    return _mm512_castpd_ps(_mm512_unpackhi_pd(_mm512_castps_pd(a), _mm512_castps_pd(b)));
  };
  for (int i = 0; i < 16; i += 4) {
    r[i] = lo(t[i], t[i + 2]);
    r[i + 1] = hi(t[i], t[i + 2]);
    r[i + 2] = lo(t[i + 1], t[i + 3]);
    r[i + 3] = hi(t[i + 1], t[i + 3]);
  }
  for (int h = 0; h < 16; h += 8)
    for (int i = 0; i < 4; ++i) {
      t[h + i] = _mm512_shuffle_f32x4(r[h + i], r[h + i + 4], 0x88);
      t[h + i + 4] = _mm512_shuffle_f32x4(r[h + i], r[h + i + 4], 0xdd);
    }
  for (int i = 0; i < 8; ++i) {
    r[i] = _mm512_shuffle_f32x4(t[i], t[i + 8], 0x88);
    r[i + 8] = _mm512_shuffle_f32x4(t[i], t[i + 8], 0xdd);
  }
}

// out (c×ld_out, c ≤ 16 rows of a 16-column block) = blockᵀ of the r×c block at src (ld lds),
// r, c ≤ 16, missing lanes zero: row j of out gets column j of the block.
inline void load_transposed(const float* src, int64_t r, int64_t c, int64_t lds, __m512 v[16]) {
  const __mmask16 m = __mmask16(c >= 16 ? 0xffffu : (1u << c) - 1);
  for (int i = 0; i < 16; ++i) v[i] = i < r ? _mm512_maskz_loadu_ps(m, src + i * lds) : _mm512_setzero_ps();
  transpose16(v);
}
#endif

// op(A) rows [r0, r1) into a (row-major, ld Kp, the pad column zero). A transposed A (stored
// K×M) is read in 16×16 blocks transposed in registers.
void round_a(bool ta, int64_t r0, int64_t r1, int64_t K, int64_t Kp, const float* A, int64_t lda, uint16_t* a) {
#if defined(__AVX512BF16__)
  if (!ta) {
    for (int64_t i = r0; i < r1; ++i) {
      uint16_t* row = a + i * Kp;
      round_row(A + i * lda, K, row);
      if (Kp > K) row[K] = 0;
    }
    return;
  }
  // 32 stored rows (16 pairs along K) at a time, read along the rows in blocks of 16 columns: each
  // pair of rows rounded into one vector whose 32-bit lane j is (row k, row k+1) of column j, and
  // 16 such vectors transposed in registers, so that each output row gets 32 bfloat16 of K in one
  // store (going down the stored columns instead took a fifth of the bf16 step).
  for (int64_t k0 = 0; k0 < Kp; k0 += 32) {
    const int64_t nk = std::min<int64_t>(32, Kp - k0);
    const __mmask32 store_mask = nk >= 32 ? ~__mmask32(0) : __mmask32((1u << nk) - 1);
    for (int64_t i0 = r0; i0 < r1; i0 += 16) {
      const int64_t ni = std::min<int64_t>(16, r1 - i0);
      const __mmask16 m = __mmask16(ni >= 16 ? 0xffffu : (1u << ni) - 1);
      auto row = [&](int64_t k) { return k < K ? _mm512_maskz_loadu_ps(m, A + k * lda + i0) : _mm512_setzero_ps(); };
      __m512 v[16];
      for (int p = 0; p < 16; ++p) {
        const int64_t k = k0 + 2 * p;
        v[p] = _mm512_castsi512_ps(interleave_pairs((__m512i)_mm512_cvtne2ps_pbh(row(k + 1), row(k))));
      }
      transpose16(v);
      for (int64_t i = 0; i < ni; ++i)
        _mm512_mask_storeu_epi16(a + (i0 + i) * Kp + k0, store_mask, _mm512_castps_si512(v[i]));
    }
  }
#else
  (void)ta, (void)r0, (void)r1, (void)K, (void)Kp, (void)A, (void)lda, (void)a;
#endif
}

// Columns [n0, n0 + nt) of op(B) into their VNNI panel ([Kp/2][nt][2]). For a transposed B
// (stored N×K) a pair is two neighbours of a stored row: each row is rounded into `tmp` (nt rows
// of Kp/2 pairs), whose 32-bit pairs are then transposed in 16×16 blocks.
void pack_b(bool tb, int64_t n0, int64_t nt, int64_t K, int64_t Kp, const float* B, int64_t ldb, uint16_t* tmp,
            uint16_t* panel) {
#if defined(__AVX512BF16__)
  if (!tb) {
    for (int64_t k2 = 0; k2 < Kp / 2; ++k2)
      pack_pair(B + 2 * k2 * ldb + n0, 2 * k2 + 1 < K ? B + (2 * k2 + 1) * ldb + n0 : nullptr, nt, panel + k2 * nt * 2);
    return;
  }
  const int64_t P = Kp / 2;  // pairs per row
  for (int64_t j = 0; j < nt; ++j) {
    uint16_t* row = tmp + j * Kp;
    round_row(B + (n0 + j) * ldb, K, row);
    if (Kp > K) row[K] = 0;
  }
  const float* pairs = reinterpret_cast<const float*>(tmp);  // (nt × P) 32-bit pairs, moved as bits
  float* out = reinterpret_cast<float*>(panel);              // (P × nt)
  for (int64_t j0 = 0; j0 < nt; j0 += 16)
    for (int64_t p0 = 0; p0 < P; p0 += 16) {
      const int64_t nj = std::min<int64_t>(16, nt - j0), np = std::min<int64_t>(16, P - p0);
      __m512 v[16];
      load_transposed(pairs + j0 * P + p0, nj, np, P, v);
      const __mmask16 m = __mmask16(nj >= 16 ? 0xffffu : (1u << nj) - 1);
      for (int64_t p = 0; p < np; ++p) _mm512_mask_storeu_ps(out + (p0 + p) * nt + j0, m, v[p]);
    }
#else
  (void)tb, (void)n0, (void)nt, (void)K, (void)Kp, (void)B, (void)ldb, (void)tmp, (void)panel;
#endif
}

// One tile: C[m0.., n0..] (mt×nt) = a rows m0.. · panel, inner dimension [k_begin, k_end) of Kp
// (even bounds), in blocks of 256 past 512 as the float tiles. acc: C += instead of =.
void bf16_tile(int64_t mt, int64_t nt, int64_t Kp, int64_t k_begin, int64_t k_end, const uint16_t* a_rows,
               const uint16_t* panel, float* C, int64_t ldc, bool acc) {
  const int64_t K = k_end - k_begin;
  const int64_t kb = K > 512 ? 256 : K;
  const float alpha = 1.0f, zero = 0.0f, one = 1.0f;
  const int flags = LIBXSMM_GEMM_FLAG_VNNI_A;
  const libxsmm_blasint xlda = libxsmm_blasint(nt), xldb = libxsmm_blasint(Kp), xldc = libxsmm_blasint(ldc);
  for (int64_t k0 = k_begin; k0 < k_end; k0 += kb) {
    const int64_t kn = std::min(kb, k_end - k0);
    const bool add = acc || k0 > k_begin;
    const libxsmm_bsmmfunction f =
        libxsmm_bsmmdispatch(libxsmm_blasint(nt), libxsmm_blasint(mt), libxsmm_blasint(kn), &xlda, &xldb, &xldc, &alpha,
                             add ? &one : &zero, &flags, nullptr);
    COVAR_ASSERT(f != nullptr, "libxsmm has no bf16 kernel for {}x{}x{}", nt, mt, kn);
    f(reinterpret_cast<const libxsmm_bfloat16*>(panel + (k0 / 2) * nt * 2),
      reinterpret_cast<const libxsmm_bfloat16*>(a_rows + k0), C);
  }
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
void product(bool ta, bool tb, int64_t m0, int64_t m, int64_t n0, int64_t n, int64_t K, const T* A, int64_t lda,
             const T* B, int64_t ldb, T* C, int64_t ldc, bool acc) {
#if COVAR_HAVE_LIBXSMM
  if constexpr (std::is_same_v<T, float>) {
    if (!tb && xsmm_tile(ta, m, n, K, ta ? A + m0 : A + m0 * lda, lda, B + n0, ldb, C + m0 * ldc + n0, ldc, acc))
      return;
  }
#endif
  auto c = mat(C + m0 * ldc + n0, m, n, ldc);
  // op(A) rows m0.. and op(B) columns n0.., taken as views of the stored matrices.
  auto run = [&](const auto& a, const auto& b) {
    if (acc)
      c.noalias() += a * b;
    else
      c.noalias() = a * b;
  };
  if (!ta && !tb)
    run(cmat(A + m0 * lda, m, K, lda), cmat(B + n0, K, n, ldb));
  else if (!ta && tb)
    run(cmat(A + m0 * lda, m, K, lda), cmat(B + n0 * ldb, n, K, ldb).transpose());
  else if (ta && !tb)
    run(cmat(A + m0, K, m, lda).transpose(), cmat(B + n0, K, n, ldb));
  else
    run(cmat(A + m0, K, m, lda).transpose(), cmat(B + n0 * ldb, n, K, ldb).transpose());
}

// libxsmm has no kernel for a transposed B (its transposed A): B (N×K) is transposed into
// `into` (K×N) once per product, which costs N·K copies against 2·M·N·K FLOPs.
template <class T>
void untranspose_b(bool& tb, int64_t N, int64_t K, const T*& B, int64_t& ldb, Workspace::Frame& f) {
#if COVAR_HAVE_LIBXSMM
  if constexpr (std::is_same_v<T, float>) {
    if (!tb) return;
    init_libxsmm();
    T* into = f.take<T>(N * K);
    transpose_into(B, N, K, ldb, into, N, false);
    B = into;
    ldb = N;
    tb = false;
  }
#else
  (void)tb, (void)N, (void)K, (void)B, (void)ldb, (void)f;
#endif
}

// C (M×N, ldc) = (or +=) the sum of kchunks partial products (kchunks, M, N), in chunk order:
// the split-K products' result, the same for any thread count.
template <class T>
void sum_k_chunks(const T* partial, int64_t kchunks, int64_t M, int64_t N, T* C, int64_t ldc, bool acc) {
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
}

#if COVAR_HAVE_LIBXSMM
// C (M×N, ldc) = (or +=) ctᵀ, ct (N×M) contiguous, in parallel over blocks of C's rows unless serial.
void add_transposed(const float* ct, int64_t M, int64_t N, float* C, int64_t ldc, bool acc, bool serial) {
  auto rows = [&](int64_t r0, int64_t r1) { transpose_into(ct + r0, N, r1 - r0, M, C + r0 * ldc, ldc, acc); };
  if (serial)
    rows(0, M);
  else
    parallel_for_chunks(M, 64, rows);
}

// op(B)'s panel of the 256 columns from n0 (of N) into panels + n0·Kp; a transposed B's rows are
// rounded through bt + n0·Kp. pack_panels: all of them, one after another.
void pack_panel(bool tb, int64_t n0, int64_t N, int64_t K, int64_t Kp, const float* B, int64_t ldb, uint16_t* bt,
                uint16_t* panels) {
  pack_b(tb, n0, std::min(kTileCols, N - n0), K, Kp, B, ldb, tb ? bt + n0 * Kp : nullptr, panels + n0 * Kp);
}
void pack_panels(bool tb, int64_t N, int64_t K, int64_t Kp, const float* B, int64_t ldb, uint16_t* bt,
                 uint16_t* panels) {
  for (int64_t n0 = 0; n0 < N; n0 += kTileCols) pack_panel(tb, n0, N, K, Kp, B, ldb, bt, panels);
}

// Every tile of C (M×N) from op(A) rounded (M×Kp) and op(B)'s panels, one after another.
void bf16_tiles_serial(int64_t M, int64_t N, int64_t Kp, const uint16_t* a, const uint16_t* panels, float* C,
                       int64_t ldc, bool acc) {
  for (int64_t m0 = 0; m0 < M; m0 += kTileRows)
    for (int64_t n0 = 0; n0 < N; n0 += kTileCols)
      bf16_tile(std::min(kTileRows, M - m0), std::min(kTileCols, N - n0), Kp, 0, Kp, a + m0 * Kp, panels + n0 * Kp,
                C + m0 * ldc + n0, ldc, acc);
}

// The bf16 form of gemm (parallel: the same tiles and K chunks as the float one) and of
// product_serial (serial: one thread, whole product).
void gemm_bf16(bool ta, bool tb, int64_t M, int64_t N, int64_t K, const float* A, int64_t lda, const float* B,
               int64_t ldb, float* C, int64_t ldc, bool acc, bool serial, Workspace& ws) {
  // Aᵀ·B (both stored with K as rows: weight gradients, attention's dV and dK): op(A) has to be
  // transposed as it is rounded, which costs about three times the rounding of op(B) per element.
  // With more rows than columns the product is computed as Cᵀ = Bᵀ·A, so that the smaller operand
  // is the transposed one, and Cᵀ is added into C. Depends on the shape only.
  if (ta && !tb && M > N) {
    Workspace::Frame f(ws);
    float* const ct = f.take<float>(N * M);
    gemm_bf16(true, false, N, M, K, B, ldb, A, lda, ct, M, false, serial, ws);
    add_transposed(ct, M, N, C, ldc, acc, serial);
    return;
  }
  const int64_t Kp = K + (K & 1);
  const int64_t tm = (M + kTileRows - 1) / kTileRows, tn = (N + kTileCols - 1) / kTileCols;
  auto nt_of = [&](int64_t j) { return std::min(kTileCols, N - j * kTileCols); };
  auto mt_of = [&](int64_t i) { return std::min(kTileRows, M - i * kTileRows); };
  Workspace::Frame f(ws);
  const int64_t tiles = tm * tn, kchunks = (Kp + kSplitK - 1) / kSplitK;
  if (!serial && tiles <= kSplitMaxTiles && kchunks >= 2) {
    // As the float gemm: K chunks summed in order. Each task rounds its own chunk of its tile's
    // rows of op(A) and columns of op(B) and multiplies them while they are in its cache (rounding
    // both whole first sent them through memory twice); the same bits.
    float* const partial = f.take<float>(kchunks * M * N);
    parallel_for(static_cast<int>(tiles * kchunks), [&](int task) {
      const int64_t kc = task % kchunks, tile = task / kchunks, i = tile / tn, j = tile % tn;
      const int64_t m0 = i * kTileRows, n0 = j * kTileCols, mt = mt_of(i), nt = nt_of(j);
      const int64_t k0 = kc * kSplitK, kn = std::min(K, k0 + kSplitK) - k0, kp = std::min(Kp, k0 + kSplitK) - k0;
      Workspace::Frame g(ws);  // on this task's thread
      uint16_t* const ac = g.take<uint16_t>(mt * kp);
      uint16_t* const pc = g.take<uint16_t>(nt * kp);
      round_a(ta, 0, mt, kn, kp, ta ? A + k0 * lda + m0 : A + m0 * lda + k0, lda, ac);
      pack_b(tb, n0, nt, kn, kp, tb ? B + k0 : B + k0 * ldb, ldb, tb ? g.take<uint16_t>(nt * kp) : nullptr, pc);
      bf16_tile(mt, nt, kp, 0, kp, ac, pc, partial + kc * M * N + m0 * N + n0, N, false);
    });
    sum_k_chunks(partial, kchunks, M, N, C, ldc, acc);
    return;
  }
  // op(A) rounded, op(B)'s panels, a transposed B's rows rounded: read by this call's tasks
  uint16_t* const a = f.take<uint16_t>(M * Kp);
  uint16_t* const b = f.take<uint16_t>(N * Kp);
  uint16_t* const bt = tb ? f.take<uint16_t>(N * Kp) : nullptr;
  auto panel = [&](int64_t j) { return b + j * kTileCols * Kp; };
  if (serial) {
    round_a(ta, 0, M, K, Kp, A, lda, a);
    pack_panels(tb, N, K, Kp, B, ldb, bt, b);
    bf16_tiles_serial(M, N, Kp, a, b, C, ldc, acc);
    return;
  }
  auto pack = [&](int64_t j) { pack_panel(tb, j * kTileCols, N, K, Kp, B, ldb, bt, b); };
  if (tn == 1 || tm >= 4) {
    // op(B)'s panels first, then a task per row tile that rounds its rows of op(A) and multiplies
    // them by every panel while they are in its cache: one wait fewer than rounding all of op(A)
    // first, and op(A) goes through memory once. Only with enough row tiles to keep the threads
    // busy (or a single column tile, where the tiles are the row tiles anyway).
    parallel_for(static_cast<int>(tn), [&](int j) { pack(j); });  // one panel: on this thread
    parallel_for(static_cast<int>(tm), [&](int i) {
      const int64_t m0 = i * kTileRows, mt = mt_of(i);
      round_a(ta, m0, m0 + mt, K, Kp, A, lda, a);
      for (int64_t j = 0; j < tn; ++j)
        bf16_tile(mt, nt_of(j), Kp, 0, Kp, a + m0 * Kp, panel(j), C + m0 * ldc + j * kTileCols, ldc, acc);
    });
    return;
  }
  parallel_for(static_cast<int>(tm + tn), [&](int t) {
    if (t < tm)
      round_a(ta, t * kTileRows, t * kTileRows + mt_of(t), K, Kp, A, lda, a);
    else
      pack(t - tm);
  });
  parallel_for(static_cast<int>(tiles), [&](int tile) {
    const int64_t i = tile / tn, j = tile % tn;
    bf16_tile(mt_of(i), nt_of(j), Kp, 0, Kp, a + i * kTileRows * Kp, panel(j), C + i * kTileRows * ldc + j * kTileCols,
              ldc, acc);
  });
}
#endif

bool bf16_now() {
#if COVAR_HAVE_LIBXSMM
  return g_precision.load(std::memory_order_relaxed) == int(GemmPrecision::kBf16);
#else
  return false;
#endif
}

}  // namespace

std::string bf16_unavailable() {
#if COVAR_HAVE_LIBXSMM && !defined(__AVX512BF16__)
  return "train.precision = \"bf16\" needs covar compiled for AVX512-BF16 (-march=native on such a CPU); this "
         "build is not (use \"fp32\")";
#elif COVAR_HAVE_LIBXSMM
  __builtin_cpu_init();
  if (!__builtin_cpu_supports("avx512bf16"))
    return "train.precision = \"bf16\" needs a CPU with AVX512-BF16 (or AMX); this one has neither (use \"fp32\")";
  return {};
#else
  return "train.precision = \"bf16\" needs covar built with libxsmm (libxsmm-dev, -DCOVAR_LIBXSMM=ON, a native "
         "build); this build uses Eigen's kernels (use \"fp32\")";
#endif
}

void set_gemm_precision(GemmPrecision p) {
  if (p == GemmPrecision::kBf16)
    if (const std::string why = bf16_unavailable(); !why.empty()) fail("{}", why);
  g_precision.store(int(p));
#if COVAR_HAVE_LIBXSMM
  init_libxsmm();
  libxsmm_set_target_arch(xsmm_target(p));
#endif
}

bool gemm_transposes_b() {
#if COVAR_HAVE_LIBXSMM
  return !bf16_now();
#else
  return false;
#endif
}

GemmPrecision gemm_precision() {
  return GemmPrecision(g_precision.load());
}

void reset_flop_count() {
  g_flops.store(0, std::memory_order_relaxed);
}
uint64_t flop_count() {
  return g_flops.load(std::memory_order_relaxed);
}
void add_flops(uint64_t n) {
  g_flops.fetch_add(n, std::memory_order_relaxed);
}

template <class T>
void transpose_into(const T* src, int64_t rows, int64_t cols, int64_t lds, T* dst, int64_t ldd, bool acc) {
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<T, float>) {
    for (int64_t i0 = 0; i0 < cols; i0 += 16)
      for (int64_t j0 = 0; j0 < rows; j0 += 16) {
        const int64_t ni = std::min<int64_t>(16, cols - i0), nj = std::min<int64_t>(16, rows - j0);
        const __mmask16 m = __mmask16(nj >= 16 ? 0xffffu : (1u << nj) - 1);
        __m512 v[16];
        load_transposed(src + j0 * lds + i0, nj, ni, lds, v);  // v[i]: row i0 + i of dst, columns j0..
        for (int64_t i = 0; i < ni; ++i) {
          T* d = dst + (i0 + i) * ldd + j0;
          _mm512_mask_storeu_ps(d, m, acc ? _mm512_add_ps(_mm512_maskz_loadu_ps(m, d), v[i]) : v[i]);
        }
      }
    return;
  }
#endif
  if (acc)
    mat(dst, cols, rows, ldd) += cmat(src, rows, cols, lds).transpose();
  else
    mat(dst, cols, rows, ldd) = cmat(src, rows, cols, lds).transpose();
}

template <class T>
void product_serial(bool ta, bool tb, int64_t M, int64_t N, int64_t K, const T* A, int64_t lda, const T* B, int64_t ldb,
                    T* C, int64_t ldc, bool acc, Workspace& ws) {
  if (M == 0 || N == 0) return;
  if (K == 0) {
    if (!acc) mat(C, M, N, ldc).setZero();
    return;
  }
#if COVAR_HAVE_LIBXSMM
  if constexpr (std::is_same_v<T, float>)
    if (bf16_now()) return gemm_bf16(ta, tb, M, N, K, A, lda, B, ldb, C, ldc, acc, /*serial=*/true, ws);
#endif
  Workspace::Frame f(ws);
  untranspose_b(tb, N, K, B, ldb, f);
  product(ta, tb, 0, M, 0, N, K, A, lda, B, ldb, C, ldc, acc);
}

template <class T>
PreparedB<T>::PreparedB(int64_t k, int64_t n, const T* B, int64_t ld, Workspace::Frame& f) : K(k), N(n), b(B), ldb(ld) {
#if COVAR_HAVE_LIBXSMM
  if constexpr (std::is_same_v<T, float>) {
    if (!bf16_now() || K == 0 || N == 0) return;
    const int64_t Kp = K + (K & 1);
    uint16_t* const p = f.take<uint16_t>(N * Kp);
    pack_panels(false, N, K, Kp, B, ldb, nullptr, p);  // as gemm_bf16's
    panels = p;
  }
#else
  (void)f;
#endif
}

template <class T>
void product_serial(int64_t M, const T* A, int64_t lda, const PreparedB<T>& B, T* C, int64_t ldc, bool acc,
                    Workspace& ws) {
#if COVAR_HAVE_LIBXSMM
  if constexpr (std::is_same_v<T, float>) {
    if (B.panels && M > 0) {  // gemm_bf16's serial path for an untransposed A, B already in panels
      const int64_t Kp = B.K + (B.K & 1);
      Workspace::Frame f(ws);
      uint16_t* const a = f.take<uint16_t>(M * Kp);
      round_a(false, 0, M, B.K, Kp, A, lda, a);
      bf16_tiles_serial(M, B.N, Kp, a, B.panels, C, ldc, acc);
      return;
    }
  }
#endif
  product_serial(false, false, M, B.N, B.K, A, lda, B.b, B.ldb, C, ldc, acc, ws);
}

template <class T>
void gemm_serial(bool ta, bool tb, int64_t M, int64_t N, int64_t K, const T* A, int64_t lda, const T* B, int64_t ldb,
                 T* C, int64_t ldc, bool acc, Workspace& ws) {
  if (M > 0 && N > 0) add_flops(uint64_t(2 * M * N * K));
  product_serial(ta, tb, M, N, K, A, lda, B, ldb, C, ldc, acc, ws);
}

template <class T>
void gemm(bool ta, bool tb, int64_t M, int64_t N, int64_t K, const T* A, int64_t lda, const T* B, int64_t ldb, T* C,
          int64_t ldc, bool acc, Workspace& ws) {
  if (M == 0 || N == 0) return;
  if (K == 0) {
    if (!acc) mat(C, M, N, ldc).setZero();
    return;
  }
  add_flops(uint64_t(2 * M * N * K));
#if COVAR_HAVE_LIBXSMM
  if constexpr (std::is_same_v<T, float>)
    if (bf16_now()) return gemm_bf16(ta, tb, M, N, K, A, lda, B, ldb, C, ldc, acc, /*serial=*/false, ws);
#endif
  // A transposed B and the split-K partials: read by the tasks on other threads until they end.
  Workspace::Frame f(ws);
  untranspose_b(tb, N, K, B, ldb, f);
  const int64_t tm = (M + kTileRows - 1) / kTileRows, tn = (N + kTileCols - 1) / kTileCols;
  const int64_t tiles = tm * tn, kchunks = (K + kSplitK - 1) / kSplitK;
  auto tile_of = [&](int64_t tile, auto&& run) {
    const int64_t i = tile / tn, j = tile % tn;
    const int64_t m0 = i * kTileRows, n0 = j * kTileCols;
    run(m0, std::min(kTileRows, M - m0), n0, std::min(kTileCols, N - n0));
  };
  if (tiles <= kSplitMaxTiles && kchunks >= 2) {
    T* const partial = f.take<T>(kchunks * M * N);  // (kchunks, M, N)
    parallel_for(static_cast<int>(tiles * kchunks), [&](int task) {
      const int64_t kc = task % kchunks, k0 = kc * kSplitK, kn = std::min(kSplitK, K - k0);
      // op(A) columns k0.. and op(B) rows k0..
      const T* a = ta ? A + k0 * lda : A + k0;
      const T* b = tb ? B + k0 : B + k0 * ldb;
      tile_of(task / kchunks, [&](int64_t m0, int64_t m, int64_t n0, int64_t n) {
        product(ta, tb, m0, m, n0, n, kn, a, lda, b, ldb, partial + kc * M * N, N, false);
      });
    });
    sum_k_chunks(partial, kchunks, M, N, C, ldc, acc);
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

template void transpose_into<float>(const float*, int64_t, int64_t, int64_t, float*, int64_t, bool);
template void transpose_into<double>(const double*, int64_t, int64_t, int64_t, double*, int64_t, bool);
template void gemm<float>(bool, bool, int64_t, int64_t, int64_t, const float*, int64_t, const float*, int64_t, float*,
                          int64_t, bool, Workspace&);
template void gemm<double>(bool, bool, int64_t, int64_t, int64_t, const double*, int64_t, const double*, int64_t,
                           double*, int64_t, bool, Workspace&);
template void gemm_serial<float>(bool, bool, int64_t, int64_t, int64_t, const float*, int64_t, const float*, int64_t,
                                 float*, int64_t, bool, Workspace&);
template void product_serial<float>(bool, bool, int64_t, int64_t, int64_t, const float*, int64_t, const float*, int64_t,
                                    float*, int64_t, bool, Workspace&);
template void product_serial<double>(bool, bool, int64_t, int64_t, int64_t, const double*, int64_t, const double*,
                                     int64_t, double*, int64_t, bool, Workspace&);
template struct PreparedB<float>;
template struct PreparedB<double>;
template void product_serial<float>(int64_t, const float*, int64_t, const PreparedB<float>&, float*, int64_t, bool,
                                    Workspace&);
template void product_serial<double>(int64_t, const double*, int64_t, const PreparedB<double>&, double*, int64_t, bool,
                                     Workspace&);
template void gemm_serial<double>(bool, bool, int64_t, int64_t, int64_t, const double*, int64_t, const double*, int64_t,
                                  double*, int64_t, bool, Workspace&);

}  // namespace covar
