#include "core/parallel.h"

#include <atomic>
#include <condition_variable>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>

#include "core/error.h"

namespace covar {
namespace {

class Pool {
 public:
  explicit Pool(int helpers) {
    for (int i = 0; i < helpers; ++i) threads_.emplace_back([this] { loop(); });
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
    {
      std::lock_guard lock(mu_);
      fn_ = &fn;
      n_ = n;
      next_.store(0);
      pending_ = static_cast<int>(threads_.size());
      ++generation_;
    }
    wake_.notify_all();
    work();
    std::unique_lock lock(mu_);
    done_.wait(lock, [this] { return pending_ == 0; });
    fn_ = nullptr;
  }

 private:
  void work() {
    for (int i = next_.fetch_add(1); i < n_; i = next_.fetch_add(1)) (*fn_)(i);
  }
  void loop() {
    uint64_t seen = 0;
    for (;;) {
      {
        std::unique_lock lock(mu_);
        wake_.wait(lock, [&] { return quit_ || generation_ != seen; });
        if (quit_) return;
        seen = generation_;
      }
      work();
      {
        std::lock_guard lock(mu_);
        --pending_;
      }
      done_.notify_one();
    }
  }

  std::vector<std::thread> threads_;
  std::mutex mu_;
  std::condition_variable wake_, done_;
  const TaskRef* fn_ = nullptr;
  int n_ = 0;
  std::atomic<int> next_{0};
  int pending_ = 0;
  uint64_t generation_ = 0;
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

int num_threads() { return g_threads; }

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
