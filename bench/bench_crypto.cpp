// AEAD throughput of the run traffic's sealing (comm/crypto.h): seal and open of one bulk chunk
// (the default 1 MiB, and 64 KiB) with each cipher, through covar's Sealer/Opener (associated
// data, in-place encryption) and libsodium directly. Bytes/s is the figure docs/protocol.md
// quotes ("Cost").
#include <benchmark/benchmark.h>
#include <sodium.h>

#include <vector>

#include "comm/crypto.h"

using namespace covar::comm;

namespace {

dds::Guid some_guid() {
  dds::Guid g;
  for (size_t i = 0; i < g.v.size(); ++i) g.v[i] = static_cast<uint8_t>(i + 1);
  return g;
}

void BM_Seal(benchmark::State& st) {
  const size_t n = static_cast<size_t>(st.range(0));
  const crypto::RunKeys keys = crypto::derive_run_keys("bench", "0123456789abcdef0123456789abcdef");
  crypto::Sealer sealer(keys[crypto::Topic::params], some_guid());
  std::vector<uint8_t> buf(n + crypto::kOverhead, 7);
  const auto ad = crypto::Ad(crypto::Topic::params).str("bench").u32(0);
  for (auto _ : st) benchmark::DoNotOptimize(sealer.seal_in_place(buf.data(), n, ad.bytes()));
  st.SetBytesProcessed(int64_t(st.iterations()) * int64_t(n));
  st.SetLabel(crypto::cipher_name(crypto::preferred_cipher()));
}

void BM_Open(benchmark::State& st) {
  const size_t n = static_cast<size_t>(st.range(0));
  const crypto::RunKeys keys = crypto::derive_run_keys("bench", "0123456789abcdef0123456789abcdef");
  crypto::Sealer sealer(keys[crypto::Topic::params], some_guid());
  crypto::Opener opener(keys[crypto::Topic::params]);
  std::vector<uint8_t> plain(n, 7), sealed, work;
  const auto ad = crypto::Ad(crypto::Topic::params).str("bench").u32(0);
  sealer.seal(plain, ad.bytes(), sealed);
  work = sealed;
  for (auto _ : st) {
    st.PauseTiming();
    std::memcpy(work.data(), sealed.data(), sealed.size());  // opened in place: restore it
    st.ResumeTiming();
    std::span<const uint8_t> out;
    uint64_t seq = 0;
    if (!opener.open(work, ad.bytes(), some_guid(), out, seq)) st.SkipWithError("did not open");
  }
  st.SetBytesProcessed(int64_t(st.iterations()) * int64_t(n));
  st.SetLabel(crypto::cipher_name(crypto::preferred_cipher()));
}

// libsodium alone, per cipher (XChaCha20-Poly1305 is what a CPU without AES-NI gets).
template <bool kAes>
void BM_Sodium(benchmark::State& st) {
  crypto::init();
  if (kAes && !crypto_aead_aes256gcm_is_available()) {
    st.SkipWithError("no AES-NI");
    return;
  }
  const size_t n = static_cast<size_t>(st.range(0));
  std::vector<uint8_t> m(n, 7), tag(16), key(32, 1), nonce(24, 2);
  for (auto _ : st) {
    if (kAes)
      crypto_aead_aes256gcm_encrypt_detached(m.data(), tag.data(), nullptr, m.data(), n, nullptr, 0, nullptr,
                                             nonce.data(), key.data());
    else
      crypto_aead_xchacha20poly1305_ietf_encrypt_detached(m.data(), tag.data(), nullptr, m.data(), n, nullptr, 0,
                                                          nullptr, nonce.data(), key.data());
    benchmark::ClobberMemory();
  }
  st.SetBytesProcessed(int64_t(st.iterations()) * int64_t(n));
}

}  // namespace

BENCHMARK(BM_Seal)->Arg(1 << 20)->Arg(64 << 10);
BENCHMARK(BM_Open)->Arg(1 << 20)->Arg(64 << 10);
BENCHMARK_TEMPLATE(BM_Sodium, true)->Name("BM_Sodium_AES256GCM")->Arg(1 << 20);
BENCHMARK_TEMPLATE(BM_Sodium, false)->Name("BM_Sodium_XChaCha20Poly1305")->Arg(1 << 20);
BENCHMARK_MAIN();
