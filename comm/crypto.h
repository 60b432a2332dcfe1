// Run traffic encryption and authentication (libsodium; AES-256-GCM through libipsec-mb). INTERNAL.
//
// Keys. master = BLAKE2b-256("covar-run-secret-v3" ‖ len ‖ run_id ‖ len ‖ secret); one key per
// topic, K_topic = crypto_kdf_derive_from_key(master, topic id, "covarrun"); one key per sender and
// session, K = BLAKE2b-256(key = K_topic, cipher ‖ sender participant GUID ‖ salt), where the
// salt is 16 random bytes the sender picks when it starts. A message opens only under the key of
// the participant DDS says sent it, so a message captured and written again by another
// participant does not open.
//
// Sealed blob: cipher (1) ‖ salt (16) ‖ seq (8, little-endian) ‖ ciphertext ‖ tag (16). The
// AEAD nonce is seq (zero-padded to 12 or 24 bytes): the sender's counter, never reused under
// one key, since every key is fresh (salt) and seq only grows. The AEAD's associated data is the
// blob's header and the message's clear fields. Cipher: AES-256-GCM where the CPU has AES-NI
// (crypto_aead_aes256gcm_is_available; computed by libipsec-mb, which uses VAES where the CPU
// has it), else XChaCha20-Poly1305 (libsodium); a receiver opens either (AES-GCM only where its
// own CPU has AES-NI).
//
// Replays: a receiver keeps, per sender participant and DDS instance key, the highest seq it has
// opened; a message with a seq not above it is a replay (DDS delivers one writer's samples of one
// instance in order).
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <map>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include "comm/dds.h"

namespace covar::comm::crypto {

enum class Topic : uint8_t { join = 1, reply, ready, assign, params, grad, control, fold };
enum class Cipher : uint8_t { aes256gcm = 1, xchacha20poly1305 = 2 };

using Key = std::array<uint8_t, 32>;
inline constexpr size_t kSaltBytes = 16;
inline constexpr size_t kHeaderBytes = 1 + kSaltBytes + 8;  // cipher, salt, seq
inline constexpr size_t kTagBytes = 16;
inline constexpr size_t kOverhead = kHeaderBytes + kTagBytes;

// Initialises libsodium (once, thread-safe); throws covar::Error if it cannot.
void init();
// True when this process seals and opens AES-256-GCM: the CPU has AES-NI and PCLMULQDQ, and covar
// was built with libipsec-mb (x86-64).
bool aes_gcm_available();
// What this process seals with: AES-256-GCM if aes_gcm_available(), else XChaCha20-Poly1305.
Cipher preferred_cipher();
const char* cipher_name(Cipher c);

// The per-topic keys of a run, derived from its id and secret.
struct RunKeys {
  std::array<Key, 9> topic{};  // index = Topic
  const Key& operator[](Topic t) const { return topic[static_cast<size_t>(t)]; }
};
RunKeys derive_run_keys(std::string_view run_id, std::string_view secret);

// GCC 12 warns falsely (-Wstringop-overflow, -Wrestrict) on small appends to a vector once inlined.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wstringop-overflow"
#pragma GCC diagnostic ignored "-Wrestrict"
#endif
inline void append(std::vector<uint8_t>& b, const void* p, size_t n) {
  if (n == 0) return;
  const size_t at = b.size();
  b.resize(at + n);
  std::memcpy(b.data() + at, p, n);
}
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic pop
#endif

// Associated data: the clear fields of a message, in a fixed order.
class Ad {
 public:
  explicit Ad(Topic t) { b_.push_back(static_cast<uint8_t>(t)); }
  Ad& str(std::string_view s) {
    u32(static_cast<uint32_t>(s.size()));
    return raw(s.data(), s.size());
  }
  Ad& u32(uint32_t v) { return raw(&v, 4); }
  Ad& u64(uint64_t v) { return raw(&v, 8); }
  std::span<const uint8_t> bytes() const { return b_; }

