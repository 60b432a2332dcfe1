// The transport: join, parameters and gradients across processes, dropped messages, liveliness,
// isolation of concurrent runs, loopback-only traffic.
#include <arpa/inet.h>
#include <gtest/gtest.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cstdlib>
#include <cstring>
#include <optional>
#include <random>
#include <thread>

#include "children.h"
#include "comm/comm.h"
#include "comm/inject.h"
#include "comm/shm.h"
#include "comm_testing.h"
#include "core/config.h"
#include "core/error.h"

using namespace covar;
using namespace covar::comm;
using covar::testing::Child;
using covar::testing::Children;
using Clock = std::chrono::steady_clock;

namespace {

using covar::testing::kPeer;
using covar::testing::kWait;
std::string run_name(const char* tag) {
  return covar::testing::run_name("t", tag);
}

CommConfig config(const std::string& run) {
  CommConfig c;
  c.run_id = run;
  c.join_token = "token-" + run;
  return c;
}

ShardLoss loss_for(uint32_t shard) {  // as comm_peer computes it
  ShardLoss l;
  l.sum = {shard + 0.5, 2.0 * shard, 0, 0};
  l.count = {1, 2, 0, 0};
  l.compute_seconds = 0.25 + shard;  // travels with the statistics (protocol version 2)
  return l;
}

std::vector<float> random_params(size_t n, uint32_t seed) {
  std::mt19937 g(seed);
  std::uniform_real_distribution<float> d(0.001f,
                                          1.0f);  // no -0.0: params + 0.0f is bitwise params
  std::vector<float> v(n);
  for (auto& x : v) x = d(g) * ((g() & 1) ? 1.0f : -1.0f);
  return v;
}

// Polls until `n` shards of the current step completed; returns them by shard index.
std::vector<ShardGradient> collect(CoordinatorLink& c, uint32_t n, std::vector<uint32_t>* gone = nullptr) {
  std::vector<ShardGradient> got;
  auto deadline = Clock::now() + kWait;
  while (got.size() < n && Clock::now() < deadline) {
    auto ev = c.poll(Millis(500));
    for (auto& s : ev.shards) got.push_back(s);
    if (gone) gone->insert(gone->end(), ev.gone.begin(), ev.gone.end());
  }
  std::sort(got.begin(), got.end(), [](auto& a, auto& b) { return a.shard < b.shard; });
  return got;
}

class Comm : public ::testing::Test {
 protected:
  void TearDown() override { kids.kill_all(); }
  void round_trip(bool shared);  // ParametersAndGradientsRoundTripBitwise, one bulk path
  void staged(bool shared);      // StagedParametersGoOutAsWrittenAndADroppedVersionIsNeverUsed
  Children kids;
};

}  // namespace

TEST(CommSetup, RunIdDomainPartition) {
  EXPECT_NO_THROW(validate_run_id("run-1_a.b"));
  EXPECT_THROW(validate_run_id(""), Error);
  EXPECT_THROW(validate_run_id("a b"), Error);
  EXPECT_THROW(validate_run_id("x*"), Error);
  EXPECT_THROW(validate_run_id(std::string(49, 'a')), Error);
  for (const char* r : {"a", "b", "demo", "run-000001"}) {
    uint32_t d = domain_for_run(r);
    EXPECT_GE(d, 1u);
    EXPECT_LE(d, 100u);
    EXPECT_EQ(d, domain_for_run(r));
    // highest port of the domain (index 23, user unicast) stays below the ephemeral range
    EXPECT_LT(7411 + 250 * d + 2 * 23, 32768u);
  }
  EXPECT_EQ(partition_for_run("demo"), "covar.demo");
  EXPECT_EQ(make_join_token().size(), 32u);
  EXPECT_NE(make_join_token(), make_join_token());
}

TEST(CommSetup, XmlIsLoopbackAndLeaseIsSubstituted) {
  CommConfig c = config("xml");
  std::string xml = resolve_dds_xml(c);
  EXPECT_NE(xml.find("<NetworkInterface name=\"lo\" multicast=\"false\"/>"), std::string::npos);
  EXPECT_NE(xml.find("<AllowMulticast>false</AllowMulticast>"), std::string::npos);
  EXPECT_NE(xml.find("<Peer Address=\"127.0.0.1\"/>"), std::string::npos);
  EXPECT_NE(xml.find("<LeaseDuration>1s</LeaseDuration>"), std::string::npos);
  c.lease_ms = 2500;
  EXPECT_NE(resolve_dds_xml(c).find("<LeaseDuration>2500ms</LeaseDuration>"), std::string::npos);
  c.dds_config = "/nonexistent/dds.xml";
  EXPECT_THROW(resolve_dds_xml(c), Error);
  // A config for another domain id would leave ours on Cyclone's defaults: refused.
  std::string path = ::testing::TempDir() + "/covar-domain0.xml";
  {
    std::string x = xml;
    x.replace(x.find("<Domain Id=\"any\">"), 17, "<Domain Id=\"0\">");
    FILE* f = std::fopen(path.c_str(), "w");
    std::fputs(x.c_str(), f);
    std::fclose(f);
  }
  c.dds_config = path;
  c.lease_ms = 0;
  c.domain_id = 7;
  EXPECT_THROW(resolve_dds_xml(c), Error);
  c.domain_id = 0;
  EXPECT_NO_THROW(resolve_dds_xml(c));
  std::remove(path.c_str());
}

TEST_F(Comm, JoinRightTokenAdmittedWrongTokenRefused) {
  std::string run = run_name("join");
  CommConfig cfg = config(run);
  CoordinatorLink c(cfg, CoordinatorOptions{1000, 1, "x = 1\n"});
  Child* good = kids.spawn(kPeer, {"join", run, cfg.join_token});
  Child* bad = kids.spawn(kPeer, {"join", run, "not-the-token"});
  auto ws = c.wait_for_workers(1, kWait);
  ASSERT_EQ(ws.size(), 1u);
  // Joins are answered while the coordinator is inside poll(): keep polling until refused.
  auto deadline = Clock::now() + kWait;
  while (c.counters().joins_refused == 0 && Clock::now() < deadline) c.poll(Millis(200));
  while (Children::wait(bad, Millis(0)) < 0 && Clock::now() < deadline) c.poll(Millis(200));
  EXPECT_EQ(Children::wait(bad, kWait), 3);  // refused
  // the refusal was counted once, however often the worker repeated its Join
  EXPECT_EQ(c.counters().joins_refused, 1u);
  EXPECT_EQ(c.workers().size(), 1u);
  c.send_control(ControlKind::stop, 0, "done");
  EXPECT_EQ(Children::wait(good, kWait), 0);
  // its clean exit is seen as the worker leaving
  std::vector<uint32_t> gone;
  deadline = Clock::now() + kWait;
  while (gone.empty() && Clock::now() < deadline) {
    auto ev = c.poll(Millis(500));
    gone.insert(gone.end(), ev.gone.begin(), ev.gone.end());
  }
  EXPECT_EQ(gone, std::vector<uint32_t>{ws[0].worker_id});
  EXPECT_EQ(c.counters().total(), 0u);
}

