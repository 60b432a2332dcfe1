#include "core/parallel.h"

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>

#include "core/error.h"

namespace covar {
namespace {

// Helpers wait for work spinning for up to kSpin, then sleeping on a condition variable; the
// caller waits for their completion the same way. A step runs hundreds of parallel_for calls of
// 10–100 µs each, and a futex wake-up on these VMs costs about as much as one, so a short
// bounded spin is what lets a second thread help; after kSpin without work nothing spins, so
// idle pools never compete with other processes for long.
constexpr auto kSpin = std::chrono::microseconds(100);

inline void cpu_relax() {
#if defined(__x86_64__) || defined(__i386__)
  __builtin_ia32_pause();
#endif
}

// Spins until done() or kSpin has passed; returns done().
template <class F>
bool spin_until(F&& done) {
  const auto until = std::chrono::steady_clock::now() + kSpin;
  for (int i = 0;; ++i) {
    if (done()) return true;
    cpu_relax();
    if ((i & 63) == 63 && std::chrono::steady_clock::now() > until) return done();
  }
}

thread_local int t_index = 0;  // thread_index(): set once by each helper

class Pool {
 public:
  explicit Pool(int helpers) : helpers_(helpers) {
    for (int i = 0; i < helpers; ++i)
      threads_.emplace_back([this, i] {
        t_index = i + 1;
        loop();
      });
  }
  ~Pool() {
    {
      std::lock_guard lock(mu_);
      quit_ = true;
    }
    wake_.notify_all();
    for (auto& t : threads_) t.join();
  }

  void run(int n, TaskRef fn) {
    fn_ = &fn;
    n_ = n;
    next_.store(0, std::memory_order_relaxed);
    pending_.store(helpers_, std::memory_order_relaxed);
    {
      std::lock_guard lock(mu_);  // a helper about to sleep sees the new generation
      generation_.fetch_add(1, std::memory_order_release);
    }
    wake_.notify_all();
    work();
    auto finished = [this] { return pending_.load(std::memory_order_acquire) == 0; };
    if (!spin_until(finished)) {
      std::unique_lock lock(mu_);
      done_.wait(lock, finished);
    }
    fn_ = nullptr;
  }

 private:
  void work() {
    for (int i = next_.fetch_add(1); i < n_; i = next_.fetch_add(1)) (*fn_)(i);
  }
  void loop() {
    uint64_t seen = 0;
    for (;;) {
      auto fresh = [&] { return generation_.load(std::memory_order_acquire) != seen; };
      if (!spin_until(fresh)) {
        std::unique_lock lock(mu_);
        wake_.wait(lock, [&] { return quit_ || fresh(); });
        if (quit_) return;
      }
      seen = generation_.load(std::memory_order_acquire);
      work();
      if (pending_.fetch_sub(1, std::memory_order_acq_rel) == 1) {
        std::lock_guard lock(mu_);  // the caller may be about to sleep on done_
        done_.notify_one();
      }
    }
  }

  const int helpers_;
  std::vector<std::thread> threads_;
  std::mutex mu_;
  std::condition_variable wake_, done_;
  const TaskRef* fn_ = nullptr;
  int n_ = 0;
  std::atomic<int> next_{0};
  std::atomic<int> pending_{0};
  std::atomic<uint64_t> generation_{0};
  bool quit_ = false;
};

int g_threads = 1;
std::unique_ptr<Pool> g_pool;
thread_local bool t_inside = false;  // nested parallel_for runs inline

}  // namespace

void set_num_threads(int n) {
  if (n < 1) fail("--threads must be at least 1 (got {})", n);
  if (n == g_threads) return;
  g_pool.reset();
  g_threads = n;
  if (n > 1) g_pool = std::make_unique<Pool>(n - 1);
}

int num_threads() {
  return g_threads;
}

int thread_index() {
  return t_index;
}

void parallel_for(int n, TaskRef fn) {
  if (n <= 0) return;
  if (!g_pool || n == 1 || t_inside) {
    for (int i = 0; i < n; ++i) fn(i);
    return;
  }
  t_inside = true;
  auto guarded = [&](int i) {
    const bool outer = t_inside;
    t_inside = true;
    fn(i);
    t_inside = outer;
  };
  g_pool->run(n, TaskRef(guarded));
  t_inside = false;
}

}  // namespace covar

#include <malloc.h>

namespace covar {
void tune_allocator() {
  mallopt(M_MMAP_THRESHOLD, 1 << 30);
  mallopt(M_TRIM_THRESHOLD, -1);
  mallopt(M_TOP_PAD, 64 << 20);
}
}  // namespace covar
