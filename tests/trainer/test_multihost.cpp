// A run across hosts, for real: Linux network namespaces joined through a bridge by veth pairs,
// each namespace a "host" with its own network stack and a 10.250.0.x address (issue 18 item 4,
// issue 16 item 7). The coordinator listens in one (`covar train --listen`), workers join from two
// others with nothing but a copy of the join file (one finds the data at the coordinator's path,
// one regenerates it with --data), one worker is SIGKILLed mid-run and started again on its host,
// and the weights are bit for bit those of `--workers 0`. A second run shapes every link (1 Gbit/s,
// 0.5 ms, 0.1% loss: tc netem where the kernel has it, else a tc token bucket for the rate and
// link_hub, netem in user space, for the delay and the loss) and has an outsider in a fourth
// namespace, which knows the domain and partition but not the secret, try to join, read and
// inject: it gets nothing.
//
// Needs root and iproute2 (CI runs as root); skipped with the reason otherwise. Every namespace
// is this test process's own (named after its PID) and removed in TearDown, so concurrent runs
// cannot see each other's traffic and nothing leaves the machine.
#include <gtest/gtest.h>
#include <unistd.h>
#include <nlohmann/json.hpp>

#include <chrono>
#include <csignal>
#include <filesystem>
#include <fstream>
#include <map>
#include <regex>
#include <thread>

#include "testing/process.h"

namespace {
namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

const std::string kCovar = COVAR_BINARY;
const std::string kPeer = COMM_PEER_EXE;
const std::string kLinkHub = LINK_HUB_EXE;
const std::string kTiny = std::string(COVAR_SOURCE_DIR) + "/configs/tiny.toml";

std::string read(const fs::path& p) {
  return covar::testing::read_file(p);
}

std::string find_ip() {
  for (const char* p : {"/usr/sbin/ip", "/sbin/ip", "/usr/bin/ip", "/bin/ip"})
    if (::access(p, X_OK) == 0) return p;
  return "";
}

class MultiHost : public ::testing::Test {
 protected:
  static void SetUpTestSuite() { covar::testing::become_subreaper(); }

  void SetUp() override {
    if (::geteuid() != 0) GTEST_SKIP() << "creating network namespaces needs root (CI runs as root)";
    ip_ = find_ip();
    if (ip_.empty()) GTEST_SKIP() << "no `ip` (iproute2) on this machine";
    dir_ = covar::testing::temp_dir("multihost");
    tag_ = "cv" + std::to_string(::getpid() % 100000);  // interface names have at most 15 characters
    hub_ = tag_ + "hub";
    if (ip({"netns", "add", hub_}) != 0) GTEST_SKIP() << "cannot create a network namespace here: " << read(log());
    made_.push_back(hub_);
    ASSERT_EQ(ip({"-n", hub_, "link", "add", "br0", "type", "bridge"}), 0) << read(log());
    ASSERT_EQ(ip({"-n", hub_, "link", "set", "br0", "up"}), 0) << read(log());
  }

  void TearDown() override {
    if (hub_pid_ > 0 && !covar::testing::has_exited(hub_pid_)) ::kill(hub_pid_, SIGTERM);  // a test that stopped early
    covar::testing::reap_children();
    for (const auto& ns : made_) ip({"netns", "del", ns});  // its veth ends go with it
    if (!dir_.empty() && !HasFailure()) fs::remove_all(dir_);
  }

  fs::path log() const { return dir_ / "ip.txt"; }
  int ip(const std::vector<std::string>& args) {
    return covar::testing::wait_process(covar::testing::spawn_process(ip_, args, log()), 30, "ip");
  }

