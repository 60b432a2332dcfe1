// Scratch memory, owned and passed explicitly: the model's ParamArena holds one Workspace beside
// its parameters and gradients (as llm.c's model struct holds its activations), modules reach it
// through the arena they were built on, and free functions (gemm, attention, the row sums) take
// it as an argument. No buffer in model/ is thread_local.
//
// A Workspace is one stack per pool thread (core/parallel.h, thread_index()). A Frame borrows
// memory from the calling thread's stack in order and gives all of it back when it ends, so a
// nested call gets fresh memory by construction, and a parallel task opens its own frame on the
// stack of the thread that runs it. A stack used by a second thread while one of its frames is
// open fails an assertion (caught, not trusted to comments). Memory grows while the first step
// finds its high-water mark; when the stack empties it becomes one block of that size, so later
// steps allocate nothing.
#pragma once

#include <cstddef>
#include <cstdint>
#include <cstring>
#include <memory>
#include <span>

namespace covar {

class Workspace {
 public:
  static constexpr int kMaxThreads = 256;
  Workspace();
  ~Workspace();
  Workspace(Workspace&&) noexcept;
  Workspace& operator=(Workspace&&) noexcept;

  size_t capacity() const;  // bytes held by all stacks
  int blocks() const;       // blocks held by all stacks (one per stack that was used, once warm)

  class Frame;

 private:
  struct Stack;
  Stack& stack_here();
  std::unique_ptr<Stack[]> stacks_;
};

class Workspace::Frame {
 public:
  explicit Frame(Workspace& ws);  // on this thread's stack
  ~Frame();
  Frame(const Frame&) = delete;
  Frame& operator=(const Frame&) = delete;

  // n elements, 64-byte aligned, valid until this frame ends: uninitialised, zeroed, or a copy.
  template <class T>
  T* take(int64_t n) {
    return static_cast<T*>(take_bytes(size_t(n > 0 ? n : 0) * sizeof(T)));
  }
  template <class T>
  T* zeros(int64_t n) {
    T* p = take<T>(n);
    if (n > 0) std::memset(static_cast<void*>(p), 0, size_t(n) * sizeof(T));
    return p;
  }
  // The same as spans, for code that reads .size() or iterates.
  template <class T>
  std::span<T> buffer(int64_t n) {
    return {take<T>(n), size_t(n > 0 ? n : 0)};
  }
  template <class T>
  std::span<T> zero_buffer(int64_t n) {
    return {zeros<T>(n), size_t(n > 0 ? n : 0)};
  }
  template <class T>
  T* copy(const T* src, int64_t n) {
    T* p = take<T>(n);
    if (n > 0) std::memcpy(static_cast<void*>(p), src, size_t(n) * sizeof(T));
    return p;
  }

 private:
  void* take_bytes(size_t bytes);
  Stack& s_;
  size_t block_, offset_;  // the stack's top when this frame opened
};

}  // namespace covar