TEST_F(Comm, JoinWithOtherProtocolVersionOrRunRefused) {
  std::string run = run_name("proto");
  CommConfig cfg = config(run);
  CoordinatorLink c(cfg, CoordinatorOptions{10, 1, ""});
  WorkerLink w(cfg, WorkerOptions{});
  // w's participant sends Joins it crafts; wait until the coordinator has matched its writer
  inject::send_join(w, run, cfg.join_token, kProtocolVersion + 1, 42);        // refused: version
  inject::send_join(w, "another-run", cfg.join_token, kProtocolVersion, 43);  // dropped: foreign
  auto deadline = Clock::now() + kWait;
  while ((c.counters().joins_refused < 1 || c.counters().foreign_run < 1) && Clock::now() < deadline) {
    c.poll(Millis(200));
    if (c.counters().joins_refused == 0) inject::send_join(w, run, cfg.join_token, kProtocolVersion + 1, 42);
    if (c.counters().foreign_run == 0) inject::send_join(w, "another-run", cfg.join_token, kProtocolVersion, 43);
  }
  EXPECT_EQ(c.counters().joins_refused, 1u);
  EXPECT_GE(c.counters().foreign_run, 1u);
  EXPECT_TRUE(c.workers().empty());
}

TEST_F(Comm, ParametersAndGradientsRoundTripBitwise) {
  // 8 MB of parameters out to a worker process (in 1 MiB chunks over DDS, or through the same-host
  // shared memory) and back as two shard gradients.
  for (const bool shared : {true, false}) {
    SCOPED_TRACE(shared ? "shared memory" : "DDS");
    round_trip(shared);
  }
}

void Comm::round_trip(bool shared) {
  std::string run = run_name(shared ? "bits-shm" : "bits");
  CommConfig cfg = config(run);
  cfg.shared_memory = shared;
  const size_t P = 2 * 1024 * 1024 + 123;  // not a multiple of the chunk: a short last chunk
  const uint32_t S = 2;
  CoordinatorLink c(cfg, CoordinatorOptions{P, S, ""});
  Child* w = kids.spawn(kPeer, {"worker", run, cfg.join_token});
  auto ws = c.wait_for_workers(1, kWait);
  ASSERT_EQ(ws.size(), 1u);
  for (uint64_t step = 1; step <= 2; ++step) {
    std::vector<float> params = random_params(P, static_cast<uint32_t>(step));
    c.publish_parameters(step, params);
    c.begin_step(step);
    std::vector<uint32_t> shards{0, 1};
    ASSERT_TRUE(c.assign(ws[0].worker_id, 0, step, shards));
    auto got = collect(c, S);
    ASSERT_EQ(got.size(), S);
    for (uint32_t s = 0; s < S; ++s) {
      EXPECT_EQ(got[s].shard, s);
      EXPECT_EQ(got[s].step, step);
      EXPECT_EQ(got[s].worker_id, ws[0].worker_id);
      EXPECT_EQ(got[s].loss, loss_for(s));
      ASSERT_EQ(got[s].grad.size(), P);
      std::vector<float> expect(P);
      for (size_t i = 0; i < P; ++i) expect[i] = params[i] + static_cast<float>(s);
      EXPECT_EQ(std::memcmp(expect.data(), got[s].grad.data(), P * sizeof(float)), 0) << "shard " << s;
    }
  }
  c.send_control(ControlKind::stop, 2);
  EXPECT_EQ(Children::wait(w, kWait), 0);  // 0: the worker also dropped nothing
  EXPECT_EQ(c.counters().total(), 0u);
  EXPECT_EQ(c.traffic().param_bytes_out, 2 * P * sizeof(float));
  // Shard gradients always come over DDS; only the parameters (and a chain's total) are shared.
  EXPECT_EQ(c.traffic().shared_bytes, shared ? 2 * P * sizeof(float) : 0u);
}

// The optimizer's way of publishing (CoordinatorLink::stage_parameters): the version is written
// band by band into the slot (or the caller's buffer) and sent as it goes, then sealed; a version
// dropped after half of it went out is never seen by the worker, which computes with the next one.
TEST_F(Comm, StagedParametersGoOutAsWrittenAndADroppedVersionIsNeverUsed) {
  for (const bool shared : {true, false}) {
    SCOPED_TRACE(shared ? "shared memory" : "DDS");
    staged(shared);
  }
}

