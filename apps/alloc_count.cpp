// Counts the process's C++ heap allocations for `covar bench` (allocations per training step).
// Replaces the global operator new; every form of delete still ends in free(). Eigen's aligned
// buffers and C libraries call malloc directly and are not counted.
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <new>

namespace {
std::atomic<uint64_t> g_news{0};
}  // namespace

namespace covar {
uint64_t cxx_allocations() { return g_news.load(std::memory_order_relaxed); }
}  // namespace covar

void* operator new(std::size_t n) {
  g_news.fetch_add(1, std::memory_order_relaxed);
  if (void* p = std::malloc(n ? n : 1)) return p;
  throw std::bad_alloc();
}
void* operator new[](std::size_t n) { return ::operator new(n); }
void operator delete(void* p) noexcept { std::free(p); }
void operator delete[](void* p) noexcept { std::free(p); }
void operator delete(void* p, std::size_t) noexcept { std::free(p); }
void operator delete[](void* p, std::size_t) noexcept { std::free(p); }
