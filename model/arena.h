// The parameter arena: an ordered table of named tensors {name, shape, offset} and flat,
// parallel buffers for parameters and gradients. Names are PyTorch-style
// (`video.blocks.3.attn_spatial.qkv.weight`) and are the checkpoint keys. It also holds the
// model's scratch (model/workspace.h), which the modules built on it borrow from.
#pragma once

#include <cstddef>
#include <cstdint>
#include <span>
#include <string>
#include <string_view>
#include <unordered_map>
#include <vector>

#include "model/workspace.h"

namespace covar {

struct TensorEntry {
  std::string name;
  std::vector<int64_t> shape;
  size_t offset = 0;  // in elements, into the flat buffers
  size_t numel = 0;
};

template <class T>
class ParamArena {
 public:
  // Registers a tensor; only before allocate(). Returns its id (the index in entries()).
  int add(std::string name, std::vector<int64_t> shape);
  // Allocates the flat buffers (zeroed). Registration is closed afterwards.
  void allocate();
  bool allocated() const { return allocated_; }

  // While the parameters are borrowed (borrow_params), param() points into the lender's memory,
  // which may be read-only: only for reading then.
  T* param(int id) { return base() + entries_[id].offset; }
  const T* param(int id) const { return base() + entries_[id].offset; }
  T* grad(int id) { return grads_.data() + entries_[id].offset; }
  const T* grad(int id) const { return grads_.data() + entries_[id].offset; }

  // The arena's own parameters, to write: ends a borrow first (own_params).
  std::span<T> params() {
    own_params();
    return params_;
  }
  std::span<const T> params() const { return borrowed_ ? std::span<const T>(borrowed_, total_) : params_; }
  // Reads the parameters from p[0, size()) instead of a copy of them: a worker trains from the
  // published version where it lies (worker/job.cpp: load_for_step). p must stay unchanged and
  // alive until the borrow ends, and be aligned as the arena's own buffer is (malloc's 16 bytes;
  // the tensors' offsets are multiples of 16 elements). own_params() ends
  // it; the arena's own values are then those from before the borrow (p is not read again: it may
  // be gone).
  void borrow_params(const T* p);
  static bool can_lend(const T* p) { return p && reinterpret_cast<uintptr_t>(p) % alignof(std::max_align_t) == 0; }
  void own_params() { borrowed_ = nullptr; }
  bool borrowed() const { return borrowed_ != nullptr; }
  std::span<T> grads() { return grads_; }
  std::span<const T> grads() const { return grads_; }
  void zero_grad();

  const std::vector<TensorEntry>& entries() const { return entries_; }
  const TensorEntry& entry(int id) const { return entries_[id]; }
  int find(std::string_view name) const;  // -1 when absent
  size_t size() const { return total_; }
  // The scratch of every module built on this arena (model/workspace.h).
  Workspace& workspace() const { return workspace_; }

  // Weights that are multiplied transposed (Linear's W, out × in) are marked when registered.
  // While a TransposedWeights lives, transposed(id) is Wᵀ (in × out), made once from the
  // parameters as they were when it was made; the parameters must not change meanwhile (one
  // sampling call: 30 forwards with the same weights). nullptr otherwise, and always where the
  // product would not transpose W itself (gemm_transposes_b()), so a caller that passes Wᵀ
  // untransposed computes the same bits as one that passes W transposed.
  void mark_transposed(int id);
  const T* transposed(int id) const;

  // While a ForwardOnly lives, no backward pass follows the forwards (sampling): the modules built
  // on the arena keep nothing that only a backward pass reads (attention's probabilities).
  bool forward_only() const { return forward_only_ > 0; }

 private:
  template <class>
  friend class TransposedWeights;
  template <class>
  friend class ForwardOnly;
  void cache_transposes();
  void drop_transposes();
  T* base() { return borrowed_ ? const_cast<T*>(borrowed_) : params_.data(); }
  const T* base() const { return borrowed_ ? borrowed_ : params_.data(); }

  std::vector<TensorEntry> entries_;
  std::unordered_map<std::string, int> by_name_;
  std::vector<T> params_, grads_;
  const T* borrowed_ = nullptr;  // the lender's parameters while borrowed
  size_t total_ = 0;
  bool allocated_ = false;
  mutable Workspace workspace_;   // scratch, not state: borrowing it changes no result
  std::vector<int> marked_;       // ids of weights multiplied transposed
  std::vector<T> transposed_;     // their transposes, while cached
  std::vector<size_t> t_offset_;  // per entry: its offset in transposed_, or kNone
  int transposed_users_ = 0;
  int forward_only_ = 0;
  static constexpr size_t kNone = ~size_t(0);
};

// Keeps the transposes of an arena's marked weights for its lifetime (nested ones share them).
template <class T>
class TransposedWeights {
 public:
  explicit TransposedWeights(ParamArena<T>& a) : a_(a) { a_.cache_transposes(); }
  ~TransposedWeights() { a_.drop_transposes(); }
  TransposedWeights(const TransposedWeights&) = delete;
  TransposedWeights& operator=(const TransposedWeights&) = delete;

 private:
  ParamArena<T>& a_;
};

// Marks the arena's forwards as forward-only (forward_only()) for its lifetime; nests.
template <class T>
class ForwardOnly {
 public:
  explicit ForwardOnly(ParamArena<T>& a) : a_(a) { ++a_.forward_only_; }
  ~ForwardOnly() { --a_.forward_only_; }
  ForwardOnly(const ForwardOnly&) = delete;
  ForwardOnly& operator=(const ForwardOnly&) = delete;

 private:
  ParamArena<T>& a_;
};

extern template class ParamArena<float>;
extern template class ParamArena<double>;

}  // namespace covar
