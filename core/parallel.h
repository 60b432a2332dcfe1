// A small pool of threads that sleep when idle (no spinning against other pools).
// parallel_for(n, fn) runs fn(i) for i in [0, n); callers split work into a number of pieces
// that depends only on the problem's shape, never on the thread count, so every piece is
// computed the same way whoever runs it: results are bitwise independent of threads.
#pragma once

#include <cstdint>
#include <type_traits>
#include <utility>

namespace covar {

// Sets the threads used by parallel_for (the calling thread counts as one). 1 = no pool.
void set_num_threads(int n);
int num_threads();
// The calling thread's place in the pool: 0 for any thread that is not one of its helpers (the
// caller of parallel_for among them), 1 .. num_threads() - 1 for the helpers. Workspaces keep one
// scratch stack per place (model/workspace.h).
int thread_index();

// A non-owning reference to a callable `void(int)`: no allocation, one indirect call per task.
class TaskRef {
 public:
  template <class F, class = std::enable_if_t<!std::is_same_v<std::decay_t<F>, TaskRef>>>
  TaskRef(F&& f)
      : obj_(const_cast<void*>(static_cast<const void*>(&f))),  // NOLINT: implicit
        call_([](void* o, int i) { (*static_cast<std::remove_reference_t<F>*>(o))(i); }) {}
  void operator()(int i) const { call_(obj_, i); }

 private:
  void* obj_;
  void (*call_)(void*, int);
};

void parallel_for(int n, TaskRef fn);

// body(i0, i1) over [0, n) cut into pieces of `chunk` (the last shorter): the pieces depend on
// n and chunk only. One piece runs inline.
template <class F>
void parallel_for_chunks(int64_t n, int64_t chunk, F&& body) {
  const int64_t pieces = (n + chunk - 1) / chunk;
  if (pieces <= 1) {
    if (n > 0) body(int64_t(0), n);
    return;
  }
  parallel_for(static_cast<int>(pieces), [&](int p) {
    const int64_t i0 = p * chunk;
    body(i0, i0 + chunk < n ? i0 + chunk : n);
  });
}

}  // namespace covar

namespace covar {
// Keeps freed memory in the process (no mmap for large blocks, no trimming): on these VMs a
// fresh page costs ≈3.3 ms per MiB to fault in, and per-step buffers would pay it every step
// (PERF-NOTES). Call once at process start.
void tune_allocator();
}  // namespace covar