void Comm::staged(bool shared) {
  std::string run = run_name(shared ? "staged-shm" : "staged");
  CommConfig cfg = config(run);
  cfg.shared_memory = shared;
  cfg.chunk_bytes = 64 << 10;
  const size_t P = 300000 + 7, cf = 16384;  // 19 chunks, a short last one
  CoordinatorLink c(cfg, CoordinatorOptions{P, 1, ""});
  ASSERT_EQ(c.chunk_floats(), cf);
  // Over DDS, chunks of the dropped version the worker reads after the next one's are stale (a
  // reader takes DDS instances in key order); nothing else may be dropped.
  Child* w = kids.spawn(
      kPeer, {"worker", run, cfg.join_token, "chunk_bytes=65536", shared ? "allow_stale=0" : "allow_stale=1"});
  auto ws = c.wait_for_workers(1, kWait);
  ASSERT_EQ(ws.size(), 1u);
  auto compute = [&](uint64_t step, uint64_t version, const std::vector<float>& want) {
    c.begin_step(step);
    const std::vector<uint32_t> shards{0};
    ASSERT_TRUE(c.assign(ws[0].worker_id, 0, version, shards));
    auto got = collect(c, 1);
    ASSERT_EQ(got.size(), 1u);
    ASSERT_EQ(got[0].grad.size(), P);
    EXPECT_EQ(std::memcmp(want.data(), got[0].grad.data(), P * sizeof(float)), 0) << "step " << step;
  };
  // Written 3 chunks at a time, each band sent as soon as it is there.
  auto write = [&](uint64_t version, const std::vector<float>& v, size_t upto) {
    std::span<float> dest = c.stage_parameters(version, P);
    EXPECT_EQ(dest.size(), shared ? P : 0u);
    std::vector<float> own;
    if (dest.empty()) own.resize(P), dest = own;
    for (size_t b = 0; b < upto; b += 3 * cf) {
      const size_t e = std::min(upto, b + 3 * cf);
      std::copy(v.begin() + ptrdiff_t(b), v.begin() + ptrdiff_t(e), dest.begin() + ptrdiff_t(b));
      c.send_staged(dest, e);
    }
  };
  const std::vector<float> v1 = random_params(P, 1), dropped = random_params(P, 99), v2 = random_params(P, 2);
  write(2, v1, P);
  c.seal_staged();
  compute(1, 2, v1);
  write(4, dropped, P / 2);
  c.drop_staged();
  c.publish_parameters(5, v2);
  compute(2, 5, v2);
  c.send_control(ControlKind::stop, 2);
  EXPECT_EQ(Children::wait(w, kWait), 0);  // 0: the worker dropped nothing else either
  EXPECT_EQ(c.counters().total(), 0u);
  // The dropped version's chunks that went over DDS count; through shared memory none went.
  const size_t half = shared ? 0 : (P / 2) / cf * cf;
  EXPECT_EQ(c.traffic().param_bytes_out, (2 * P + half) * sizeof(float));
  EXPECT_EQ(c.traffic().shared_bytes, shared ? 2 * P * sizeof(float) : 0u);
}

TEST_F(Comm, BadGradientChunksAreDroppedAndCounted) {
  std::string run = run_name("inject");
  CommConfig cfg = config(run);
  cfg.chunk_bytes = 64 << 10;
  const size_t P = 40000;  // 3 chunks of 16384 floats
  const uint32_t S = 4;
  CoordinatorLink c(cfg, CoordinatorOptions{P, S, ""});
  Child* w = kids.spawn(kPeer, {"worker", run, cfg.join_token, "inject=1", "chunk_bytes=65536"});
  auto ws = c.wait_for_workers(1, kWait);
  ASSERT_EQ(ws.size(), 1u);
  std::vector<float> params = random_params(P, 7);
  c.publish_parameters(5, params);
  c.begin_step(5);
  std::vector<uint32_t> shards{0, 2};  // shard 1 is nobody's: the injected "shard+1" chunk is unassigned
  ASSERT_TRUE(c.assign(ws[0].worker_id, 0, 5, shards));
  auto got = collect(c, 2);
  ASSERT_EQ(got.size(), 2u);
  for (auto& g : got) {
    std::vector<float> expect(P);
    for (size_t i = 0; i < P; ++i) expect[i] = params[i] + static_cast<float>(g.shard);
    EXPECT_EQ(std::memcmp(expect.data(), g.grad.data(), P * sizeof(float)), 0);
    EXPECT_EQ(g.loss, loss_for(g.shard));
  }
  // The injected chunks (all before the real gradient of shard 0, the duplicate copy after it)
  // arrive in order on one writer; wait for the last of them.
  auto deadline = Clock::now() + kWait;
  while (c.counters().duplicate < 3 && Clock::now() < deadline) c.poll(Millis(200));
  const Counters& k = c.counters();
  EXPECT_EQ(k.foreign_run, 1u);
  EXPECT_EQ(k.stale, 1u);
  EXPECT_EQ(k.future, 1u);
  EXPECT_EQ(k.unknown_sender, 1u);
  EXPECT_EQ(k.bad_checksum, 1u);
  EXPECT_EQ(k.malformed, 2u);
  EXPECT_EQ(k.unassigned, 1u);
  EXPECT_EQ(k.duplicate, 3u);  // the second copy of shard 0: its 3 chunks
  c.send_control(ControlKind::stop, 5);
  EXPECT_EQ(Children::wait(w, kWait), 0);
}

TEST_F(Comm, WorkerDropsBadParameterChunks) {
  // Both ends in this process (the worker on a thread): the coordinator injects bad chunks.
  std::string run = run_name("pbad");
  CommConfig cfg = config(run);
  cfg.chunk_bytes = 64 << 10;
  cfg.shared_memory = false;  // the chunks over DDS (SharedMemory.* test the same-host path)
  const size_t P = 20000;     // 2 chunks
  CoordinatorLink c(cfg, CoordinatorOptions{P, 1, "cfg"});
  WorkerLink w(cfg, WorkerOptions{});
  Admission adm;
  std::thread t([&] { adm = w.join(kWait); });
  auto ws = c.wait_for_workers(1, kWait);
  t.join();
  ASSERT_EQ(ws.size(), 1u);
  EXPECT_EQ(adm.config_text, "cfg");
  EXPECT_EQ(adm.param_count, P);
  std::vector<float> v1 = random_params(P, 1), v2 = random_params(P, 2), dest(P);
  c.publish_parameters(1, v1);
  ASSERT_EQ(w.receive_parameters(1, dest, kWait), ParamStatus::complete);
  EXPECT_EQ(std::memcmp(dest.data(), v1.data(), P * 4), 0);

  inject::ParamChunkFields f;
  f.run_id = run;
  f.version = 2;
  f.chunk = 0;
  f.chunk_count = 2;
  f.total_floats = P;
  f.payload.assign(v2.begin(), v2.begin() + 16384);
  auto send = [&](auto mutate) {
    inject::ParamChunkFields b = f;
    mutate(b);
    inject::send_param_chunk(c, b);
  };
  send([](auto& b) { b.run_id = "other"; });         // foreign_run
  send([](auto& b) { b.version = 0; });              // stale
  send([](auto& b) { b.corrupt_checksum = true; });  // bad_checksum
  send([](auto& b) { b.chunk_count = 3; });          // malformed
  send([](auto& b) { b.payload.resize(100); });      // malformed
  c.publish_parameters(1, v1);                       // 2 duplicates (already complete)
  c.publish_parameters(2, v2);
  ASSERT_EQ(w.receive_parameters(2, dest, kWait), ParamStatus::complete);
  EXPECT_EQ(std::memcmp(dest.data(), v2.data(), P * 4), 0);
  // a newer version while waiting for an old one: superseded, then served from the buffer
  std::vector<float> v4 = random_params(P, 4);
  c.publish_parameters(4, v4);
  EXPECT_EQ(w.receive_parameters(3, dest, kWait), ParamStatus::superseded);
  EXPECT_EQ(w.receive_parameters(4, dest, kWait), ParamStatus::complete);
  EXPECT_EQ(std::memcmp(dest.data(), v4.data(), P * 4), 0);
  const Counters& k = w.counters();
  EXPECT_EQ(k.foreign_run, 1u);
  EXPECT_EQ(k.bad_checksum, 1u);
  EXPECT_EQ(k.malformed, 2u);
  // The version-0 chunk is stale; the two republished v1 chunks are duplicates, or stale when
  // taken after a v2 chunk of another key (samples are returned instance by instance).
  EXPECT_GE(k.stale, 1u);
  EXPECT_EQ(k.stale + k.duplicate, 3u);
  EXPECT_EQ(w.receive_parameters(5, dest, Millis(50)), ParamStatus::timeout);
}

