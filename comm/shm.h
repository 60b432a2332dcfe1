// Shared memory between the processes of one run on one host: the same-host bulk path
// (docs/protocol.md, "Same-host bulk path"). INTERNAL to comm/.
//
// A segment is an anonymous memory file (memfd_create) that its owner maps; another process of
// the same user opens it as /proc/OWNER_PID/fd/FD, which the kernel allows only to processes that
// may ptrace the owner (the same user, or root). Its first page holds a random tag that the owner
// announces sealed (JoinReply, Ready), so a process that opens some other file under that name
// (another host's pid, a pid reused after the owner died) finds out and does not use it. The file
// goes away with the last process that has it open or mapped: nothing is left behind, even after
// SIGKILL.
//
// The same page holds the stamps: one per part of the payload that the owner writes as a whole
// and announces (the coordinator's two parameter slots; a worker's sum is part 0). The owner
// zeroes a part's stamp before it changes the part and gives it a value never used before in
// this segment once the part is complete; the sealed notice names that value. A reader that
// finds it (before it reads, and again after a bounded read) knows that the part is the one
// announced and was not being rewritten: what a checksum of the part would tell, without reading
// the part once more.
#pragma once

#include <array>
#include <atomic>
#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>

namespace covar::comm::detail {

// The coordinator's segment holds two parameter slots, each starting on a 64-byte boundary (the
// payload starts page-aligned): slot i at i · params_slot_stride(param_count) floats.
inline size_t params_slot_stride(size_t param_count) {
  return (param_count + 15) / 16 * 16;
}

// What another process needs to open a segment (sealed in JoinReply and Ready; pid 0: none).
struct SegmentRef {
  int64_t pid = 0;
  int32_t fd = -1;
  uint64_t floats = 0;  // of the payload, after the header page
  std::array<uint8_t, 16> tag{};
  bool empty() const { return pid == 0; }
  bool operator==(const SegmentRef&) const = default;
};
inline constexpr size_t kSegmentRefBytes = 8 + 4 + 8 + 16;

class Segment {
 public:
  Segment() = default;
  ~Segment();
  Segment(Segment&& o) noexcept;
  Segment& operator=(Segment&& o) noexcept;
  Segment(const Segment&) = delete;
  Segment& operator=(const Segment&) = delete;

  // A new segment of `floats` floats after the header page, mapped and pre-faulted (this VM
  // spends ~3 ms per fresh MiB on page faults: docs/performance.md). Fails (covar::Error) with
  // one line when the kernel refuses.
  static Segment create(const char* name, size_t floats);
  // Maps the segment `ref` names, read-only (only its owner writes it) and pre-faulted; nullopt,
  // with the reason in *why, when it is not this host's, not this user's, or not the segment (size
  // or tag).
  static std::optional<Segment> open(const SegmentRef& ref, std::string* why);

  static constexpr int kStamps = 2;
  // The owner's side: before part i changes, and once it is complete (the part's new stamp).
  void begin_write(int i);
  uint64_t end_write(int i);
  // Part i's stamp as it is now (0: being written, or never).
  uint64_t stamp(int i) const;
  // Whether part i is the complete write a notice named by `stamp` (0 never is one).
  bool holds(int i, uint64_t stamp) const { return stamp != 0 && this->stamp(i) == stamp; }

  float* data() const { return data_; }  // writable only in the owner's mapping (create)
  size_t floats() const { return ref_.floats; }
  const SegmentRef& ref() const { return ref_; }
  explicit operator bool() const { return data_ != nullptr; }

 private:
  void release();
  int fd_ = -1;  // ours (create); closed after mapping for an opened one
  void* map_ = nullptr;
  size_t map_bytes_ = 0;
  float* data_ = nullptr;
  uint64_t last_stamp_ = 0;  // the owner's: the stamps it gave, 1, 2, ...
  SegmentRef ref_;
};

}  // namespace covar::comm::detail
