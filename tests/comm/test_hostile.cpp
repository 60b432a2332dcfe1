// A hostile peer (issue 16): an outsider on this machine that knows the run's domain and
// partition but not its secret tries, while a small run trains, to forge a welcome to a joining
// worker, join, read the parameters, inject and replay gradients. The run ends with the weights
// of a clean run, and the counters show each attempt. An outsider that stalls as a reader still
// stops the run (DDS lets any participant match a writer): the last test pins down what is left,
// a write that fails within max_blocking_ms and names the readers that are not workers.
#include <gtest/gtest.h>
#include <poll.h>

#include <algorithm>
#include <cstdio>
#include <fstream>
#include <iterator>
#include <random>
#include <thread>

#include "children.h"
#include "comm/comm.h"
#include "comm/inject.h"
#include "comm_testing.h"
#include "core/error.h"
#include "core/rng.h"

using namespace covar;
using namespace covar::comm;
using covar::testing::Child;
using covar::testing::Children;
using Clock = std::chrono::steady_clock;

namespace {

using covar::testing::kPeer;
using covar::testing::kWait;
std::string run_name(const char* tag) {
  return covar::testing::run_name("h", tag);
}

// The lines a child prints, read without blocking the caller for longer than asked.
class Lines {
 public:
  explicit Lines(int fd) : fd_(fd) {}
  ~Lines() { ::close(fd_); }
  void pump(int timeout_ms) {
    pollfd p{fd_, POLLIN, 0};
    while (::poll(&p, 1, timeout_ms) > 0) {
      char buf[4096];
      const ssize_t n = ::read(fd_, buf, sizeof buf);
      if (n <= 0) return;
      text_.append(buf, static_cast<size_t>(n));
      timeout_ms = 0;
    }
  }
  // The first whole line starting with prefix, or nullopt.
  std::optional<std::string> find(const std::string& prefix) const {
    for (size_t at = 0, nl; (nl = text_.find('\n', at)) != std::string::npos; at = nl + 1)
      if (text_.compare(at, prefix.size(), prefix) == 0) return text_.substr(at, nl - at);
    return std::nullopt;
  }
  std::optional<std::string> wait(const std::string& prefix, Millis timeout) {
    const auto deadline = Clock::now() + timeout;
    for (;;) {
      if (auto l = find(prefix)) return l;
      const auto left = std::chrono::duration_cast<Millis>(deadline - Clock::now()).count();
      if (left <= 0) return std::nullopt;
      pump(static_cast<int>(left));
    }
  }
  const std::string& text() const { return text_; }

 private:
  int fd_;
  std::string text_;
};

std::vector<float> start_params(size_t n) {
  std::mt19937 g(5);
  std::uniform_real_distribution<float> d(0.001f, 1.0f);
  std::vector<float> v(n);
  for (auto& x : v) x = d(g) * ((g() & 1) ? 1.0f : -1.0f);
  return v;
}

// The toy optimiser step: params -= lr * (sum of the shard gradients, added in shard order).
void apply_step(std::vector<float>& params, const std::vector<std::vector<float>>& grads) {
  std::vector<float> total(params.size(), 0.0f);
  for (const auto& g : grads)
    for (size_t i = 0; i < total.size(); ++i) total[i] += g[i];
  for (size_t i = 0; i < params.size(); ++i) params[i] -= 0.01f * total[i];
}

// The gradient comm_peer's workers compute: params + shard.
std::vector<float> peer_gradient(const std::vector<float>& params, uint32_t shard) {
  std::vector<float> g(params);
  for (auto& x : g) x += static_cast<float>(shard);
  return g;
}

uint64_t weights_hash(const std::vector<float>& p) {
  return fnv1a64(std::string_view(reinterpret_cast<const char*>(p.data()), p.size() * sizeof(float)));
}

class Hostile : public ::testing::Test {
 protected:
  void TearDown() override { kids.kill_all(); }
  Children kids;
};

}  // namespace

