// Shape legend (STYLE.md): B batch, F frames, H×W grid, P patch, N tokens, C width, NH heads,
// D head dim, T action steps, L action dims. Buffers are row-major; every buffer carries its
// shape in a comment. Layers see Eigen maps over raw pointers, never own parameter memory.
#pragma once

#include <Eigen/Core>

#include <cstdint>
#include <vector>

namespace covar {

template <class T>
using MatR = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
template <class T>
using MapM = Eigen::Map<MatR<T>, Eigen::Unaligned, Eigen::OuterStride<>>;
template <class T>
using CMapM = Eigen::Map<const MatR<T>, Eigen::Unaligned, Eigen::OuterStride<>>;
template <class T>
using MapV = Eigen::Map<Eigen::Matrix<T, Eigen::Dynamic, 1>>;
template <class T>
using CMapV = Eigen::Map<const Eigen::Matrix<T, Eigen::Dynamic, 1>>;

// rows × cols view with a leading dimension (elements between row starts).
template <class T>
MapM<T> mat(T* p, int64_t rows, int64_t cols, int64_t ld) {
  return MapM<T>(p, rows, cols, Eigen::OuterStride<>(ld));
}
template <class T>
MapM<T> mat(T* p, int64_t rows, int64_t cols) {
  return mat(p, rows, cols, cols);
}
template <class T>
CMapM<T> cmat(const T* p, int64_t rows, int64_t cols, int64_t ld) {
  return CMapM<T>(p, rows, cols, Eigen::OuterStride<>(ld));
}
template <class T>
CMapM<T> cmat(const T* p, int64_t rows, int64_t cols) {
  return cmat(p, rows, cols, cols);
}

// A plain owned buffer (activations, caches). resize() to an unchanged size never allocates.
template <class T>
using Buf = std::vector<T>;

}  // namespace covar
