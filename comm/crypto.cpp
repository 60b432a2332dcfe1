#include "comm/crypto.h"

#include <openssl/evp.h>
#include <sodium.h>

#include "core/error.h"
#include "core/log.h"

namespace covar::comm::crypto {

namespace {
constexpr char kKdfContext[crypto_kdf_CONTEXTBYTES + 1] = "covarrun";

void nonce_for(Cipher c, uint64_t seq, uint8_t* nonce) {
  const size_t n =
      c == Cipher::aes256gcm ? crypto_aead_aes256gcm_NPUBBYTES : crypto_aead_xchacha20poly1305_ietf_NPUBBYTES;
  std::memset(nonce, 0, n);
  std::memcpy(nonce, &seq, 8);
}

// AES-256-GCM through OpenSSL's EVP: the same construction as libsodium's
// crypto_aead_aes256gcm (96-bit nonce, 128-bit tag), but with the VAES/VPCLMULQDQ code paths
// libsodium 1.0.18 lacks: 2-3x the throughput on this machine (docs/protocol.md, "Cost"). Used only
// where libsodium also reports AES-NI, so AES never runs in software (table lookups).
struct EvpCtx {
  EVP_CIPHER_CTX* c = EVP_CIPHER_CTX_new();
  ~EvpCtx() { EVP_CIPHER_CTX_free(c); }
};
EVP_CIPHER_CTX* evp() {
  thread_local EvpCtx ctx;
  COVAR_ASSERT(ctx.c, "EVP_CIPHER_CTX_new failed");
  return ctx.c;
}

void aes_gcm_seal(uint8_t* m, size_t n, uint8_t* tag, std::span<const uint8_t> ad, const uint8_t* nonce,
                  const Key& key) {
  EVP_CIPHER_CTX* c = evp();
  int len = 0;
  bool ok = EVP_EncryptInit_ex(c, EVP_aes_256_gcm(), nullptr, key.data(), nonce) == 1 &&
            EVP_EncryptUpdate(c, nullptr, &len, ad.data(), static_cast<int>(ad.size())) == 1 &&
            (n == 0 || EVP_EncryptUpdate(c, m, &len, m, static_cast<int>(n)) == 1) &&
            EVP_EncryptFinal_ex(c, m + n, &len) == 1 && EVP_CIPHER_CTX_ctrl(c, EVP_CTRL_GCM_GET_TAG, 16, tag) == 1;
  COVAR_ASSERT(ok, "AES-256-GCM encryption failed (OpenSSL)");
}

bool aes_gcm_open(uint8_t* m, size_t n, const uint8_t* tag, std::span<const uint8_t> ad, const uint8_t* nonce,
                  const Key& key) {
  EVP_CIPHER_CTX* c = evp();
  int len = 0;
  return EVP_DecryptInit_ex(c, EVP_aes_256_gcm(), nullptr, key.data(), nonce) == 1 &&
         EVP_DecryptUpdate(c, nullptr, &len, ad.data(), static_cast<int>(ad.size())) == 1 &&
         (n == 0 || EVP_DecryptUpdate(c, m, &len, m, static_cast<int>(n)) == 1) &&
         EVP_CIPHER_CTX_ctrl(c, EVP_CTRL_GCM_SET_TAG, 16, const_cast<uint8_t*>(tag)) == 1 &&
         EVP_DecryptFinal_ex(c, m + n, &len) == 1;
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
  for (uint8_t t = static_cast<uint8_t>(Topic::join); t <= static_cast<uint8_t>(Topic::fold); ++t)
    crypto_kdf_derive_from_key(k.topic[t].data(), k.topic[t].size(), t, kKdfContext, master);
  sodium_memzero(master, sizeof master);
  sodium_memzero(m.data(), m.size());
  return k;
}

Sealer::Sealer(const Key& topic_key, const dds::Guid& self) : cipher_(preferred_cipher()) {
  randombytes_buf(salt_.data(), salt_.size());
  key_ = session_key(topic_key, cipher_, self.v.data(), salt_.data());
}

void Sealer::seal(std::span<const uint8_t> plain, std::span<const uint8_t> ad, std::vector<uint8_t>& out) {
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
  aead_seal(cipher_, m, n, tag, full, nonce, key_);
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
    if (!logged) spdlog::error("a peer seals with AES-256-GCM, which this CPU cannot open (no AES-NI)");
    logged = true;
    return false;
  }
  std::array<uint8_t, 33> id;
  id[0] = h[0];
  std::memcpy(id.data() + 1, sender.v.data(), 16);
  std::memcpy(id.data() + 17, h + 1, kSaltBytes);
  auto known = keys_.find(id);
  const Key k = known != keys_.end() ? known->second : session_key(topic_key_, c, sender.v.data(), h + 1);
  std::memcpy(&seq, h + 1 + kSaltBytes, 8);
  thread_local std::vector<uint8_t> full;
  full.assign(h, h + kHeaderBytes);
  full.insert(full.end(), ad.begin(), ad.end());
  uint8_t nonce[crypto_aead_xchacha20poly1305_ietf_NPUBBYTES];
  nonce_for(c, seq, nonce);
  const size_t n = sealed.size() - kOverhead;
  uint8_t* m = h + kHeaderBytes;
  const uint8_t* tag = m + n;
  if (!aead_open(c, m, n, tag, full, nonce, k)) return false;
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

void aead_seal(Cipher c, uint8_t* m, size_t n, uint8_t* tag, std::span<const uint8_t> ad, const uint8_t* nonce,
               const Key& key) {
  if (c == Cipher::aes256gcm)
    aes_gcm_seal(m, n, tag, ad, nonce, key);
  else
    crypto_aead_xchacha20poly1305_ietf_encrypt_detached(m, tag, nullptr, m, n, ad.data(), ad.size(), nullptr, nonce,
                                                        key.data());
}

bool aead_open(Cipher c, uint8_t* m, size_t n, const uint8_t* tag, std::span<const uint8_t> ad, const uint8_t* nonce,
               const Key& key) {
  if (c == Cipher::aes256gcm) return aes_gcm_open(m, n, tag, ad, nonce, key);
  return crypto_aead_xchacha20poly1305_ietf_decrypt_detached(m, nullptr, m, n, tag, ad.data(), ad.size(), nonce,
                                                             key.data()) == 0;
}

uint64_t random_u64() {
  init();
  uint64_t v = 0;
  while (v == 0) randombytes_buf(&v, sizeof v);
  return v;
}

}  // namespace covar::comm::crypto