  // A "host": namespace NAME with lo up and one veth end, address 10.250.0.N/24, on the bridge.
  std::string host(const std::string& name, int n) {
    const std::string ns = tag_ + name, here = tag_ + name, there = tag_ + name + "b";
    EXPECT_EQ(ip({"netns", "add", ns}), 0) << read(log());
    made_.push_back(ns);
    EXPECT_EQ(ip({"link", "add", here, "type", "veth", "peer", "name", there}), 0) << read(log());
    EXPECT_EQ(ip({"link", "set", here, "netns", ns}), 0) << read(log());
    EXPECT_EQ(ip({"link", "set", there, "netns", hub_}), 0) << read(log());
    if (bridged_)
      EXPECT_EQ(ip({"-n", hub_, "link", "set", there, "master", "br0", "up"}), 0) << read(log());
    else
      EXPECT_EQ(ip({"-n", hub_, "link", "set", there, "up"}), 0) << read(log());
    ports_.push_back(there);
    EXPECT_EQ(ip({"-n", ns, "addr", "add", "10.250.0." + std::to_string(n) + "/24", "dev", here}), 0) << read(log());
    EXPECT_EQ(ip({"-n", ns, "link", "set", here, "up"}), 0) << read(log());
    EXPECT_EQ(ip({"-n", ns, "link", "set", "lo", "up"}), 0) << read(log());
    ifname_[ns] = here;
    return ns;
  }

  // True when this kernel has netem (tried on the hub's bridge, then removed).
  bool have_netem() {
    if (ip({"netns", "exec", hub_, "tc", "qdisc", "add", "dev", "br0", "root", "netem", "delay", "1ms"}) != 0)
      return false;
    ip({"netns", "exec", hub_, "tc", "qdisc", "del", "dev", "br0", "root"});
    return true;
  }
  // Shapes the host's link: netem, 1 Gbit/s with 0.5 ms and 0.1% loss, or (netem = false) a token
  // bucket at 1 Gbit/s, the delay and the loss being link_hub's (start_hub).
  void shape(const std::string& ns, bool netem) {
    const std::string dev = ifname_.at(ns);
    if (netem)
      EXPECT_EQ(ip({"netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "netem", "rate", "1gbit", "delay",
                    "0.5ms", "loss", "0.1%"}),
                0)
          << read(log());
    else
      EXPECT_EQ(ip({"netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "tbf", "rate", "1gbit", "burst",
                    "256kb", "latency", "50ms"}),
                0)
          << read(log());
  }
  // link_hub in the hub namespace over the hosts' unbridged ends: every frame delayed by 0.5 ms,
  // one in 1000 dropped. Returns its PID once it has opened every port.
  pid_t start_hub() {
    std::vector<std::string> args = {"--delay-us", "500", "--loss-one-in", "1000",
                                     "--seed",     "1",   "--stats",       (dir_ / "hub-stats.txt").string()};
    args.insert(args.end(), ports_.begin(), ports_.end());
    const pid_t h = in(hub_, kLinkHub, args, dir_ / "hub.txt");
    EXPECT_TRUE(wait_for_text(dir_ / "hub.txt", "ready", h, 30)) << read(dir_ / "hub.txt");
    return hub_pid_ = h;
  }

  // Polls process pid's output file until it holds `text`; false if pid exits or s seconds pass.
  bool wait_for_text(const fs::path& out, const std::string& text, pid_t pid, int s) {
    const auto deadline = Clock::now() + std::chrono::seconds(s);
    while (read(out).find(text) == std::string::npos && Clock::now() < deadline && !covar::testing::has_exited(pid))
      std::this_thread::sleep_for(std::chrono::milliseconds(10));  // polling a file the process writes
    return read(out).find(text) != std::string::npos;
  }

  pid_t in(const std::string& ns, const std::string& exe, const std::vector<std::string>& args, const fs::path& out,
           const std::vector<std::string>& env = {}) {
    std::vector<std::string> a = {"netns", "exec", ns, exe};  // ip execs exe: the PID is exe's
    a.insert(a.end(), args.begin(), args.end());
    return covar::testing::spawn_process(ip_, a, out, env);
  }

  int wait(pid_t pid, double s = 240) { return covar::testing::wait_process(pid, s, "process"); }

