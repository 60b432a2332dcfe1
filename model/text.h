// Text conditioning: a word-level tokenizer built from a dataset's instructions, and a small
// transformer encoder over learned embeddings (or precomputed embeddings read elsewhere and
// passed in). A learned null embedding (text_tokens × width) replaces a sample's text for
// classifier-free guidance.
#pragma once

#include <array>
#include <string>
#include <vector>

#include "model/attention.h"
#include "model/blocks.h"

namespace covar {

// Lowercase words of letters and digits. Id 0 = <pad>, 1 = <unk>; words sorted, so the same
// instructions always give the same ids. Capacity = the embedding table's rows: words past it
// map to <unk>.
class Tokenizer {
 public:
  static constexpr int32_t kPad = 0, kUnk = 1;
  Tokenizer() = default;
  Tokenizer(const std::vector<std::string>& instructions, int capacity);
  explicit Tokenizer(std::vector<std::string> words) : words_(std::move(words)) {}

  static std::vector<std::string> split(const std::string& text);
  // ids (max_len) padded with kPad; mask (max_len) 1 for real tokens. Empty text keeps one <unk>.
  void encode(const std::string& text, int max_len, int32_t* ids, uint8_t* mask) const;
  const std::vector<std::string>& words() const { return words_; }  // ids 2, 3, …
  int size() const { return int(words_.size()) + 2; }

 private:
  std::vector<std::string> words_;
};

enum class TextSource { kLearned, kPrecomputed };
inline constexpr std::array<const char*, 2> kTextSourceNames{"learned", "precomputed"};

struct TextConfig {
  TextSource encoder = TextSource::kLearned;
  int tokens = 16;  // max instruction length (context tokens)
  int width = 64;   // context width Ct
  int depth = 2;
  int heads = 4;
  int vocab_size = 512;  // embedding rows (tokenizer capacity)
  // Standard deviation of the token embedding's initialisation: 0.02 as GPT-2's, or 1 as
  // PyTorch's nn.Embedding, whose words then stand out against the position embedding (0.02)
  // from the first step (docs/benchmark.md, "Which block").
  double embedding_std = 0.02;
  double mlp_ratio = 4.0;
  // precomputed only: the embeddings' own width (e.g. 4096 for T5-XXL), projected to `width` by
  // Open-Sora's caption MLP (y_proj: Linear → GELU → Linear). 0 = already `width` wide.
  int input_width = 0;
  // Width of one precomputed embedding row: what the file holds and the model reads.
  int precomputed_width() const { return input_width > 0 ? input_width : width; }
};

template <class T>
struct TextEncoder {
  struct Layer {
    LayerNorm<T> norm1, norm2;
    SelfAttention<T> attn;
    Mlp<T> mlp;
    Buf<T> x1, m1, r1, n1, a1, x2, m2, r2, n2;
  };
  TextConfig cfg;
  Embedding<T> tokens;
  ParamArena<T>* arena = nullptr;
  int pos = -1, null_embedding = -1;
  std::vector<Layer> layers;
  LayerNorm<T> norm_final;
  Mlp<T> y_proj;  // precomputed with input_width > 0
  Buf<T> pre_in;
  Buf<T> x, mean, rstd, out;  // out (B, Lt, Ct): the context
  std::vector<uint8_t> mask;  // (B, Lt)
  std::vector<int32_t> ids;
  std::vector<uint8_t> dropped;

  void init(ParamArena<T>& a, const std::string& name, const TextConfig& cfg);
  // ids, mask (B, Lt); drop (B): 1 = use the null embedding (all tokens valid).
  // precomputed (B, Lt, input_width or Ct) replaces the learned encoder when
  // cfg.encoder == "precomputed".
  void forward(const int32_t* ids, const uint8_t* mask, const uint8_t* drop, int B, const T* precomputed = nullptr);
  void backward(const T* dout, int B);
};

}  // namespace covar
