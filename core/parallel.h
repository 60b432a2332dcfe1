// A small pool of threads that sleep when idle (no spinning against other pools).
// parallel_for(n, fn) runs fn(i) for i in [0, n); callers split work into a number of pieces
// that depends only on the problem's shape, never on the thread count, so every piece is
// computed the same way whoever runs it: results are bitwise independent of threads.
#pragma once

#include <functional>

namespace covar {

// Sets the threads used by parallel_for (the calling thread counts as one). 1 = no pool.
void set_num_threads(int n);
int num_threads();

void parallel_for(int n, const std::function<void(int)>& fn);

}  // namespace covar

namespace covar {
// Keeps freed memory in the process (no mmap for large blocks, no trimming): on these VMs a
// fresh page costs ≈3.3 ms per MiB to fault in, and per-step buffers would pay it every step
// (PERF-NOTES). Call once at process start.
void tune_allocator();
}  // namespace covar