  std::string weights_hash(const fs::path& stage_dir) {
    const fs::path out = dir_ / "inspect.txt";
    EXPECT_EQ(wait(covar::testing::spawn_process(kCovar, {"ckpt", "inspect", stage_dir.string()}, out)), 0)
        << read(out);
    std::smatch m;
    const std::string text = read(out);
    return std::regex_search(text, m, std::regex("weights_hash: ([0-9a-f]+)")) ? m[1].str() : "";
  }
  std::pair<std::string, std::string> final_hashes(const fs::path& run) {
    return {weights_hash(run / "stages" / "cotrain"), weights_hash(run / "stages" / "refine")};
  }

  fs::path reference(const std::vector<std::string>& overrides = {}) {
    const fs::path ref = dir_ / "ref";
    std::vector<std::string> args = {"train", kTiny, "--workers", "0", "--run-dir", ref.string(), "--no-eval"};
    args.insert(args.end(), overrides.begin(), overrides.end());
    EXPECT_EQ(wait(covar::testing::spawn_process(kCovar, args, dir_ / "ref.txt")), 0) << read(dir_ / "ref.txt");
    return ref;
  }

  // Waits for the coordinator's join file (polling a file the coordinator writes once).
  nlohmann::json join_file(const fs::path& run, pid_t coord) {
    const auto deadline = Clock::now() + std::chrono::seconds(60);
    while (!fs::exists(run / "join.json") && Clock::now() < deadline && !covar::testing::has_exited(coord))
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    EXPECT_TRUE(fs::exists(run / "join.json"));
    return nlohmann::json::parse(read(run / "join.json"));
  }

  // A copy of the join file on "another host" (its own directory, where its logs go).
  fs::path copy_join(const fs::path& run, const std::string& host) {
    const fs::path d = dir_ / host;
    fs::create_directories(d);
    fs::copy_file(run / "join.json", d / "join.json", fs::copy_options::overwrite_existing);
    return d / "join.json";
  }

