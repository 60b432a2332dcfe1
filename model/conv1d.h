// 1D convolution layers for the UNet action head, channel-first (B, C, T) as in PyTorch.
#pragma once

#include <string>

#include "model/arena.h"
#include "model/tensor.h"

namespace covar {

// Conv1d: x (B, Cin, Tin) -> y (B, Cout, Tout), Tout = (Tin + 2·pad − K)/stride + 1.
// weight (Cout, Cin, K), bias (Cout).
template <class T>
struct Conv1d {
  ParamArena<T>* arena = nullptr;
  int weight = -1, bias = -1;
  int cin = 0, cout = 0, kernel = 1, stride = 1, pad = 0;

  void init(ParamArena<T>& a, const std::string& name, int cin, int cout, int kernel, int stride = 1, int pad = 0,
            bool with_bias = true);
  int out_len(int tin) const { return (tin + 2 * pad - kernel) / stride + 1; }
  // cols: scratch of (Cin·K, Tout) per call, reused.
  void forward(const T* x, T* y, int B, int tin, Buf<T>& cols) const;
  void backward(const T* x, const T* dy, T* dx, int B, int tin, Buf<T>& cols) const;
};

// ConvTranspose1d (the UNet's up-sampling; Diffusion Policy uses K=4, stride 2, pad 1 to double
// T): x (B, Cin, Tin) -> y (B, Cout, Tout), Tout = (Tin − 1)·stride − 2·pad + K.
// weight (Cin, Cout, K) as in PyTorch, bias (Cout).
template <class T>
struct ConvTranspose1d {
  ParamArena<T>* arena = nullptr;
  int weight = -1, bias = -1;
  int cin = 0, cout = 0, kernel = 4, stride = 2, pad = 1;

  void init(ParamArena<T>& a, const std::string& name, int cin, int cout, int kernel, int stride, int pad,
            bool with_bias = true);
  int out_len(int tin) const { return (tin - 1) * stride - 2 * pad + kernel; }
  void forward(const T* x, T* y, int B, int tin, Buf<T>& cols) const;
  void backward(const T* x, const T* dy, T* dx, int B, int tin, Buf<T>& cols) const;
};

// GroupNorm over (C/G channels × T) per sample and group, affine per channel.
template <class T>
struct GroupNorm {
  ParamArena<T>* arena = nullptr;
  int weight = -1, bias = -1;
  int groups = 1, channels = 0;
  T eps = T(1e-5);

  void init(ParamArena<T>& a, const std::string& name, int groups, int channels, double eps = 1e-5);
  // x, y (B, C, T); mean, rstd (B, G)
  void forward(const T* x, T* y, T* mean, T* rstd, int B, int len) const;
  void backward(const T* x, const T* mean, const T* rstd, const T* dy, T* dx, int B, int len) const;
};

}  // namespace covar
