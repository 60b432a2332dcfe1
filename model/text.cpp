#include "model/text.h"

#include <algorithm>
#include <cctype>
#include <map>

#include "core/error.h"

namespace covar {

std::vector<std::string> Tokenizer::split(const std::string& text) {
  std::vector<std::string> out;
  std::string cur;
  for (char ch : text) {
    const unsigned char c = static_cast<unsigned char>(ch);
    if (std::isalnum(c))
      cur += char(std::tolower(c));
    else if (!cur.empty())
      out.push_back(std::move(cur)), cur.clear();
  }
  if (!cur.empty()) out.push_back(cur);
  return out;
}

Tokenizer::Tokenizer(const std::vector<std::string>& instructions, int capacity) {
  std::map<std::string, int> seen;
  for (const auto& s : instructions)
    for (auto& w : split(s)) seen.emplace(w, 0);
  for (auto& [w, _] : seen) {
    if (int(words_.size()) + 2 >= capacity) break;
    words_.push_back(w);
  }
}

void Tokenizer::encode(const std::string& text, int max_len, int32_t* ids, uint8_t* mask) const {
  std::fill(ids, ids + max_len, kPad);
  std::fill(mask, mask + max_len, uint8_t(0));
  int n = 0;
  for (const auto& w : split(text)) {
    if (n == max_len) break;
    auto it = std::lower_bound(words_.begin(), words_.end(), w);
    ids[n] = (it != words_.end() && *it == w) ? int32_t(it - words_.begin()) + 2 : kUnk;
    mask[n++] = 1;
  }
  if (n == 0) {
    ids[0] = kUnk;
    mask[0] = 1;
  }
}

template <class T>
void TextEncoder<T>::init(ParamArena<T>& a, const std::string& name, const TextConfig& c) {
  cfg = c;
  arena = &a;
  const int C = c.width;
  if (c.encoder == TextSource::kLearned) {
    tokens.init(a, name + ".token_embedding", c.vocab_size, C);
    pos = a.add(name + ".pos_embedding", {c.tokens, C});
    layers.resize(c.depth);
    for (int i = 0; i < c.depth; ++i) {
      const std::string p = name + ".layers." + std::to_string(i);
      layers[i].norm1.init(a, p + ".norm1", C, true);
      layers[i].attn.init(a, p + ".attn", C, c.heads, false);
      layers[i].norm2.init(a, p + ".norm2", C, true);
      layers[i].mlp.init(a, p + ".mlp", C, int(C * c.mlp_ratio), C);
    }
    norm_final.init(a, name + ".norm_final", C, true);
  } else if (c.input_width > 0) {
    y_proj.init(a, name + ".y_proj", c.input_width, C, C);
  }
  null_embedding = a.add(name + ".null_embedding", {c.tokens, C});
}

template <class T>
void TextEncoder<T>::forward(const int32_t* ids_in, const uint8_t* mask_in, const uint8_t* drop, int B,
                             const T* precomputed) {
  const int Lt = cfg.tokens, C = cfg.width;
  const int64_t rows = int64_t(B) * Lt;
  mask.assign(mask_in, mask_in + rows);
  ids.assign(ids_in, ids_in + rows);
  dropped.assign(drop, drop + B);
  out.resize(rows * C);
  if (cfg.encoder == TextSource::kLearned) {
    x.resize(rows * C);
    tokens.forward(ids.data(), x.data(), rows);
    const T* p = arena->param(pos);
    for (int64_t r = 0; r < rows; ++r)
      for (int c = 0; c < C; ++c) x[r * C + c] += p[(r % Lt) * C + c];
    const auto groups = TokenGroups::contiguous(B, Lt);
    Workspace::Frame f(arena->workspace());
    T* tmp = f.take<T>(rows * C);
    for (auto& L : layers) {
      L.x1 = x;
      L.m1.resize(rows), L.r1.resize(rows), L.n1.resize(rows * C);
      L.norm1.forward(L.x1.data(), L.n1.data(), L.m1.data(), L.r1.data(), rows);
      L.attn.forward(L.n1.data(), tmp, rows, groups, nullptr, mask.data());
      for (int64_t i = 0; i < rows * C; ++i) x[i] += tmp[i];
      L.x2 = x;
      L.m2.resize(rows), L.r2.resize(rows), L.n2.resize(rows * C);
      L.norm2.forward(L.x2.data(), L.n2.data(), L.m2.data(), L.r2.data(), rows);
      L.mlp.forward(L.n2.data(), tmp, rows);
      for (int64_t i = 0; i < rows * C; ++i) x[i] += tmp[i];
    }
    mean.resize(rows), rstd.resize(rows);
    norm_final.forward(x.data(), out.data(), mean.data(), rstd.data(), rows);
  } else {
    COVAR_ASSERT(precomputed, "precomputed text embeddings missing");
    if (cfg.input_width > 0) {
      pre_in.assign(precomputed, precomputed + rows * cfg.input_width);
      y_proj.forward(pre_in.data(), out.data(), rows);
    } else {
      std::copy(precomputed, precomputed + rows * C, out.begin());
    }
  }
  const T* null = arena->param(null_embedding);
  for (int b = 0; b < B; ++b)
    if (dropped[b]) {
      std::copy(null, null + int64_t(Lt) * C, out.begin() + int64_t(b) * Lt * C);
      std::fill(mask.begin() + int64_t(b) * Lt, mask.begin() + int64_t(b + 1) * Lt, uint8_t(1));
    }
}

template <class T>
void TextEncoder<T>::backward(const T* dout, int B) {
  const int Lt = cfg.tokens, C = cfg.width;
  const int64_t rows = int64_t(B) * Lt;
  Workspace::Frame f(arena->workspace());
  T* g = f.copy(dout, rows * C);
  T* dnull = arena->grad(null_embedding);
  for (int b = 0; b < B; ++b)
    if (dropped[b]) {
      for (int64_t i = 0; i < int64_t(Lt) * C; ++i) {
        dnull[i] += g[int64_t(b) * Lt * C + i];
        g[int64_t(b) * Lt * C + i] = T(0);
      }
    }
  if (cfg.encoder != TextSource::kLearned) {
    if (cfg.input_width > 0) y_proj.backward(pre_in.data(), g, nullptr, rows);
    return;
  }
  T* dx = f.zeros<T>(rows * C);
  norm_final.backward(x.data(), mean.data(), rstd.data(), g, dx, rows);
  T* dn = f.take<T>(rows * C);
  const auto groups = TokenGroups::contiguous(B, Lt);
  for (int i = int(layers.size()) - 1; i >= 0; --i) {
    auto& L = layers[i];
    std::fill_n(dn, rows * C, T(0));
    L.mlp.backward(L.n2.data(), dx, dn, rows);
    L.norm2.backward(L.x2.data(), L.m2.data(), L.r2.data(), dn, dx, rows);
    std::fill_n(dn, rows * C, T(0));
    L.attn.backward(L.n1.data(), dx, dn, rows, groups, nullptr);
    L.norm1.backward(L.x1.data(), L.m1.data(), L.r1.data(), dn, dx, rows);
  }
  T* dp = arena->grad(pos);
  for (int64_t r = 0; r < rows; ++r)
    for (int c = 0; c < C; ++c) dp[(r % Lt) * C + c] += dx[r * C + c];
  tokens.backward(ids.data(), dx, rows);
}

template struct TextEncoder<float>;
template struct TextEncoder<double>;

}  // namespace covar
