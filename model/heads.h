// Action heads: the paper's 1D UNet (Diffusion Policy's ConditionalUnet1D: Conv1d → GroupNorm →
// Mish blocks, FiLM from the timestep embedding, down/up sampling with skips) and a residual
// MLP head for the "w/o UNet" ablation. Both map action-branch features (B, T, C) to actions
// (B, T, L).
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "model/conv1d.h"
#include "model/layers.h"

namespace covar {

// y = Mish(GroupNorm(Conv1d(x))), kernel k, padding k/2. (B, Cin, len) -> (B, Cout, len).
template <class T>
struct Conv1dBlock {
  Conv1d<T> conv;
  GroupNorm<T> norm;
  Buf<T> x, c, mean, rstd, g, y, cols;

  void init(ParamArena<T>& a, const std::string& name, int cin, int cout, int kernel, int groups);
  void forward(const T* x_in, int B, int len);
  void backward(const T* dy, T* dx, int B, int len);
};

// Diffusion Policy's ConditionalResidualBlock1D: block1 → FiLM(scale, bias from Mish(cond)) →
// block2, plus a 1×1 residual conv when the widths differ.
template <class T>
struct ResBlock1d {
  Conv1dBlock<T> block1, block2;
  Linear<T> cond;  // (cond_dim → 2·Cout)
  std::unique_ptr<Conv1d<T>> residual;
  int cin = 0, cout = 0;
  Buf<T> x, cond_x, cond_act, film, h, y, res, cols;

  void init(ParamArena<T>& a, const std::string& name, int cin, int cout, int cond_dim, int kernel, int groups);
  void forward(const T* x_in, const T* cond_in, int B, int len);  // cond (B, cond_dim)
  void backward(const T* dy, T* dx, T* dcond, int B, int len);
};

struct UNetConfig {
  std::vector<int> dims = {64, 128};
  int kernel = 5;
  int groups = 8;
};

template <class T>
struct UNet1d {
  std::vector<ResBlock1d<T>> down, mid, up;  // 2 per level
  std::vector<Conv1d<T>> downsample;
  std::vector<ConvTranspose1d<T>> upsample;
  Conv1dBlock<T> final_block;
  Conv1d<T> final_conv;
  UNetConfig cfg;
  int cin = 0, cout = 0;
  // activations: x0 input, level outputs and sampled tensors, concatenations
  std::vector<Buf<T>> skip, down_out, cat, up_out;
  Buf<T> x0, mid_in, y, cols;

  void init(ParamArena<T>& a, const std::string& name, int cin, int cout, int cond_dim, const UNetConfig& cfg);
  void forward(const T* x, const T* cond, int B, int len);  // x (B, Cin, len) -> y (B, Cout, len)
  void backward(const T* dy, T* dx, T* dcond, int B, int len);
};

// Residual MLP per action step: x += fc2(SiLU(fc1(LN(x)))), then Linear(C, L).
template <class T>
struct ResNetHead {
  struct Block {
    LayerNorm<T> norm;
    Linear<T> fc1, fc2;
    Buf<T> x, mean, rstd, n, pre, act;
  };
  std::vector<Block> blocks;
  Linear<T> out;
  Buf<T> h;

  void init(ParamArena<T>& a, const std::string& name, int dim, int out_dim, int num_blocks);
  void forward(const T* x, T* y, int64_t rows);
  void backward(const T* dy, T* dx, int64_t rows);
};

}  // namespace covar
