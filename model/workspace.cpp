#include "model/workspace.h"

#include <algorithm>
#include <atomic>
#include <new>
#include <thread>
#include <vector>

#include "core/error.h"
#include "core/parallel.h"

namespace covar {

namespace {
constexpr size_t kAlign = 64;
constexpr size_t kMinBlock = size_t(1) << 20;

struct BlockDelete {
  void operator()(std::byte* p) const { ::operator delete[](p, std::align_val_t(kAlign)); }
};
using BlockPtr = std::unique_ptr<std::byte[], BlockDelete>;
BlockPtr new_block(size_t bytes) {
  return BlockPtr(static_cast<std::byte*>(::operator new[](bytes, std::align_val_t(kAlign))));
}
}  // namespace

struct Workspace::Stack {
  struct Block {
    BlockPtr mem;
    size_t size = 0;
  };
  std::vector<Block> blocks;
  size_t block = 0, offset = 0;  // the top: block index, byte offset into it
  int depth = 0;                 // open frames
  std::atomic<std::thread::id> owner{};

  size_t capacity() const {
    size_t n = 0;
    for (const Block& b : blocks) n += b.size;
    return n;
  }
  // When the last frame ends: blocks grown during this use become one, so the next use with the
  // same needs fits without allocating.
  void settle() {
    if (blocks.size() <= 1) return;
    const size_t total = capacity();
    blocks.clear();
    blocks.push_back({new_block(total), total});
  }
};

Workspace::Workspace() : stacks_(std::make_unique<Stack[]>(kMaxThreads)) {}
Workspace::~Workspace() = default;
Workspace::Workspace(Workspace&&) noexcept = default;
Workspace& Workspace::operator=(Workspace&&) noexcept = default;

Workspace::Stack& Workspace::stack_here() {
  const int i = thread_index();
  COVAR_ASSERT(i >= 0 && i < kMaxThreads, "thread {} has no workspace stack (at most {} threads)", i, kMaxThreads);
  return stacks_[i];
}

size_t Workspace::capacity() const {
  size_t n = 0;
  for (int i = 0; i < kMaxThreads; ++i) n += stacks_[i].capacity();
  return n;
}

int Workspace::blocks() const {
  size_t n = 0;
  for (int i = 0; i < kMaxThreads; ++i) n += stacks_[i].blocks.size();
  return int(n);
}

Workspace::Frame::Frame(Workspace& ws) : s_(ws.stack_here()) {
  const std::thread::id me = std::this_thread::get_id();
  std::thread::id none{};
  if (!s_.owner.compare_exchange_strong(none, me))
    COVAR_ASSERT(none == me, "a workspace stack used by two threads at once");
  ++s_.depth;
  block_ = s_.block;
  offset_ = s_.offset;
}

Workspace::Frame::~Frame() {
  s_.block = block_;
  s_.offset = offset_;
  if (--s_.depth == 0) {
    s_.settle();
    s_.owner.store(std::thread::id{});
  }
}

void* Workspace::Frame::take_bytes(size_t bytes) {
  bytes = (bytes + kAlign - 1) / kAlign * kAlign;
  for (;;) {
    if (s_.block < s_.blocks.size()) {
      Stack::Block& b = s_.blocks[s_.block];
      if (s_.offset + bytes <= b.size) {
        void* p = b.mem.get() + s_.offset;
        s_.offset += bytes;
        return p;
      }
      if (s_.block + 1 < s_.blocks.size() || s_.offset > 0) {  // the next block, kept or new
        ++s_.block;
        s_.offset = 0;
        continue;
      }
    }
    // Past the last block: a new one, at least as large as all before (growth is geometric).
    const size_t size = std::max({bytes, s_.capacity(), kMinBlock});
    s_.blocks.push_back({new_block(size), size});
    s_.block = s_.blocks.size() - 1;
    s_.offset = 0;
  }
}

}  // namespace covar
