// The sealing of run traffic (comm/crypto.h): AES-256-GCM as computed through libipsec-mb is the
// standard construction (libsodium's crypto_aead_aes256gcm opens it and vice versa); a sealed
// message opens only with the right secret, run, associated data and sender; the replay rule.
#include <gtest/gtest.h>
#include <sodium.h>

#include <random>

#include "comm/crypto.h"

using namespace covar::comm;

namespace {
std::vector<uint8_t> random_bytes(size_t n, uint32_t seed) {
  std::mt19937 g(seed);
  std::vector<uint8_t> v(n);
  for (auto& b : v) b = static_cast<uint8_t>(g());
  return v;
}
dds::Guid guid(uint8_t x) {
  dds::Guid g;
  g.v.fill(x);
  return g;
}
}  // namespace

TEST(Crypto, AesGcmIsTheStandardConstructionBothWays) {
  crypto::init();
  if (!crypto::aes_gcm_available()) GTEST_SKIP() << "no AES-NI or no libipsec-mb: XChaCha20-Poly1305 only";
  // Lengths around the 16-byte block and the 64- and 256-byte strides of the VAES code paths, and
  // associated data of 25 + 12 bytes (the header and a message's clear fields) and longer.
  const std::vector<size_t> lengths = {0, 1, 15, 16, 17, 63, 64, 65, 255, 256, 257, 1000, 4099, (1u << 20) + 5};
  for (size_t i = 0; i < lengths.size(); ++i) {
    const size_t n = lengths[i];
    crypto::Key key;
    auto kb = random_bytes(32, 1 + i % 3);  // the key changes, or stays, from one length to the next
    std::copy(kb.begin(), kb.end(), key.begin());
    const auto nonce = random_bytes(12, 2), ad = random_bytes(i % 2 ? 37 : 300, 3), plain = random_bytes(n, 4);
    // ours (libipsec-mb) vs libsodium on the same inputs: same ciphertext and tag
    std::vector<uint8_t> ours = plain, theirs(n), tag(16), their_tag(16);
    crypto::aead_seal(crypto::Cipher::aes256gcm, ours.data(), n, tag.data(), ad, nonce.data(), key);
    // libsodium's buffers are declared non-null, also when empty (UBSan): a byte stands in.
    uint8_t none[1] = {0};
    auto buf = [&](std::vector<uint8_t>& v) { return v.empty() ? none : v.data(); };
    crypto_aead_aes256gcm_encrypt_detached(buf(theirs), their_tag.data(), nullptr, n ? plain.data() : none, n,
                                           ad.data(), ad.size(), nullptr, nonce.data(), key.data());
    EXPECT_EQ(ours, theirs) << n;
    EXPECT_EQ(tag, their_tag) << n;
    // libsodium opens ours; we open libsodium's
    std::vector<uint8_t> back(n);
    EXPECT_EQ(crypto_aead_aes256gcm_decrypt_detached(buf(back), nullptr, buf(ours), n, tag.data(), ad.data(), ad.size(),
                                                     nonce.data(), key.data()),
              0);
    EXPECT_EQ(back, plain);
    EXPECT_TRUE(
        crypto::aead_open(crypto::Cipher::aes256gcm, theirs.data(), n, their_tag.data(), ad, nonce.data(), key));
    EXPECT_EQ(theirs, plain);
    // a flipped bit anywhere fails
    std::vector<uint8_t> bad = ours;
    if (n > 0)
      bad[n / 2] ^= 1;
    else
      tag[0] ^= 1;
    EXPECT_FALSE(crypto::aead_open(crypto::Cipher::aes256gcm, bad.data(), n, tag.data(), ad, nonce.data(), key));
    // and what it decrypted to is not left behind
    EXPECT_EQ(std::count(bad.begin(), bad.end(), uint8_t{0}), static_cast<std::ptrdiff_t>(n)) << n;
  }
}

TEST(Crypto, OpensOnlyForTheRightSecretRunAssociatedDataAndSender) {
  const auto keys = crypto::derive_run_keys("run-a", "secret-1");
  const auto plain = random_bytes(5000, 9);
  const auto ad = crypto::Ad(crypto::Topic::grad).str("run-a").u32(3).u32(1);
  crypto::Sealer sealer(keys[crypto::Topic::grad], guid(7));
  std::vector<uint8_t> sealed;
  sealer.seal(plain, ad.bytes(), sealed);
  ASSERT_EQ(sealed.size(), plain.size() + crypto::kOverhead);
  // The plaintext is nowhere in the sealed bytes.
  EXPECT_EQ(std::search(sealed.begin(), sealed.end(), plain.begin(), plain.begin() + 16), sealed.end());
  auto try_open = [&](const crypto::RunKeys& k, crypto::Topic t, const crypto::Ad& a, const dds::Guid& from) {
    crypto::Opener o(k[t]);
    std::vector<uint8_t> copy = sealed;
    std::span<const uint8_t> out;
    uint64_t seq = 0;
    const bool ok = o.open(copy, a.bytes(), from, out, seq);
    return ok && std::equal(out.begin(), out.end(), plain.begin(), plain.end()) && seq == 1;
  };
  EXPECT_TRUE(try_open(keys, crypto::Topic::grad, ad, guid(7)));
  EXPECT_FALSE(try_open(crypto::derive_run_keys("run-a", "secret-2"), crypto::Topic::grad, ad, guid(7)));
  EXPECT_FALSE(try_open(crypto::derive_run_keys("run-b", "secret-1"), crypto::Topic::grad, ad, guid(7)));
  EXPECT_FALSE(try_open(keys, crypto::Topic::params, ad, guid(7)));  // another topic's key
  EXPECT_FALSE(
      try_open(keys, crypto::Topic::grad, crypto::Ad(crypto::Topic::grad).str("run-a").u32(3).u32(2), guid(7)));
  EXPECT_FALSE(try_open(keys, crypto::Topic::grad, ad, guid(8)));  // written again by another
  // Two sealers of one sender never share a key (fresh salt): same seq, different bytes.
  crypto::Sealer again(keys[crypto::Topic::grad], guid(7));
  std::vector<uint8_t> other;
  again.seal(plain, ad.bytes(), other);
  EXPECT_NE(other, sealed);
}

TEST(Crypto, ReplayRuleIsPerSenderAndInstance) {
  crypto::Opener o(crypto::derive_run_keys("r", "s")[crypto::Topic::params]);
  EXPECT_TRUE(o.fresh(guid(1), 0, 1));
  EXPECT_TRUE(o.fresh(guid(1), 0, 5));
  EXPECT_FALSE(o.fresh(guid(1), 0, 5));
  EXPECT_FALSE(o.fresh(guid(1), 0, 4));
  EXPECT_TRUE(o.fresh(guid(1), 1, 2));  // another instance: its own order
  EXPECT_TRUE(o.fresh(guid(2), 0, 1));  // another sender
}