  std::string ip_, tag_, hub_;
  fs::path dir_;
  std::vector<std::string> made_;
  std::map<std::string, std::string> ifname_;
  bool bridged_ = true;             // host() puts the hub's end on br0; else link_hub joins them
  std::vector<std::string> ports_;  // the hub's ends of the hosts' links
  pid_t hub_pid_ = -1;              // link_hub, while it runs
};

TEST_F(MultiHost, WorkersOnOtherHostsMatchTheInProcessRunThroughAKill) {
  const fs::path ref = reference();
  const std::string c = host("c", 1), w1 = host("w1", 2), w2 = host("w2", 3);
  const fs::path run = dir_ / "run";
  // dds.peers: the workers' hosts, so that the workers find each other and reduce along their
  // chain across the links (the join file carries the list).
  const pid_t coord = in(c, kCovar,
                         {"train", kTiny, "--workers", "0", "--listen", "10.250.0.1", "--run-dir", run.string(),
                          "--no-eval", "train.min_workers=2", R"(dds.peers=["10.250.0.2","10.250.0.3"])",
                          // The namespaces share this kernel: without this the workers would map the
                          // coordinator's memory (the same-host bulk path) instead of using the links.
                          "dds.shared_memory=false"},
                         dir_ / "c.txt");
  const auto j = join_file(run, coord);
  EXPECT_EQ(j.at("coordinator").get<std::string>(), "10.250.0.1");
  EXPECT_EQ(j.at("peers"), nlohmann::json::parse(R"(["10.250.0.2","10.250.0.3"])"));
  // Worker 0 reads the data at the coordinator's path and is killed in the middle of step 5;
  // worker 1 regenerates the dataset on its host and checks it against the coordinator's hash.
  const pid_t a = in(w1, kCovar, {"worker", "--join", copy_join(run, "w1").string(), "--worker-id", "0"},
                     dir_ / "w1.txt", {"COVAR_FAULT_KILL_WORKER=0:5"});
  const pid_t b = in(w2, kCovar,
                     {"worker", "--join", copy_join(run, "w2").string(), "--worker-id", "1", "--data",
                      (dir_ / "w2" / "data").string()},
                     dir_ / "w2.txt");
  // Its shards of step 5 are redone by worker 1; below train.min_workers = 2 the run waits, and
  // the user starts the worker on that host again (the kill hook fires once: its marker is in
  // that host's logs).
  EXPECT_EQ(wait(a), 128 + SIGKILL) << read(dir_ / "w1.txt");
  const pid_t a2 = in(w1, kCovar, {"worker", "--join", (dir_ / "w1" / "join.json").string()}, dir_ / "w1b.txt",
                      {"COVAR_FAULT_KILL_WORKER=0:5"});
  EXPECT_EQ(wait(coord), 0) << read(dir_ / "c.txt");
  EXPECT_EQ(wait(a2), 0) << read(dir_ / "w1b.txt");
  EXPECT_EQ(wait(b), 0) << read(dir_ / "w2.txt");
  EXPECT_EQ(final_hashes(ref), final_hashes(run));
  const std::string w2out = read(dir_ / "w2.txt");
  EXPECT_NE(w2out.find("towards 10.250.0.1"), std::string::npos) << w2out;
  EXPECT_NE(w2out.find(ifname_.at(w2) + " 10.250.0.3"), std::string::npos) << w2out;
  EXPECT_NE(w2out.find("(generated here, content hash " + j.at("data").at("hash").get<std::string>() + ")"),
            std::string::npos)
      << w2out;
  const std::string cout = read(dir_ / "c.txt");
  EXPECT_NE(cout.find("worker 0 is gone"), std::string::npos) << cout;
  // The chain worked across hosts: no "cannot reach", and steps that took one gradient in (the
  // step of the kill was collected shard by shard).
  EXPECT_EQ(cout.find("cannot reach"), std::string::npos) << cout;
  int chained = 0, steps = 0;
  std::ifstream m(run / "metrics.jsonl");
  for (std::string line; std::getline(m, line);) {
    const auto l = nlohmann::json::parse(line);
    if (!l.contains("bytes_grads_in") || l.value("stage", "") == "refine") continue;
    ++steps;
    chained += l["bytes_grads_in"].get<int64_t>() == l["bytes_params_out"].get<int64_t>();
  }
  EXPECT_GE(chained, steps - 2) << steps;
  EXPECT_GT(steps, 0);
}

TEST_F(MultiHost, ShapedLinksStillMatchAndAnOutsiderOnTheNetworkGetsNothing) {
  // 150 co-training steps: the run is still on when the outsider injects.
  const std::string longer = "stages.cotrain.steps=150";
  const fs::path ref = reference({longer});
  const bool netem = have_netem();
  bridged_ = netem;
  const std::string c = host("c", 1), w1 = host("w1", 2), x = host("x", 4);
  for (const auto& ns : {c, w1, x}) shape(ns, netem);
  const pid_t hub = netem ? -1 : start_hub();
  const std::string shaping =
      netem ? "netem 1gbit 0.5ms 0.1%" : "tbf 1gbit, link_hub 0.5 ms 0.1% (this kernel has no netem)";
  RecordProperty("shaping", shaping);
  const fs::path run = dir_ / "run";
  const pid_t coord = in(c, kCovar,
                         {"train", kTiny, "--workers", "0", "--listen", "10.250.0.1", "--run-dir", run.string(),
                          "--no-eval", "train.min_workers=1", longer, "dds.shared_memory=false"},
                         dir_ / "c.txt");
  const auto j = join_file(run, coord);
  // The outsider is in place before the worker joins: the coordinator waits for one worker.
  const fs::path hout = dir_ / "x.txt";
  const pid_t h = in(x, kPeer,
                     {"hostile", j.at("run_id").get<std::string>(), "0123456789abcdef0123456789abcdef",
                      "domain=" + std::to_string(j.at("domain_id").get<int>()),
                      "lease_ms=" + std::to_string(j.at("lease_ms").get<int>()), "coordinator=10.250.0.1", "forge=0",
                      "exit=1", "grad_wait_ms=300"},
                     hout);
  wait_for_text(hout, "join: ", h, 60);  // the outsider has tried to join (its output says what it got, below)
  const pid_t a = in(w1, kCovar, {"worker", "--join", copy_join(run, "w1").string()}, dir_ / "w1.txt");
  EXPECT_EQ(wait(h, 180), 0) << read(hout);
  EXPECT_EQ(wait(coord), 0) << read(dir_ / "c.txt");
  EXPECT_EQ(wait(a), 0) << read(dir_ / "w1.txt");
  EXPECT_EQ(final_hashes(ref), final_hashes(run)) << shaping;
  if (hub > 0) {  // the delay and the loss happened: the run matched through DDS's retransmissions
    ASSERT_EQ(::kill(hub, SIGTERM), 0);
    EXPECT_EQ(wait(hub, 30), 0) << read(dir_ / "hub.txt");
    const std::string stats = read(dir_ / "hub-stats.txt");
    RecordProperty("hub", stats);
    std::smatch m;
    ASSERT_TRUE(std::regex_search(
        stats, m,
        std::regex("frames ([0-9]+) dropped ([0-9]+) held_us_min ([0-9]+) held_us_max ([0-9]+) send_errors ([0-9]+)")))
        << stats;
    EXPECT_GT(std::stoll(m[1].str()), 10000) << stats;  // the run's traffic went through the hub
    EXPECT_GT(std::stoll(m[2].str()), 0) << stats;      // and lost some of it
    EXPECT_GE(std::stoll(m[3].str()), 500) << stats;    // every frame it sent on was held the delay
    EXPECT_EQ(m[5].str(), "0") << stats;
  }
  const std::string said = read(hout);
  // It was refused, could not open what it captured, and what it sent was dropped.
  EXPECT_NE(said.find("join: the Join does not open: wrong run secret"), std::string::npos) << said;
  EXPECT_TRUE(std::regex_search(said, std::regex("params captured [1-9][0-9]* bytes, opened 0"))) << said;
  // Discovery is unicast to the coordinator only, so the worker never learns of the outsider and
  // sends it nothing: there is no gradient to capture on the network (on one host there is).
  EXPECT_NE(said.find("grad captured 0"), std::string::npos) << said;
  EXPECT_NE(said.find("grad injected"), std::string::npos) << said;
  const std::string clog = read(run / "logs" / "coordinator.log");
  EXPECT_NE(clog.find("unknown_sender 1 stale 0 future 0 duplicate 0 unassigned 0 malformed 0 bad_checksum 0 "
                      "bad_seal 0 replayed 0 joins_refused 1"),
            std::string::npos)
      << clog;
}

}  // namespace