TEST_F(Comm, SigkilledWorkerIsDetectedByLiveliness) {
  std::string run = run_name("kill");
  CommConfig cfg = config(run);
  cfg.lease_ms = 1000;
  CoordinatorLink c(cfg, CoordinatorOptions{1000, 2, ""});
  Child* a = kids.spawn(kPeer, {"hang", run, cfg.join_token, "lease_ms=1000"});
  Child* b = kids.spawn(kPeer, {"worker", run, cfg.join_token, "lease_ms=1000"});
  auto ws = c.wait_for_workers(2, kWait);
  ASSERT_EQ(ws.size(), 2u);
  // Which id is the hanging one: the worker that never answers an assignment. Use pids.
  uint32_t victim = ws[0].pid == a->pid ? ws[0].worker_id : ws[1].worker_id;
  uint32_t survivor = victim == ws[0].worker_id ? ws[1].worker_id : ws[0].worker_id;
  ASSERT_EQ(kill(a->pid, SIGKILL), 0);
  auto t0 = Clock::now();
  EXPECT_EQ(Children::wait(a, kWait), 128 + SIGKILL);
  std::vector<uint32_t> gone;
  while (gone.empty() && Clock::now() - t0 < kWait) {
    auto ev = c.poll(Millis(500));
    gone.insert(gone.end(), ev.gone.begin(), ev.gone.end());
  }
  double secs = std::chrono::duration<double>(Clock::now() - t0).count();
  ASSERT_EQ(gone, std::vector<uint32_t>{victim});
  RecordProperty("detect_seconds", std::to_string(secs));
  std::printf("SIGKILLed worker detected after %.2f s (lease 1 s)\n", secs);
  ASSERT_EQ(c.workers().size(), 1u);
  EXPECT_EQ(c.workers()[0].worker_id, survivor);
  // Its shards go to the survivor: the step completes.
  std::vector<float> params = random_params(1000, 3);
  c.publish_parameters(1, params);
  c.begin_step(1);
  std::vector<uint32_t> sh{0, 1};
  EXPECT_FALSE(c.assign(victim, 0, 1, sh));
  ASSERT_TRUE(c.assign(survivor, 0, 1, sh));
  EXPECT_EQ(collect(c, 2).size(), 2u);
  c.send_control(ControlKind::stop, 1);
  EXPECT_EQ(Children::wait(b, kWait), 0);
}

TEST_F(Comm, WorkerExitsWhenCoordinatorIsGone) {
  std::string run = run_name("orphan");
  CommConfig cfg = config(run);
  Child* w = nullptr;
  {
    CoordinatorLink c(cfg, CoordinatorOptions{100, 1, ""});
    w = kids.spawn(kPeer, {"hang", run, cfg.join_token});
    ASSERT_EQ(c.wait_for_workers(1, kWait).size(), 1u);
  }  // the coordinator leaves (a clean exit here; a crash is seen at lease expiry)
  EXPECT_EQ(Children::wait(w, kWait), 4);
}

TEST_F(Comm, ConcurrentRunsAreIsolated) {
  // Two runs at once, forced onto the same DDS domain (a hash collision): only the partition and
  // the run id keep them apart. Each coordinator checks its gradients bitwise and that nothing
  // was dropped (no foreign message even reached it); each worker that it dropped nothing.
  std::string ra = run_name("isoa"), rb = run_name("isob");
  std::string dom = "domain=" + std::to_string(domain_for_run(ra));
  std::vector<Child*> cs;
  for (const auto& r : {ra, rb}) {
    cs.push_back(kids.spawn(kPeer, {"coordinator", r, "tok", dom}));
    cs.push_back(kids.spawn(kPeer, {"worker", r, "tok", dom}));
  }
  // and a third run on its own derived domain, in this process, at the same time
  std::string rc = run_name("isoc");
  CommConfig cfg = config(rc);
  CoordinatorLink c(cfg, CoordinatorOptions{1000, 1, ""});
  Child* wc = kids.spawn(kPeer, {"worker", rc, cfg.join_token});
  auto ws = c.wait_for_workers(1, kWait);
  ASSERT_EQ(ws.size(), 1u);
  std::vector<float> params = random_params(1000, 9);
  c.publish_parameters(1, params);
  c.begin_step(1);
  std::vector<uint32_t> sh{0};
  ASSERT_TRUE(c.assign(ws[0].worker_id, 0, 1, sh));
  ASSERT_EQ(collect(c, 1).size(), 1u);
  c.send_control(ControlKind::stop, 1);
  EXPECT_EQ(Children::wait(wc, kWait), 0);
  for (Child* ch : cs) EXPECT_EQ(Children::wait(ch, kWait), 0) << "pid " << ch->pid;
  EXPECT_EQ(c.counters().total(), 0u);
}

TEST(CommSetup, ReadsTheDdsTable) {
  auto tbl = toml::parse("[dds]\nconfig = \"/x.xml\"\nlease_ms = 3000\nchunk_bytes = 2097152\n");
  CommConfig c;
  read_config(ConfigNode(tbl["dds"].as_table(), "dds", "test.toml"), c);
  EXPECT_EQ(c.dds_config, "/x.xml");
  EXPECT_EQ(c.lease_ms, 3000);
  EXPECT_EQ(c.chunk_bytes, 2097152u);
  auto bad = toml::parse("[dds]\nchunk_bytes = 100\n");
  EXPECT_THROW(read_config(ConfigNode(bad["dds"].as_table(), "dds", "test.toml"), c), Error);
  auto unknown = toml::parse("[dds]\nlease = 3\n");
  EXPECT_THROW(read_config(ConfigNode(unknown["dds"].as_table(), "dds", "test.toml"), c), Error);
}