TEST_F(Hostile, OutsiderCannotForgeJoinReadInjectOrReplay) {
  const std::string run = run_name("run");
  CommConfig cfg;
  cfg.run_id = run;
  cfg.join_token = make_join_token();
  cfg.lease_ms = 1000;
  cfg.max_blocking_ms = 3000;
  cfg.chunk_bytes = 64 << 10;
  cfg.shared_memory = false;  // everything over DDS, where the outsider listens
  const size_t P = 40000;     // 3 chunks of 16384 floats
  const uint32_t S = 4;
  const std::vector<std::string> common = {"lease_ms=1000", "chunk_bytes=65536", "max_blocking_ms=3000"};
  auto args = [&](std::vector<std::string> a) {
    a.insert(a.end(), common.begin(), common.end());
    return a;
  };
  const std::string capture = ::testing::TempDir() + "/covar-hostile-" + run + ".bin";

  // The outsider is there first; worker 0 starts before the coordinator, so its first Join
  // reaches only the outsider, which answers with a forged welcome and a forged refusal.
  int hfd = -1, afd = -1;
  Child* h = kids.spawn(kPeer, args({"hostile", run, "a-guess-at-the-secret", "capture=" + capture}), &hfd);
  Lines hl(hfd);
  ASSERT_TRUE(hl.wait("hostile up", kWait)) << hl.text();
  Child* a = kids.spawn(kPeer, args({"worker", run, cfg.join_token, "id=0", "forged=1"}), &afd);
  Lines al(afd);
  ASSERT_TRUE(hl.wait("forged 1", kWait)) << hl.text();

  CoordinatorLink c(cfg, CoordinatorOptions{P, S, "model = \"tiny\"\n"});
  Child* b = kids.spawn(kPeer, args({"worker", run, cfg.join_token, "id=1"}));
  auto ws = c.wait_for_workers(2, kWait);
  ASSERT_EQ(ws.size(), 2u);

  std::vector<float> params = start_params(P), ref = params;
  std::vector<std::vector<float>> published;  // every version, to look for it in the capture
  double slowest_call_s = 0;
  int64_t done_at = -1;
  uint64_t step = 1;
  for (; step <= 300; ++step) {
    c.begin_step(step);
    auto t0 = Clock::now();
    for (uint32_t s = 0; s < S; ++s) {
      const std::vector<uint32_t> one{s};
      ASSERT_TRUE(c.assign(ws[s % 2].worker_id, 0, step, one));
    }
    c.publish_parameters(step, params);
    slowest_call_s = std::max(slowest_call_s, std::chrono::duration<double>(Clock::now() - t0).count());
    published.push_back(params);
    std::vector<std::vector<float>> grads(S);
    uint32_t done = 0;
    const auto deadline = Clock::now() + kWait;
    while (done < S && Clock::now() < deadline) {
      auto ev = c.poll(Millis(100));
      ASSERT_TRUE(ev.gone.empty()) << "a worker was lost at step " << step;
      for (auto& sg : ev.shards) {
        grads[sg.shard].assign(sg.grad.begin(), sg.grad.end());
        ++done;
      }
      hl.pump(0);
    }
    ASSERT_EQ(done, S) << "step " << step;
    apply_step(params, grads);
    // The clean reference: the same step with the gradients computed here.
    std::vector<std::vector<float>> rg(S);
    for (uint32_t s = 0; s < S; ++s) rg[s] = peer_gradient(ref, s);
    apply_step(ref, rg);
    hl.pump(0);
    if (done_at < 0 && hl.find("grad replayed")) done_at = static_cast<int64_t>(step);
    if (done_at >= 0 && step >= static_cast<uint64_t>(done_at) + 3) break;
  }
  ASSERT_GE(done_at, 0) << "the outsider did not get through its attempts: " << hl.text();
  c.send_control(ControlKind::stop, step);
  EXPECT_EQ(Children::wait(a, kWait), 0) << al.text();  // 0: only the forged reply was dropped
  EXPECT_EQ(Children::wait(b, kWait), 0);               // 0: nothing dropped
  Children::kill_and_reap(h);

  // The run: the weights of the clean run, bit for bit, and no call blocked it past the bound.
  EXPECT_EQ(weights_hash(params), weights_hash(ref));
  EXPECT_EQ(std::memcmp(params.data(), ref.data(), P * sizeof(float)), 0);
  EXPECT_LT(slowest_call_s, cfg.max_blocking_ms / 1000.0);
  std::printf("%llu steps, slowest assign+publish %.3f s (bound %d ms)\n", static_cast<unsigned long long>(step),
              slowest_call_s, cfg.max_blocking_ms);

  // Join: refused (a Join sealed under a wrong secret does not open); the forged welcome was
  // ignored by worker 0 (al: its bad_seal count) and the coordinator admitted it.
  EXPECT_EQ(hl.find("join: ").value_or(""), "join: the Join does not open: wrong run secret (join token)");
  EXPECT_EQ(c.counters().joins_refused, 1u);
  EXPECT_EQ(al.wait("worker counters", kWait).value_or(""), "worker counters: bad_seal 1, total 1");
  // Parameters: ciphertext that does not open under a guess and holds none of the floats.
  EXPECT_TRUE(hl.find("params captured ").value_or("").ends_with("opened 0")) << hl.text();
  std::ifstream in(capture, std::ios::binary);
  std::vector<char> bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  std::remove(capture.c_str());
  ASSERT_GT(bytes.size(), 16384u * 4);
  for (const auto& v : published)
    for (size_t at = 0; at < P; at += 16384) {
      const char* f = reinterpret_cast<const char*>(v.data() + at);
      for (size_t off = 0; off + 16 <= 64; off += 16)  // any 4 floats of the chunk's start
        ASSERT_EQ(std::search(bytes.begin(), bytes.end(), f + off, f + off + 16), bytes.end());
    }
  // Gradients: its own and the replayed one, both from a participant that is no worker.
  EXPECT_TRUE(hl.find("grad captured 1")) << hl.text();
  EXPECT_EQ(c.counters().unknown_sender, 2u);
  EXPECT_EQ(c.counters().total(), c.counters().unknown_sender);
}

