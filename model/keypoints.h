// Spatial-softmax keypoints (Levine et al. 2016, "End-to-End Training of Deep Visuomotor
// Policies"; Diffusion Policy's image encoder ends the same way): a small convolution over the
// condition frame, a softmax over the pixels per feature map, and the expected image coordinates
// under each softmax. K maps give 2K numbers that are linear in where things are, which is what
// an end-effector target needs; a transformer reading 4×4-pixel patch tokens has to learn that
// map from sin-cos position codes, and on the embedded benchmark it did not (docs/benchmark.md).
//
// With a text width, the hidden features are FiLM-modulated by the instruction (RT-1's
// FiLM-conditioned image encoder; Perez et al. 2018): act · (1 + γ) + β per hidden channel, with
// (γ, β) a linear map of the pooled instruction, zero at initialisation. The maps can then find
// "the red block" rather than every block.
#pragma once

#include <cstdint>
#include <string>

#include "model/arena.h"
#include "model/layers.h"
#include "model/tensor.h"

namespace covar {

template <class T>
struct Keypoints {
  Linear<T> conv;      // 3×3 neighbourhood (C·9, zero-padded) -> hidden, at every pixel
  Linear<T> features;  // GELU(hidden) -> K softmax logits per pixel
  Linear<T> film;      // text_width > 0: instruction (text_width) -> (γ, β) (2·hidden)
  int log_scale = -1;  // (K) softmax temperature, in log space (learned)
  int channels = 0, height = 0, width = 0, hidden = 0, k = 0, text_width = 0;

  // Workspace of the last forward (sized from the batch on first use).
  Buf<T> cols;                   // (B·H·W, C·9)
  Buf<T> pre;                    // (B·H·W, hidden)
  Buf<T> act;                    // (B·H·W, hidden)
  Buf<T> raw;                    // (B·H·W, K) logits before the temperature
  Buf<T> prob;                   // (B·H·W, K) softmax over the H·W pixels of each sample, per map
  Buf<T> out;                    // (B, 2K): (x_k, y_k) in [-1, 1], x along the width, y along the height
  Buf<T> text_in;                // (B, text_width) the instruction of the last forward (FiLM only)
  Buf<T> gb;                     // (B, 2·hidden) γ then β per sample
  Buf<T> gelu;                   // (B·H·W, hidden) GELU(pre) before the FiLM (act is after it)
  Buf<T> draw, dact, dpre, dgb;  // backward
  Buf<T> dtext;                  // (B, text_width) after backward: d loss / d instruction (FiLM only)

  void init(ParamArena<T>& a, const std::string& name, int channels, int height, int width, int hidden, int k,
            int text_width = 0);
  int out_dim() const { return 2 * k; }
  // frame: (B, C, H, W) pixels; text: (B, text_width) when text_width > 0. Fills `out`.
  void forward(const T* frame, int B, const T* text = nullptr);
  // dout: (B, 2K). Accumulates parameter gradients (the pixels need none) and, with FiLM, sets
  // dtext.
  void backward(const T* dout, int B);
};

extern template struct Keypoints<float>;
extern template struct Keypoints<double>;

}  // namespace covar