TEST_F(Comm, GradientChunksStreamedOutOfOrder) {
  // A backward pass finishes the arena from the end: ship the last chunks first.
  std::string run = run_name("stream");
  CommConfig cfg = config(run);
  cfg.chunk_bytes = 64 << 10;
  const size_t P = 70000;  // 5 chunks
  CoordinatorLink c(cfg, CoordinatorOptions{P, 1, ""});
  WorkerLink w(cfg, WorkerOptions{});
  std::thread t([&] { w.join(kWait); });
  auto ws = c.wait_for_workers(1, kWait);
  t.join();
  ASSERT_EQ(ws.size(), 1u);
  ASSERT_EQ(w.chunk_count(P), 5u);
  c.begin_step(1);
  std::vector<uint32_t> sh{0};
  ASSERT_TRUE(c.assign(ws[0].worker_id, 0, 1, sh));
  std::vector<float> g = random_params(P, 11);
  ShardLoss loss = loss_for(0);
  for (size_t end = 5; end > 0; end -= std::min<size_t>(end, 2))
    w.send_gradient_chunks(1, 0, 1, g, loss, end - std::min<size_t>(end, 2), end);
  auto got = collect(c, 1);
  ASSERT_EQ(got.size(), 1u);
  EXPECT_EQ(std::memcmp(got[0].grad.data(), g.data(), P * 4), 0);
  EXPECT_EQ(got[0].loss, loss);
  EXPECT_EQ(c.counters().total(), 0u);
}

namespace {
// CPU seconds (user + system) a process has used, from /proc/PID/stat.
double cpu_seconds(pid_t pid) {
  FILE* f = std::fopen(fmt::format("/proc/{}/stat", pid).c_str(), "r");
  if (!f) return -1;
  char buf[4096];
  size_t n = std::fread(buf, 1, sizeof buf - 1, f);
  std::fclose(f);
  buf[n] = 0;
  const char* p = std::strrchr(buf, ')');  // fields after the command name
  unsigned long utime = 0, stime = 0;
  if (!p || std::sscanf(p + 2, "%*c %*d %*d %*d %*d %*d %*u %*u %*u %*u %*u %lu %lu", &utime, &stime) != 2) return -1;
  return double(utime + stime) / double(sysconf(_SC_CLK_TCK));
}
}  // namespace

TEST_F(Comm, IdleEndsBlockInsteadOfSpinning) {
  // Parameters the worker has not asked for (it waits for an assignment) must not keep its
  // wait awake; nor may an idle coordinator spin in poll().
  std::string run = run_name("idle");
  CommConfig cfg = config(run);
  CoordinatorLink c(cfg, CoordinatorOptions{100000, 1, ""});
  Child* w = kids.spawn(kPeer, {"hang", run, cfg.join_token});
  ASSERT_EQ(c.wait_for_workers(1, kWait).size(), 1u);
  std::vector<float> p = random_params(100000, 5);
  c.publish_parameters(1, p);
  c.poll(Millis(0));  // hand out the pending ready event
  double w0 = cpu_seconds(w->pid), s0 = cpu_seconds(getpid());
  auto t0 = Clock::now();
  c.poll(Millis(1500));  // the measuring window: nothing happens in it
  double wall = std::chrono::duration<double>(Clock::now() - t0).count();
  double wcpu = cpu_seconds(w->pid) - w0, scpu = cpu_seconds(getpid()) - s0;
  std::printf("idle window %.2f s: worker used %.3f s CPU, coordinator %.3f s\n", wall, wcpu, scpu);
  EXPECT_LT(wcpu, 0.25 * wall);
  EXPECT_LT(scpu, 0.25 * wall);
  c.send_control(ControlKind::stop, 0);
  EXPECT_EQ(Children::wait(w, kWait), 0);
}

TEST_F(Comm, IdleWorkerKeepsUpWithParameters) {
  // Worker B gets no shard for three steps (it drains the parameters meanwhile), then one.
  std::string run = run_name("keepup");
  CommConfig cfg = config(run);
  const size_t P = 300000;
  CoordinatorLink c(cfg, CoordinatorOptions{P, 1, ""});
  Child* a = kids.spawn(kPeer, {"worker", run, cfg.join_token, "id=0"});
  Child* b = kids.spawn(kPeer, {"worker", run, cfg.join_token, "id=1"});
  ASSERT_EQ(c.wait_for_workers(2, kWait).size(), 2u);
  std::vector<uint32_t> sh{0};
  for (uint64_t step = 1; step <= 4; ++step) {
    std::vector<float> params = random_params(P, static_cast<uint32_t>(100 + step));
    c.begin_step(step);
    ASSERT_TRUE(c.assign(step < 4 ? 0 : 1, 0, step, sh));
    c.publish_parameters(step, params);
    auto got = collect(c, 1);
    ASSERT_EQ(got.size(), 1u);
    EXPECT_EQ(got[0].worker_id, step < 4 ? 0u : 1u);
    EXPECT_EQ(std::memcmp(got[0].grad.data(), params.data(), P * 4), 0) << "step " << step;
  }
  c.send_control(ControlKind::stop, 4);
  EXPECT_EQ(Children::wait(a, kWait), 0);
  EXPECT_EQ(Children::wait(b, kWait), 0);  // 0: nothing dropped on B either
  EXPECT_EQ(c.counters().total(), 0u);
}

