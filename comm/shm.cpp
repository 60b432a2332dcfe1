#include "comm/shm.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <utility>

#include "comm/crypto.h"
#include "core/error.h"

namespace covar::comm::detail {

namespace {
constexpr size_t kHeaderBytes = 4096;  // the tag, the stamps, then nothing: the floats start page-aligned
constexpr size_t kStampOffset = 64;    // bytes: the stamps, a cache line after the tag
constexpr uint64_t kMaxFloats = uint64_t{1} << 34;

size_t mapped_bytes(uint64_t floats) {
  return kHeaderBytes + size_t(floats) * sizeof(float);
}
}  // namespace

Segment::~Segment() {
  release();
}

Segment::Segment(Segment&& o) noexcept {
  *this = std::move(o);
}

Segment& Segment::operator=(Segment&& o) noexcept {
  if (this != &o) {
    release();
    fd_ = std::exchange(o.fd_, -1);
    map_ = std::exchange(o.map_, nullptr);
    map_bytes_ = std::exchange(o.map_bytes_, 0);
    data_ = std::exchange(o.data_, nullptr);
    last_stamp_ = std::exchange(o.last_stamp_, 0);
    ref_ = std::exchange(o.ref_, SegmentRef{});
  }
  return *this;
}

void Segment::release() {
  if (map_) ::munmap(map_, map_bytes_);
  if (fd_ >= 0) ::close(fd_);
  fd_ = -1;
  map_ = nullptr;
  data_ = nullptr;
  map_bytes_ = 0;
}

Segment Segment::create(const char* name, size_t floats) {
  COVAR_ASSERT(floats > 0 && floats <= kMaxFloats, "segment of {} floats", floats);
  Segment s;
  s.fd_ = ::memfd_create(name, MFD_CLOEXEC);
  if (s.fd_ < 0) fail("shared memory for the same-host bulk path: memfd_create: {}", std::strerror(errno));
  s.map_bytes_ = mapped_bytes(floats);
  if (::ftruncate(s.fd_, off_t(s.map_bytes_)) != 0)
    fail("shared memory for the same-host bulk path: {} bytes: {}", s.map_bytes_, std::strerror(errno));
  void* p = ::mmap(nullptr, s.map_bytes_, PROT_READ | PROT_WRITE, MAP_SHARED | MAP_POPULATE, s.fd_, 0);
  if (p == MAP_FAILED)
    fail("shared memory for the same-host bulk path: mapping {} bytes: {}", s.map_bytes_, std::strerror(errno));
  s.map_ = p;
  std::memset(p, 0, s.map_bytes_);  // every page allocated now, not on the first step
  s.data_ = reinterpret_cast<float*>(static_cast<uint8_t*>(p) + kHeaderBytes);
  s.ref_.pid = ::getpid();
  s.ref_.fd = s.fd_;
  s.ref_.floats = floats;
  const uint64_t a = crypto::random_u64(), b = crypto::random_u64();
  std::memcpy(s.ref_.tag.data(), &a, 8);
  std::memcpy(s.ref_.tag.data() + 8, &b, 8);
  std::memcpy(p, s.ref_.tag.data(), s.ref_.tag.size());
  return s;
}

namespace {
std::atomic_ref<uint64_t> stamp_at(void* map, int i) {
  COVAR_ASSERT(map && i >= 0 && i < Segment::kStamps, "stamp {} of a segment", i);
  return std::atomic_ref<uint64_t>(*reinterpret_cast<uint64_t*>(static_cast<uint8_t*>(map) + kStampOffset + 8 * i));
}
}  // namespace

// A seqlock's writer: the zero is visible before any write to the part, the new value only after
// all of them (release).
void Segment::begin_write(int i) {
  COVAR_ASSERT(fd_ >= 0, "begin_write on a segment this process does not own");
  stamp_at(map_, i).store(0, std::memory_order_relaxed);
  std::atomic_thread_fence(std::memory_order_release);
}

uint64_t Segment::end_write(int i) {
  COVAR_ASSERT(fd_ >= 0, "end_write on a segment this process does not own");
  stamp_at(map_, i).store(++last_stamp_, std::memory_order_release);
  return last_stamp_;
}

// Acquire, with a fence before it: a reader's loads of the part neither move before its first look
// nor after its second.
uint64_t Segment::stamp(int i) const {
  std::atomic_thread_fence(std::memory_order_acquire);
  return stamp_at(map_, i).load(std::memory_order_acquire);
}

std::optional<Segment> Segment::open(const SegmentRef& ref, std::string* why) {
  auto no = [&](std::string reason) -> std::optional<Segment> {
    if (why) *why = std::move(reason);
    return std::nullopt;
  };
  if (ref.empty() || ref.fd < 0 || ref.floats == 0 || ref.floats > kMaxFloats) return no("no segment offered");
  const std::string path = "/proc/" + std::to_string(ref.pid) + "/fd/" + std::to_string(ref.fd);
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) return no(path + ": " + std::strerror(errno) + " (another host, another user, or gone)");
  struct stat st {};
  const size_t bytes = mapped_bytes(ref.floats);
  if (::fstat(fd, &st) != 0 || !S_ISREG(st.st_mode) || uint64_t(st.st_size) != bytes) {
    ::close(fd);
    return no(path + ": not the segment (its size differs)");
  }
  void* p = ::mmap(nullptr, bytes, PROT_READ, MAP_SHARED | MAP_POPULATE, fd, 0);
  ::close(fd);  // the mapping keeps the file
  if (p == MAP_FAILED) return no(path + ": mapping: " + std::strerror(errno));
  Segment s;
  s.map_ = p;
  s.map_bytes_ = bytes;
  if (std::memcmp(p, ref.tag.data(), ref.tag.size()) != 0) return no(path + ": not the segment (its tag differs)");
  s.data_ = reinterpret_cast<float*>(static_cast<uint8_t*>(p) + kHeaderBytes);
  s.ref_ = ref;
  return s;
}

}  // namespace covar::comm::detail