// What a joining worker is checked for, on loopback (no root): the build fingerprint and the data.
class JoinChecks : public ::testing::Test {
 protected:
  static void SetUpTestSuite() { covar::testing::become_subreaper(); }
  void SetUp() override { dir_ = covar::testing::temp_dir("joinchecks"); }
  void TearDown() override {
    covar::testing::reap_children();
    if (!HasFailure()) fs::remove_all(dir_);
  }
  pid_t covar(const std::vector<std::string>& args, const std::string& out, const std::vector<std::string>& env = {}) {
    return covar::testing::spawn_process(kCovar, args, dir_ / out, env);
  }
  int wait(pid_t p) { return covar::testing::wait_process(p, 240, "covar"); }
  // A coordinator that takes workers from "elsewhere" (dds.listen on loopback, no local workers).
  pid_t coordinator(const fs::path& run, const std::vector<std::string>& extra = {}) {
    std::vector<std::string> a = {"train", kTiny,       "--workers",  "0",        "--listen",
                                  "lo",    "--run-dir", run.string(), "--no-eval"};
    a.insert(a.end(), extra.begin(), extra.end());
    const pid_t c = covar(a, "c.txt");
    const auto deadline = Clock::now() + std::chrono::seconds(60);
    while (!fs::exists(run / "join.json") && Clock::now() < deadline && !covar::testing::has_exited(c))
      std::this_thread::sleep_for(std::chrono::milliseconds(20));  // polling a file the coordinator writes once
    EXPECT_TRUE(fs::exists(run / "join.json")) << read(dir_ / "c.txt");
    return c;
  }
  fs::path dir_;
};