TEST_F(Comm, PublishingSurvivesAWorkerKilledBeforeIt) {
  // A dead but not yet expired reader stops acknowledging: the reliable writer blocks until its
  // lease expires and it is dropped, then the transfer completes for the others.
  std::string run = run_name("midkill");
  CommConfig cfg = config(run);
  cfg.lease_ms = 1000;
  const size_t P = 8 * 1024 * 1024;  // 32 MB
  CoordinatorLink c(cfg, CoordinatorOptions{P, 1, ""});
  Child* victim = kids.spawn(kPeer, {"hang", run, cfg.join_token, "lease_ms=1000", "id=0"});
  Child* b = kids.spawn(kPeer, {"worker", run, cfg.join_token, "lease_ms=1000", "id=1"});
  ASSERT_EQ(c.wait_for_workers(2, kWait).size(), 2u);
  c.poll(Millis(0));
  ASSERT_EQ(kill(victim->pid, SIGKILL), 0);
  EXPECT_EQ(Children::wait(victim, kWait), 128 + SIGKILL);
  std::vector<float> params = random_params(P, 21);
  c.begin_step(1);
  std::vector<uint32_t> sh{0};
  ASSERT_TRUE(c.assign(1, 0, 1, sh));
  EXPECT_NO_THROW(c.publish_parameters(1, params));
  std::vector<uint32_t> gone;
  auto got = collect(c, 1, &gone);
  ASSERT_EQ(got.size(), 1u);
  EXPECT_EQ(std::memcmp(got[0].grad.data(), params.data(), P * 4), 0);
  auto deadline = Clock::now() + kWait;
  while (gone.empty() && Clock::now() < deadline) {
    auto ev = c.poll(Millis(500));
    gone.insert(gone.end(), ev.gone.begin(), ev.gone.end());
  }
  EXPECT_EQ(gone, std::vector<uint32_t>{0});
  c.send_control(ControlKind::stop, 1);
  EXPECT_EQ(Children::wait(b, kWait), 0);
}

namespace {
double rss_mb(pid_t pid) {
  FILE* f = std::fopen(fmt::format("/proc/{}/status", pid).c_str(), "r");
  if (!f) return -1;
  char line[256];
  double kb = -1;
  while (std::fgets(line, sizeof line, f))
    if (std::sscanf(line, "VmRSS: %lf kB", &kb) == 1) break;
  std::fclose(f);
  return kb / 1024.0;
}
}  // namespace

TEST_F(Comm, NoPerStepMemoryGrowth) {
  // 30 steps of 8 MB out and 8 MB back: after warm-up neither end's RSS may grow by more than
  // 24 MB (96 under ASan, below), i.e. less than 1 (3) MB per step (a per-step leak of a buffer would be >= 8 MB per
  // step; Cyclone's receive-buffer pool may still grow to a plateau under a burst, hence no tighter).
  std::string run = run_name("rss");
  CommConfig cfg = config(run);
  const size_t P = 2 * 1024 * 1024;
  CoordinatorLink c(cfg, CoordinatorOptions{P, 1, ""});
  Child* w = kids.spawn(kPeer, {"worker", run, cfg.join_token, "bench=1"});
  auto ws = c.wait_for_workers(1, kWait);
  ASSERT_EQ(ws.size(), 1u);
  std::vector<float> params = random_params(P, 1);
  std::vector<uint32_t> sh{0};
  // Under AddressSanitizer freed memory sits in a 256 MB quarantine before it is reused, so RSS
  // grows by what each step frees until the quarantine is full: with the parameters in shared
  // memory a step frees ~8 MB (Cyclone's buffers of the gradient), which takes ~32 steps. Measure
  // after that there, with a bound that still catches a buffer leaked per step (>= 240 MB over
  // the 30 steps) but not the allocator's own drift (6–36 MB measured).
#if defined(__SANITIZE_ADDRESS__)
  const uint64_t warm = 50, last = 80;
  const double bound_mb = 96.0;
#else
  const uint64_t warm = 10, last = 40;
  const double bound_mb = 24.0;
#endif
  double c0 = 0, w0 = 0;
  for (uint64_t step = 1; step <= last; ++step) {
    params[step] += 1.0f;
    c.begin_step(step);
    ASSERT_TRUE(c.assign(ws[0].worker_id, 0, step, sh));
    c.publish_parameters(step, params);
    ASSERT_EQ(collect(c, 1).size(), 1u);
    if (step == warm) c0 = rss_mb(getpid()), w0 = rss_mb(w->pid);
  }
  double dc = rss_mb(getpid()) - c0, dw = rss_mb(w->pid) - w0;
  std::printf("RSS growth over steps %lu..%lu: coordinator %.1f MB, worker %.1f MB\n", (unsigned long)warm,
              (unsigned long)last, dc, dw);
  EXPECT_LT(dc, bound_mb);
  EXPECT_LT(dw, bound_mb);
  c.send_control(ControlKind::stop, last);
  EXPECT_EQ(Children::wait(w, kWait), 0);
}

// The stage table (the refine stage's coarse actions, issue 18 item 5) goes out once per version,
// not with every parameter publication: a worker keeps it across steps, a late joiner gets it when
// it is published again, and a new version replaces it at every worker.
TEST_F(Comm, StageTableIsSentOnceAndKeptAcrossSteps) {
  std::string run = run_name("table");
  CommConfig cfg = config(run);
  cfg.chunk_bytes = 64 << 10;
  const size_t P = 40000, T = 20000;  // the table: two chunks, the last one short
  const uint32_t S = 2;
  CoordinatorLink c(cfg, CoordinatorOptions{P, S, ""});
  const std::vector<std::string> args = {"worker", run, cfg.join_token, "chunk_bytes=65536", "table=20000"};
  std::vector<std::string> first_args = args;
  first_args.push_back("allow_duplicates=1");  // it has version 1 when it is published again
  Child* first = kids.spawn(kPeer, first_args);
  auto ws = c.wait_for_workers(1, kWait);
  ASSERT_EQ(ws.size(), 1u);
  std::vector<float> table = random_params(T, 99);
  auto step = [&](uint64_t s, uint32_t worker, uint64_t table_version) {
    const std::vector<float> params = random_params(P, uint32_t(s));
    c.publish_parameters(s, params);
    c.begin_step(s);
    const std::vector<uint32_t> all{0, 1};
    ASSERT_TRUE(c.assign(worker, 0, s, all, JobTag{0, s, table_version}));
    auto got = collect(c, S);
    ASSERT_EQ(got.size(), S) << "step " << s;
    for (const auto& g : got) {
      std::vector<float> expect(P);
      for (size_t i = 0; i < P; ++i) expect[i] = params[i] + float(g.shard) + table[i % T];
      EXPECT_EQ(std::memcmp(expect.data(), g.grad.data(), P * 4), 0) << "step " << s << " shard " << g.shard;
    }
  };
  c.publish_table(1, table);
  step(1, ws[0].worker_id, 1);
  step(2, ws[0].worker_id, 1);  // the worker still holds version 1
  EXPECT_EQ(c.traffic().table_bytes_out, T * 4);
  EXPECT_EQ(c.traffic().param_bytes_out, 2 * P * 4);
  // A worker joining now has no table until it is published again (as the trainer does on ready).
  Child* late = kids.spawn(kPeer, args);
  ws = c.wait_for_workers(2, kWait);
  ASSERT_EQ(ws.size(), 2u);
  c.publish_table(1, table);
  step(3, ws[1].worker_id, 1);
  // A new version reaches the worker that held the old one.
  table = random_params(T, 100);
  c.publish_table(2, table);
  step(4, ws[0].worker_id, 2);
  EXPECT_EQ(c.traffic().table_bytes_out, 3 * T * 4);
  c.send_control(ControlKind::stop, 4);
  EXPECT_EQ(Children::wait(first, kWait), 0);  // 0: nothing dropped but the duplicates
  EXPECT_EQ(Children::wait(late, kWait), 0);   // 0: nothing dropped
  EXPECT_EQ(c.counters().total(), 0u);
}

