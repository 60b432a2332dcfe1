#include "comm/crypto.h"

#include <sodium.h>

#include "core/error.h"
#include "core/log.h"

namespace covar::comm::crypto {

namespace {
constexpr char kKdfContext[crypto_kdf_CONTEXTBYTES + 1] = "covarrun";

void nonce_for(Cipher c, uint64_t seq, uint8_t* nonce) {
  const size_t n = c == Cipher::aes256gcm ? crypto_aead_aes256gcm_NPUBBYTES
                                          : crypto_aead_xchacha20poly1305_ietf_NPUBBYTES;
  std::memset(nonce, 0, n);
  std::memcpy(nonce, &seq, 8);
}

Key session_key(const Key& topic_key, Cipher c, const uint8_t* guid, const uint8_t* salt) {
  uint8_t msg[1 + 16 + kSaltBytes];
  msg[0] = static_cast<uint8_t>(c);
  std::memcpy(msg + 1, guid, 16);
  std::memcpy(msg + 17, salt, kSaltBytes);
  Key k;
  crypto_generichash(k.data(), k.size(), msg, sizeof msg, topic_key.data(), topic_key.size());
  return k;
}
}  // namespace

void init() {
  static const bool ok = sodium_init() >= 0;
  if (!ok) fail("libsodium could not be initialised (sodium_init)");
}

Cipher preferred_cipher() {
  init();
  return crypto_aead_aes256gcm_is_available() ? Cipher::aes256gcm : Cipher::xchacha20poly1305;
}

const char* cipher_name(Cipher c) {
  return c == Cipher::aes256gcm ? "AES-256-GCM" : "XChaCha20-Poly1305";
}

RunKeys derive_run_keys(std::string_view run_id, std::string_view secret) {
  init();
  std::vector<uint8_t> m;
  BodyWriter w(m);
  w.bytes("covar-run-secret-v3", 19).str(run_id).str(secret);
  uint8_t master[crypto_kdf_KEYBYTES];
  crypto_generichash(master, sizeof master, m.data(), m.size(), nullptr, 0);
  RunKeys k;
  for (uint8_t t = static_cast<uint8_t>(Topic::join); t <= static_cast<uint8_t>(Topic::control); ++t)
    crypto_kdf_derive_from_key(k.topic[t].data(), k.topic[t].size(), t, kKdfContext, master);
  sodium_memzero(master, sizeof master);
  sodium_memzero(m.data(), m.size());
  return k;
}

Sealer::Sealer(const Key& topic_key, const dds::Guid& self) : cipher_(preferred_cipher()) {
  randombytes_buf(salt_.data(), salt_.size());
  key_ = session_key(topic_key, cipher_, self.v.data(), salt_.data());
}

void Sealer::seal(std::span<const uint8_t> plain, std::span<const uint8_t> ad,
                  std::vector<uint8_t>& out) {
  out.resize(plain.size() + kOverhead);
  if (!plain.empty()) std::memcpy(out.data() + kHeaderBytes, plain.data(), plain.size());
  seal_in_place(out.data(), plain.size(), ad);
}

size_t Sealer::seal_in_place(uint8_t* out, size_t n, std::span<const uint8_t> ad) {
  COVAR_ASSERT(seq_ != 0, "sealing counter wrapped");
  uint8_t* h = out;
  h[0] = static_cast<uint8_t>(cipher_);
  std::memcpy(h + 1, salt_.data(), kSaltBytes);
  std::memcpy(h + 1 + kSaltBytes, &seq_, 8);
  // AD = the blob's header, then the message's clear fields.
  thread_local std::vector<uint8_t> full;
  full.assign(h, h + kHeaderBytes);
  full.insert(full.end(), ad.begin(), ad.end());
  uint8_t nonce[crypto_aead_xchacha20poly1305_ietf_NPUBBYTES];
  nonce_for(cipher_, seq_, nonce);
  uint8_t* m = h + kHeaderBytes;
  uint8_t* tag = m + n;
  if (cipher_ == Cipher::aes256gcm)
    crypto_aead_aes256gcm_encrypt_detached(m, tag, nullptr, m, n, full.data(), full.size(), nullptr,
                                           nonce, key_.data());
  else
    crypto_aead_xchacha20poly1305_ietf_encrypt_detached(m, tag, nullptr, m, n, full.data(),
                                                        full.size(), nullptr, nonce, key_.data());
  ++seq_;
  return n + kOverhead;
}

bool Opener::open(std::span<uint8_t> sealed, std::span<const uint8_t> ad, const dds::Guid& sender,
                  std::span<const uint8_t>& plain, uint64_t& seq) {
  if (sealed.size() < kOverhead || sender.empty()) return false;
  uint8_t* h = sealed.data();
  const auto c = static_cast<Cipher>(h[0]);
  if (c != Cipher::aes256gcm && c != Cipher::xchacha20poly1305) return false;
  if (c == Cipher::aes256gcm && !crypto_aead_aes256gcm_is_available()) {
    static bool logged = false;
    if (!logged)
      spdlog::error("a peer seals with AES-256-GCM, which this CPU cannot open (no AES-NI)");
    logged = true;
    return false;
  }
  std::array<uint8_t, 33> id;
  id[0] = h[0];
  std::memcpy(id.data() + 1, sender.v.data(), 16);
  std::memcpy(id.data() + 17, h + 1, kSaltBytes);
  auto known = keys_.find(id);
  const Key k = known != keys_.end() ? known->second
                                     : session_key(topic_key_, c, sender.v.data(), h + 1);
  std::memcpy(&seq, h + 1 + kSaltBytes, 8);
  thread_local std::vector<uint8_t> full;
  full.assign(h, h + kHeaderBytes);
  full.insert(full.end(), ad.begin(), ad.end());
  uint8_t nonce[crypto_aead_xchacha20poly1305_ietf_NPUBBYTES];
  nonce_for(c, seq, nonce);
  const size_t n = sealed.size() - kOverhead;
  uint8_t* m = h + kHeaderBytes;
  const uint8_t* tag = m + n;
  const int rc =
      c == Cipher::aes256gcm
          ? crypto_aead_aes256gcm_decrypt_detached(m, nullptr, m, n, tag, full.data(), full.size(),
                                                   nonce, k.data())
          : crypto_aead_xchacha20poly1305_ietf_decrypt_detached(m, nullptr, m, n, tag, full.data(),
                                                                full.size(), nonce, k.data());
  if (rc != 0) return false;
  if (known == keys_.end()) {
    if (keys_.size() >= 4096) keys_.clear();  // only members' keys get here; bounded anyway
    keys_.emplace(id, k);
  }
  plain = std::span<const uint8_t>(m, n);
  return true;
}

bool Opener::fresh(const dds::Guid& sender, uint64_t instance, uint64_t seq) {
  uint64_t& last = last_seq_[{sender, instance}];
  if (seq <= last) return false;
  last = seq;
  return true;
}

bool equal(std::span<const uint8_t> a, std::span<const uint8_t> b) {
  return a.size() == b.size() && sodium_memcmp(a.data(), b.data(), a.size()) == 0;
}

uint64_t random_u64() {
  init();
  uint64_t v = 0;
  while (v == 0) randombytes_buf(&v, sizeof v);
  return v;
}

}  // namespace covar::comm::crypto