TEST_F(JoinChecks, AnotherBuildOrOtherDataIsRefusedWithOneLineAndTheRunGoesOn) {
  const fs::path run = dir_ / "run";
  const pid_t c = coordinator(run);
  // Another build: the coordinator's sealed refusal names the field that differs; at once, not
  // after the grace a clear refusal gets.
  const std::string other =
      "version=0.0.9\ncommit=0123456789ab\ncompiler=gcc 1.0.0\nflags=x\nisa=x86-64\neigen=3.3.0\n";
  const auto t0 = Clock::now();
  EXPECT_EQ(wait(covar({"worker", "--join", run.string()}, "fake.txt", {"COVAR_FAULT_BUILD_FINGERPRINT=" + other})), 1);
  EXPECT_LT(Clock::now() - t0, std::chrono::seconds(20));
  const std::string fake = read(dir_ / "fake.txt");
  EXPECT_NE(fake.find("the coordinator refused this worker: another build"), std::string::npos) << fake;
  EXPECT_NE(fake.find("commit "), std::string::npos) << fake;
  EXPECT_NE(fake.find(" vs 0123456789ab"), std::string::npos) << fake;
  EXPECT_NE(fake.find("eigen 3.4"), std::string::npos) << fake;
  // Other data at --data: refused before it joins, naming both hashes.
  const fs::path mine = dir_ / "other-data";
  ASSERT_EQ(wait(covar({"data", "generate", "--out", mine.string(), "--episodes", "1", "--seed", "7"}, "gen.txt")), 0)
      << read(dir_ / "gen.txt");
  EXPECT_EQ(wait(covar({"worker", "--join", run.string(), "--data", mine.string()}, "data.txt")), 1);
  const std::string data = read(dir_ / "data.txt");
  EXPECT_NE(data.find("is not the coordinator's (content hash"), std::string::npos) << data;
  EXPECT_EQ(std::count(data.begin(), data.end(), '\n'), 1) << data;
  // A real worker: the run finishes.
  EXPECT_EQ(wait(covar({"worker", "--join", run.string()}, "good.txt")), 0) << read(dir_ / "good.txt");
  EXPECT_EQ(wait(c), 0) << read(dir_ / "c.txt");
  EXPECT_FALSE(fs::exists(run / "build-mismatches.jsonl"));
}

TEST_F(JoinChecks, AnotherBuildAdmittedByTheFlagIsRecordedAndReported) {
  const fs::path run = dir_ / "run";
  const pid_t c = coordinator(run, {"--accept-build-mismatch"});
  const std::string other = "version=0.0.9\n";
  EXPECT_EQ(wait(covar({"worker", "--join", run.string()}, "w.txt", {"COVAR_FAULT_BUILD_FINGERPRINT=" + other})), 0)
      << read(dir_ / "w.txt");
  EXPECT_EQ(wait(c), 0) << read(dir_ / "c.txt");
  const std::string rec = read(run / "build-mismatches.jsonl");
  const auto j = nlohmann::json::parse(rec.substr(0, rec.find('\n')));
  EXPECT_EQ(j.at("worker").get<int>(), 0);
  EXPECT_NE(j.at("difference").get<std::string>().find("version 0.1.0 vs 0.0.9"), std::string::npos) << rec;
  EXPECT_NE(read(dir_ / "c.txt").find("results are no longer guaranteed bit for bit"), std::string::npos);
  ASSERT_EQ(wait(covar({"report", run.string()}, "r.txt")), 0) << read(dir_ / "r.txt");
  EXPECT_NE(read(run / "report.html").find("id=\"build-mismatches\""), std::string::npos);
}
