#include "model/arena.h"

#include <algorithm>

#include "core/error.h"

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
void ParamArena<T>::zero_grad() {
  std::fill(grads_.begin(), grads_.end(), T(0));
}

template <class T>
int ParamArena<T>::find(std::string_view name) const {
  auto it = by_name_.find(std::string(name));
  return it == by_name_.end() ? -1 : it->second;
}

template class ParamArena<float>;
template class ParamArena<double>;

}  // namespace covar