TEST_F(Comm, VectorSizeChangesBetweenSteps) {
  // Stages train different parameter vectors: the capacity is the largest, each step its own.
  std::string run = run_name("sizes");
  CommConfig cfg = config(run);
  cfg.chunk_bytes = 64 << 10;
  const size_t cap = 100000;
  CoordinatorLink c(cfg, CoordinatorOptions{cap, 2, ""});
  Child* w = kids.spawn(kPeer, {"worker", run, cfg.join_token, "chunk_bytes=65536"});
  auto ws = c.wait_for_workers(1, kWait);
  ASSERT_EQ(ws.size(), 1u);
  std::vector<uint32_t> sh{0, 1};
  const size_t sizes[] = {cap, 30000, 16384, 1, cap};
  for (uint64_t step = 1; step <= 5; ++step) {
    const size_t n = sizes[step - 1];
    std::vector<float> params = random_params(n, static_cast<uint32_t>(step));
    c.begin_step(step, n);
    ASSERT_TRUE(c.assign(ws[0].worker_id, 0, step, sh));
    c.publish_parameters(step, params);
    auto got = collect(c, 2);
    ASSERT_EQ(got.size(), 2u) << "step " << step;
    for (auto& g : got) {
      ASSERT_EQ(g.grad.size(), n);
      std::vector<float> expect(n);
      for (size_t i = 0; i < n; ++i) expect[i] = params[i] + static_cast<float>(g.shard);
      EXPECT_EQ(std::memcmp(expect.data(), g.grad.data(), n * 4), 0) << "step " << step;
    }
  }
  c.send_control(ControlKind::stop, 5);
  EXPECT_EQ(Children::wait(w, kWait), 0);
  EXPECT_EQ(c.counters().total(), 0u);
}

TEST_F(Comm, WorkerExitsWhenCoordinatorIsKilled) {
  // The coordinator is a child too, SIGKILLed once the worker is in: the worker notices when the
  // coordinator's lease (1 s) expires and exits by itself.
  std::string run = run_name("coordkill");
  int out = -1;
  Child* coord = kids.spawn(kPeer, {"coordinator", run, "tok", "lease_ms=1000"});
  Child* w = kids.spawn(kPeer, {"hang", run, "tok", "lease_ms=1000"}, &out);
  ASSERT_TRUE(Children::wait_line(out, "admitted", kWait));
  close(out);
  ASSERT_EQ(kill(coord->pid, SIGKILL), 0);
  EXPECT_EQ(Children::wait(coord, kWait), 128 + SIGKILL);
  EXPECT_EQ(Children::wait(w, kWait), 4);  // 4: coordinator gone
}

TEST_F(Comm, WorkerDropsBadAssignmentsAndControls) {
  std::string run = run_name("wctl");
  CommConfig cfg = config(run);
  CoordinatorLink c(cfg, CoordinatorOptions{100, 2, ""});
  WorkerLink w(cfg, WorkerOptions{});
  std::thread t([&] { w.join(kWait); });
  auto ws = c.wait_for_workers(1, kWait);
  t.join();
  ASSERT_EQ(ws.size(), 1u);
  const uint32_t id = ws[0].worker_id;
  c.begin_step(5);
  std::vector<uint32_t> sh{0};
  ASSERT_TRUE(c.assign(id, 0, 5, sh));
  inject::send_assignment(c, "other-run", id, 6, 6, {1});        // foreign_run
  inject::send_assignment(c, run, id + 1, 6, 6, {1});            // another worker's: skipped silently
  inject::send_assignment(c, run, id, 4, 4, {1});                // stale (step 4 < 5)
  inject::send_control(c, "other-run", 100, ControlKind::stop);  // foreign_run
  c.send_control(ControlKind::checkpoint, 5, "ckpt");            // seq 1
  inject::send_control(c, run, 1, ControlKind::stop);            // duplicate seq
  // Exactly one good control and one good assignment come out (the two topics are not ordered
  // with respect to each other).
  int controls = 0, assignments = 0;
  for (int i = 0; i < 2; ++i) {
    WorkerEvent e = w.next(kWait);
    if (e.kind == WorkerEvent::Kind::control) {
      ++controls;
      EXPECT_EQ(e.control.kind, ControlKind::checkpoint);
      EXPECT_EQ(e.control.reason, "ckpt");
    } else if (e.kind == WorkerEvent::Kind::assignment) {
      ++assignments;
      EXPECT_EQ(e.assignment.step, 5u);
      EXPECT_EQ(e.assignment.shards, sh);
    }
  }
  EXPECT_EQ(controls, 1);
  EXPECT_EQ(assignments, 1);
  EXPECT_EQ(w.next(Millis(300)).kind, WorkerEvent::Kind::none);
  const Counters& k = w.counters();
  EXPECT_EQ(k.foreign_run, 2u);
  EXPECT_EQ(k.stale, 1u);
  EXPECT_EQ(k.duplicate, 1u);
  EXPECT_EQ(k.unknown_sender, 0u);
}

