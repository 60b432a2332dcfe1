#include "model/arena.h"

#include <algorithm>
#include <type_traits>

#include "core/error.h"
#include "core/parallel.h"
#include "model/gemm.h"

namespace covar {

template <class T>
int ParamArena<T>::add(std::string name, std::vector<int64_t> shape) {
  COVAR_ASSERT(!allocated_, "parameter '{}' registered after allocate()", name);
  COVAR_ASSERT(!by_name_.contains(name), "parameter '{}' registered twice", name);
  size_t numel = 1;
  for (int64_t d : shape) {
    COVAR_ASSERT(d > 0, "parameter '{}' has a non-positive dimension", name);
    numel *= static_cast<size_t>(d);
  }
  // Every tensor starts on a 16-element boundary, so vector loads of a row start aligned.
  const size_t offset = (total_ + 15) / 16 * 16;
  const int id = static_cast<int>(entries_.size());
  by_name_.emplace(name, id);
  entries_.push_back({std::move(name), std::move(shape), offset, numel});
  total_ = offset + numel;
  return id;
}

template <class T>
void ParamArena<T>::allocate() {
  COVAR_ASSERT(!allocated_);
  params_.assign(total_, T(0));
  grads_.assign(total_, T(0));
  allocated_ = true;
}

template <class T>
void ParamArena<T>::borrow_params(const T* p) {
  COVAR_ASSERT(allocated_ && can_lend(p), "borrow_params: {} floats at {}", total_, static_cast<const void*>(p));
  COVAR_ASSERT(transposed_users_ == 0, "borrow_params while transposes are cached");
  borrowed_ = p;
}

template <class T>
void ParamArena<T>::zero_grad() {
  parallel_for_chunks(int64_t(grads_.size()), int64_t(1) << 18,
                      [&](int64_t b, int64_t e) { std::fill(grads_.begin() + b, grads_.begin() + e, T(0)); });
}

template <class T>
int ParamArena<T>::find(std::string_view name) const {
  auto it = by_name_.find(std::string(name));
  return it == by_name_.end() ? -1 : it->second;
}

template <class T>
void ParamArena<T>::mark_transposed(int id) {
  COVAR_ASSERT(!allocated_ && entries_.at(id).shape.size() == 2);
  marked_.push_back(id);
}

template <class T>
const T* ParamArena<T>::transposed(int id) const {
  if (t_offset_.empty() || t_offset_[id] == kNone) return nullptr;
  return transposed_.data() + t_offset_[id];
}

template <class T>
void ParamArena<T>::cache_transposes() {
  COVAR_ASSERT(allocated_);
  if (transposed_users_++ > 0) return;
  if constexpr (!std::is_same_v<T, float>) return;  // double products never transpose B first
  if (!gemm_transposes_b()) return;
  t_offset_.assign(entries_.size(), kNone);
  size_t total = 0;
  for (int id : marked_) {
    t_offset_[id] = total;
    total += (entries_[id].numel + 15) / 16 * 16;
  }
  transposed_.resize(total);
  for (int id : marked_) {
    const int64_t rows = entries_[id].shape[0], cols = entries_[id].shape[1];
    const T* w = param(id);
    T* wt = transposed_.data() + t_offset_[id];
    // wt (cols × rows) = wᵀ, in blocks of 64 source columns (a pure copy: any split is the same)
    parallel_for_chunks(cols, 64, [&](int64_t c0, int64_t c1) {
      transpose_into(w + c0, rows, c1 - c0, cols, wt + c0 * rows, rows, false);
    });
  }
}

template <class T>
void ParamArena<T>::drop_transposes() {
  COVAR_ASSERT(transposed_users_ > 0);
  if (--transposed_users_ > 0) return;
  t_offset_.clear();  // the buffer's memory is kept: evaluation samples again and again
}

template class ParamArena<float>;
template class ParamArena<double>;

}  // namespace covar
