#include "comm/crypto.h"

#include <sodium.h>
#if COVAR_HAVE_IPSEC_MB
#include <intel-ipsec-mb.h>
#endif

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

// AES-256-GCM through Intel's Multi-Buffer Crypto for IPsec (libipsec-mb, Debian's
// libipsec-mb-dev): the same construction as libsodium's crypto_aead_aes256gcm (96-bit nonce,
// 128-bit tag), computed by the widest code path the CPU has (VAES + VPCLMULQDQ on AVX-512:
// 11-12 GiB/s on this machine, 4-5x OpenSSL 3.0's EVP and 7x libsodium 1.0.18; docs/protocol.md,
// "Cost of sealing"). Used only where libsodium also reports AES-NI, so AES never
// runs in software (table lookups). One manager and one expanded key per thread: a Sealer seals
// every chunk of a topic under one key, so the key schedule is computed once per key.
#if COVAR_HAVE_IPSEC_MB
struct Gcm {
  IMB_MGR* mgr = alloc_mb_mgr(0);
  IMB_ARCH arch = IMB_ARCH_NONE;
  Key key{};
  bool keyed = false;
  alignas(64) gcm_key_data expanded{};
  gcm_context_data ctx{};
  Gcm() {
    COVAR_ASSERT(mgr != nullptr, "libipsec-mb: alloc_mb_mgr failed");
    init_mb_mgr_auto(mgr, &arch);
    COVAR_ASSERT(imb_get_errno(mgr) == 0, "libipsec-mb: init_mb_mgr_auto failed: {}",
                 imb_get_strerror(imb_get_errno(mgr)));
  }
  ~Gcm() {
    sodium_memzero(&expanded, sizeof expanded);
    sodium_memzero(key.data(), key.size());
    free_mb_mgr(mgr);
  }
  Gcm(const Gcm&) = delete;
  Gcm& operator=(const Gcm&) = delete;
  // The manager with `k` expanded (recomputed only when the key changes).
  IMB_MGR* with(const Key& k) {
    if (!keyed || sodium_memcmp(key.data(), k.data(), k.size()) != 0) {
      IMB_AES256_GCM_PRE(mgr, k.data(), &expanded);
      key = k;
      keyed = true;
    }
    return mgr;
  }
};
Gcm& gcm() {
  thread_local Gcm g;
  return g;
}

void aes_gcm_seal(uint8_t* m, size_t n, uint8_t* tag, std::span<const uint8_t> ad, const uint8_t* nonce,
                  const Key& key) {
  Gcm& g = gcm();
  IMB_MGR* mgr = g.with(key);
  IMB_AES256_GCM_ENC(mgr, &g.expanded, &g.ctx, m, m, n, nonce, ad.data(), ad.size(), tag, kTagBytes);
  COVAR_ASSERT(imb_get_errno(mgr) == 0, "AES-256-GCM encryption failed (libipsec-mb): {}",
               imb_get_strerror(imb_get_errno(mgr)));
}

bool aes_gcm_open(uint8_t* m, size_t n, const uint8_t* tag, std::span<const uint8_t> ad, const uint8_t* nonce,
                  const Key& key) {
  Gcm& g = gcm();
  IMB_MGR* mgr = g.with(key);
  uint8_t computed[kTagBytes];
  IMB_AES256_GCM_DEC(mgr, &g.expanded, &g.ctx, m, m, n, nonce, ad.data(), ad.size(), computed, kTagBytes);
  if (imb_get_errno(mgr) == 0 && sodium_memcmp(computed, tag, kTagBytes) == 0) return true;
  sodium_memzero(m, n);  // what a forged message decrypts to is never seen
  return false;
}
#else
// Built where libipsec-mb does not exist (it is x86-64 only), where libsodium 1.0.18 reports no
// AES either: every message is sealed with XChaCha20-Poly1305.
void aes_gcm_seal(uint8_t*, size_t, uint8_t*, std::span<const uint8_t>, const uint8_t*, const Key&) {
  fail("AES-256-GCM needs covar built with libipsec-mb (x86-64; bash scripts/install-deps.sh)");
}
bool aes_gcm_open(uint8_t*, size_t, const uint8_t*, std::span<const uint8_t>, const uint8_t*, const Key&) {
  return false;
}
#endif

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

bool aes_gcm_available() {
  init();
  return COVAR_HAVE_IPSEC_MB && crypto_aead_aes256gcm_is_available();
}

Cipher preferred_cipher() {
  return aes_gcm_available() ? Cipher::aes256gcm : Cipher::xchacha20poly1305;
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
  if (c == Cipher::aes256gcm && !aes_gcm_available()) {
    static bool logged = false;
    if (!logged)
      spdlog::error(
          "a peer seals with AES-256-GCM, which this process cannot open (no AES-NI, or built without libipsec-mb)");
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