TEST_F(Comm, ReassignedShardDiscardsPartialChunksOfTheFirstWorker) {
  std::string run = run_name("reassign");
  CommConfig cfg = config(run);
  cfg.chunk_bytes = 64 << 10;
  const size_t P = 40000;  // 3 chunks
  CoordinatorLink c(cfg, CoordinatorOptions{P, 1, ""});
  WorkerLink a(cfg, WorkerOptions{1, 0}), b(cfg, WorkerOptions{1, 1});
  std::thread ta([&] { a.join(kWait); }), tb([&] { b.join(kWait); });
  auto ws = c.wait_for_workers(2, kWait);
  ta.join();
  tb.join();
  ASSERT_EQ(ws.size(), 2u);
  std::vector<float> ga = random_params(P, 1), gb = random_params(P, 2);  // different on purpose
  c.begin_step(1);
  std::vector<uint32_t> sh{0};
  ASSERT_TRUE(c.assign(0, 0, 1, sh));
  a.send_gradient_chunks(1, 0, 1, ga, loss_for(0), 0, 1);  // A gets one chunk in, then stalls
  c.poll(Millis(200));                 // most likely takes A's chunk in as partial (no event: incomplete)
  ASSERT_TRUE(c.assign(1, 0, 1, sh));  // the trainer gives the shard to B
  a.send_gradient_chunks(1, 0, 1, ga, loss_for(0), 1, 3);  // A's late rest: not A's any more
  b.send_gradient(1, 0, 1, gb, loss_for(0));
  auto got = collect(c, 1);
  ASSERT_EQ(got.size(), 1u);
  EXPECT_EQ(got[0].worker_id, 1u);
  EXPECT_EQ(std::memcmp(got[0].grad.data(), gb.data(), P * 4), 0);  // none of A's chunks in it
  auto deadline = Clock::now() + kWait;
  while (c.counters().unassigned < 2 && Clock::now() < deadline) c.poll(Millis(100));
  // A's 2 late chunks, plus its first one if it arrived only after the reassignment
  EXPECT_GE(c.counters().unassigned, 2u);
  EXPECT_LE(c.counters().unassigned, 3u);
  EXPECT_EQ(c.counters().total(), c.counters().unassigned);
}

// The same-host bulk path's segments (comm/shm.h): what one process writes, another that may open
// /proc/PID/fd/FD reads, and only a reference whose size and tag match maps.
TEST(SharedMemory, SegmentMapsOnlyWhereItsSizeAndTagMatch) {
  using covar::comm::detail::Segment;
  using covar::comm::detail::SegmentRef;
  std::optional<Segment> opened;
  SegmentRef ref;
  {
    Segment own = Segment::create("covar-test", 1000);
    ref = own.ref();
    EXPECT_EQ(ref.pid, ::getpid());
    EXPECT_EQ(ref.floats, 1000u);
    for (size_t i = 0; i < 1000; ++i) own.data()[i] = float(i) * 0.5f;
    std::string why;
    opened = Segment::open(ref, &why);
    ASSERT_TRUE(opened) << why;
    EXPECT_NE(opened->data(), own.data());  // a second mapping of the same memory
    EXPECT_EQ(std::memcmp(opened->data(), own.data(), 1000 * sizeof(float)), 0);
    own.data()[7] = -1.0f;  // the owner writes, the other mapping sees it
    EXPECT_EQ(opened->data()[7], -1.0f);

    SegmentRef other = ref;
    other.tag[3] ^= 1;
    EXPECT_FALSE(Segment::open(other, &why));
    EXPECT_NE(why.find("tag differs"), std::string::npos) << why;
    other = ref;
    other.floats = 1001;
    EXPECT_FALSE(Segment::open(other, &why));
    EXPECT_NE(why.find("size differs"), std::string::npos) << why;
    other = ref;
    other.fd = 1 << 20;  // no such descriptor in the owner: another host's pid, say
    EXPECT_FALSE(Segment::open(other, &why));
    EXPECT_NE(why.find("/proc/"), std::string::npos) << why;
    EXPECT_FALSE(Segment::open(SegmentRef{}, &why));
  }
  // The owner's end is gone (as when it exits): the memory lives while it is mapped, and nothing
  // can open it any more.
  EXPECT_EQ(opened->data()[2], 1.0f);
  EXPECT_EQ(opened->data()[7], -1.0f);
  std::string why;
  EXPECT_FALSE(Segment::open(ref, &why));
}

// The stamps (comm/shm.h): zero while a part is being written, then a value the part never had
// before, seen the same through another mapping; each part has its own.
TEST(SharedMemory, StampsNameOneCompleteWriteOfEachPart) {
  using covar::comm::detail::Segment;
  Segment own = Segment::create("covar-test", 64);
  std::string why;
  const std::optional<Segment> seen = Segment::open(own.ref(), &why);
  ASSERT_TRUE(seen) << why;
  EXPECT_EQ(seen->stamp(0), 0u);  // never written
  EXPECT_EQ(seen->stamp(1), 0u);
  own.begin_write(0);
  own.data()[0] = 1.0f;
  const uint64_t a = own.end_write(0);
  EXPECT_NE(a, 0u);
  EXPECT_EQ(seen->stamp(0), a);
  EXPECT_EQ(seen->stamp(1), 0u);
  own.begin_write(1);
  const uint64_t b = own.end_write(1);
  EXPECT_EQ(seen->stamp(0), a);  // part 0 untouched
  EXPECT_EQ(seen->stamp(1), b);
  own.begin_write(0);  // part 0 rewritten: a reader holding stamp a no longer finds it
  EXPECT_EQ(seen->stamp(0), 0u);
  own.data()[0] = 2.0f;
  const uint64_t c = own.end_write(0);
  EXPECT_EQ(seen->stamp(0), c);
  EXPECT_NE(c, a);
  EXPECT_NE(c, b);
  EXPECT_EQ(seen->data()[0], 2.0f);
}

// Another user on the host cannot open a run's segments: the kernel lets /proc/PID/fd/FD be opened
// only by processes that may ptrace its owner (docs/protocol.md, "Same-host bulk path"). Needs root,
// to become another user (CI runs as root).
TEST(SharedMemory, AnotherUserCannotOpenTheSegments) {
  if (::geteuid() != 0) GTEST_SKIP() << "needs root, to run a child as another user (CI runs as root)";
  using covar::comm::detail::Segment;
  Segment own = Segment::create("covar-test", 1000);
  std::string why;
  ASSERT_TRUE(Segment::open(own.ref(), &why)) << why;  // this user (root) can
  const pid_t child = ::fork();
  ASSERT_GE(child, 0);
  if (child == 0) {
    // nobody: exit 0 when it cannot open the segment, 1 when it can, 2 when it cannot drop root.
    if (::setgid(65534) != 0 || ::setuid(65534) != 0) ::_exit(2);
    std::string reason;
    ::_exit(Segment::open(own.ref(), &reason) ? 1 : 0);
  }
  int status = 0;
  ASSERT_EQ(::waitpid(child, &status, 0), child);
  ASSERT_TRUE(WIFEXITED(status));
  EXPECT_EQ(WEXITSTATUS(status), 0) << "another user opened the segment (1) or could not become one (2)";
}