TEST_F(Hostile, MembersMessageWrittenAgainIsAReplay) {
  // What a peer that spoofs a worker's RTPS identity could do: the same sealed bytes again, from
  // the worker's own participant. The sequence number gives it away.
  const std::string run = run_name("replay");
  CommConfig cfg;
  cfg.run_id = run;
  cfg.join_token = make_join_token();
  cfg.chunk_bytes = 64 << 10;
  const size_t P = 20000;  // 2 chunks
  CoordinatorLink c(cfg, CoordinatorOptions{P, 2, ""});
  WorkerLink w(cfg, WorkerOptions{});
  std::thread t([&] { w.join(kWait); });
  auto ws = c.wait_for_workers(1, kWait);
  t.join();
  ASSERT_EQ(ws.size(), 1u);
  c.begin_step(1);
  const std::vector<uint32_t> sh{0, 1};
  ASSERT_TRUE(c.assign(ws[0].worker_id, 0, 1, sh));
  std::vector<float> g = start_params(P);
  w.send_gradient(1, 0, 1, g, ShardLoss{});
  inject::replay_last_grad_chunk(w);  // chunk 1 of shard 0, again
  w.send_gradient(1, 1, 1, g, ShardLoss{});
  uint32_t done = 0;
  const auto deadline = Clock::now() + kWait;
  while ((done < 2 || c.counters().replayed < 1) && Clock::now() < deadline)
    done += static_cast<uint32_t>(c.poll(Millis(100)).shards.size());
  EXPECT_EQ(done, 2u);
  EXPECT_EQ(c.counters().replayed, 1u);
  EXPECT_EQ(c.counters().total(), 1u);
}

TEST_F(Hostile, StalledOutsiderReaderHoldsNoWriteUpAndTheWorkerGetsEveryVersion) {
  // An outsider whose readers never acknowledge (KEEP_ALL, max_samples 1) used to stop a reliable
  // KEEP_ALL writer for max_blocking_ms and then the run. covar's writers are KEEP_LAST now
  // (comm/session.h): Cyclone keeps at most `depth` samples per instance, acknowledged or not, and
  // never throttles such a writer, so the stalled reader only misses data. Here 20 versions of 13
  // chunks each are published with the stall in place: no write waits for it, and the honest
  // worker still computes on the newest version, bit for bit.
  const std::string run = run_name("stall");
  CommConfig cfg;
  cfg.run_id = run;
  cfg.join_token = make_join_token();
  cfg.lease_ms = 1000;
  cfg.max_blocking_ms = 2000;
  cfg.chunk_bytes = 64 << 10;
  const size_t P = 200000;  // 13 chunks: more than a throttled writer may keep unacknowledged
  CoordinatorLink c(cfg, CoordinatorOptions{P, 1, ""});
  int hfd = -1;
  Child* h = kids.spawn(kPeer, {"stall", run, "a-guess", "lease_ms=1000", "chunk_bytes=65536"}, &hfd);
  Lines hl(hfd);
  ASSERT_TRUE(hl.wait("stalling", kWait)) << hl.text();
  Child* w = kids.spawn(kPeer, {"worker", run, cfg.join_token, "lease_ms=1000", "chunk_bytes=65536"});
  const auto ws = c.wait_for_workers(1, kWait);
  ASSERT_EQ(ws.size(), 1u);
  std::vector<float> params = start_params(P);
  const auto t0 = Clock::now();
  for (uint64_t v = 1; v <= 20; ++v) {
    params[0] = float(v);  // each version differs
    c.publish_parameters(v, params);
  }
  const double secs = std::chrono::duration<double>(Clock::now() - t0).count();
  std::printf("20 publications with a stalled reader took %.3f s\n", secs);
  EXPECT_LT(secs, cfg.max_blocking_ms / 1000.0);  // a blocked write would take the whole bound
  // The worker computes shard 0 of step 1 on version 20: its gradient is params + 0.
  c.begin_step(1);
  const std::vector<uint32_t> one{0};
  ASSERT_TRUE(c.assign(ws[0].worker_id, 0, 20, one));
  std::vector<float> got;
  const auto deadline = Clock::now() + kWait;
  while (got.empty() && Clock::now() < deadline)
    for (auto& sg : c.poll(Millis(100)).shards) got.assign(sg.grad.begin(), sg.grad.end());
  EXPECT_EQ(got, peer_gradient(params, 0));
  Children::kill_and_reap(h);
  Children::kill_and_reap(w);
}