 private:
  Ad& raw(const void* p, size_t n) {
    append(b_, p, n);
    return *this;
  }
  std::vector<uint8_t> b_;
};

// Little-endian body writer and bounds-checked reader (x86-64 and aarch64 are little-endian).
class BodyWriter {
 public:
  explicit BodyWriter(std::vector<uint8_t>& b) : b_(b) {}
  template <class T>
  BodyWriter& put(const T& v) {
    static_assert(std::is_trivially_copyable_v<T>);
    append(b_, &v, sizeof v);
    return *this;
  }
  BodyWriter& str(std::string_view s) {
    put(static_cast<uint32_t>(s.size()));
    append(b_, s.data(), s.size());
    return *this;
  }
  BodyWriter& bytes(const void* p, size_t n) {
    append(b_, p, n);
    return *this;
  }

 private:
  std::vector<uint8_t>& b_;
};

class BodyReader {
 public:
  explicit BodyReader(std::span<const uint8_t> b) : b_(b) {}
  template <class T>
  T get() {
    T v{};
    if (!take(sizeof v)) return v;
    std::memcpy(&v, b_.data() + at_ - sizeof v, sizeof v);
    return v;
  }
  std::string str(size_t max) {
    const auto n = get<uint32_t>();
    if (n > max || !take(n)) {
      ok_ = false;
      return {};
    }
    return std::string(reinterpret_cast<const char*>(b_.data() + at_ - n), n);
  }
  std::span<const uint8_t> rest() {
    auto r = b_.subspan(std::min(at_, b_.size()));
    at_ = b_.size();
    return r;
  }
  bool ok() const { return ok_; }
  bool done() const { return ok_ && at_ == b_.size(); }  // everything read, nothing left over

 private:
  bool take(size_t n) {
    if (!ok_ || b_.size() - at_ < n) return ok_ = false;
    at_ += n;
    return true;
  }
  std::span<const uint8_t> b_;
  size_t at_ = 0;
  bool ok_ = true;
};

// One sender's sealing state for one topic: its session key (fresh salt) and counter.
class Sealer {
 public:
  Sealer(const Key& topic_key, const dds::Guid& self);
  // Seals `plain` into `out` (resized to plain.size() + kOverhead).
  void seal(std::span<const uint8_t> plain, std::span<const uint8_t> ad, std::vector<uint8_t>& out);
  // Seals in place: out[kHeaderBytes, kHeaderBytes + n) holds the plaintext (the caller wrote
  // it there, e.g. a header and a payload without another copy); out must hold n + kOverhead
  // bytes. Returns n + kOverhead, the sealed length.
  size_t seal_in_place(uint8_t* out, size_t n, std::span<const uint8_t> ad);
  uint64_t next_seq() const { return seq_; }

 private:
  Cipher cipher_;
  std::array<uint8_t, kSaltBytes> salt_{};
  Key key_{};
  uint64_t seq_ = 1;
};

// Opening messages of one topic from any sender, with the replay rule.
class Opener {
 public:
  explicit Opener(const Key& topic_key) : topic_key_(topic_key) {}
  // Authenticates and decrypts `sealed` in place. On success `plain` is the plaintext (inside
  // `sealed`) and `seq` the sender's sequence number.
  bool open(std::span<uint8_t> sealed, std::span<const uint8_t> ad, const dds::Guid& sender,
            std::span<const uint8_t>& plain, uint64_t& seq);
  // The replay rule: true (and remembered) when seq is above every seq opened before from
  // `sender` for DDS instance `instance`.
  bool fresh(const dds::Guid& sender, uint64_t instance, uint64_t seq);

 private:
  Key topic_key_;
  std::map<std::array<uint8_t, 33>, Key> keys_;  // (cipher, GUID, salt) -> session key, opened ones
  std::map<std::pair<dds::Guid, uint64_t>, uint64_t> last_seq_;
};

// The AEAD itself, in place (m: n bytes of plaintext/ciphertext, then its 16-byte tag written or
// checked). nonce: 12 bytes (AES-256-GCM) or 24 (XChaCha20-Poly1305). Exposed for the tests that
// pin it to the standard construction.
void aead_seal(Cipher c, uint8_t* m, size_t n, uint8_t* tag, std::span<const uint8_t> ad, const uint8_t* nonce,
               const Key& key);
bool aead_open(Cipher c, uint8_t* m, size_t n, const uint8_t* tag, std::span<const uint8_t> ad, const uint8_t* nonce,
               const Key& key);

// 8 random bytes (a nonce or challenge), never 0.
uint64_t random_u64();

}  // namespace covar::comm::crypto
