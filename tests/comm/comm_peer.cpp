// A child process for the comm tests: a worker (or a small coordinator) of a run.
//
//   comm_peer MODE RUN_ID TOKEN [key=value ...]
//
// Modes:
//   join         join, then wait for stop (exit 0) or coordinator gone (4); refused: exit 3
//   worker       join; per assignment receive parameters, send gradient(shard) = params + shard
//   hang         join, then only wait (the test kills it)
//   coordinator  a 3-step run with one worker; exits 0 if every gradient is right and nothing
//                was dropped
//   hostile      an outsider with TOKEN as its guess at the secret (tests/comm/hostile.h): forges
//                replies to the first Join it sees, then tries to join, eavesdrops a parameter
//                chunk (to the file capture=PATH), captures, injects and replays a gradient
//                chunk; prints a line per attempt, then idles until killed
//   stall        an outsider whose readers of the coordinator's topics never acknowledge
// Options: lease_ms=N chunk_bytes=N domain=N inject=1 (worker: also sends bad chunks) params=N
//          shards=N bench=1 (worker: returns the parameters as the gradient, for comm_bench)
//          allow_duplicates=1 allow_stale=1 (worker: those drops are not a failure)
//          dds=FILE (DDS XML) coordinator=ADDR (its address on another host) tune_malloc=0
//          max_blocking_ms=N
//          forged=1 (worker: expects forged replies to its Join, counted as bad_seal, and
//          nothing else dropped) forge=0 (hostile: skip the forged replies) exit=1 (hostile:
//          exit 0 after the replay instead of idling) fold=1 (hostile: also capture, replay and
//          forge chunks of the workers' chain on covar_fold_1 and _2) grad_wait_ms=N (hostile: how long to wait
//          for a worker's gradient to capture)
// Exit codes: 0 ok, 2 usage, 3 refused, 4 coordinator gone, 5 timeout, 6 wrong data/counters.
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <map>
#include <string>
#include <vector>

#include "comm/comm.h"
#include "comm/hostile.h"
#include "comm/inject.h"
#include "core/error.h"
#include "core/log.h"

using namespace covar;
using namespace covar::comm;

namespace {

std::map<std::string, std::string> opts;
long opt(const char* k, long def) {
  auto it = opts.find(k);
  return it == opts.end() ? def : std::strtol(it->second.c_str(), nullptr, 10);
}

const Millis kWait{30000};

ShardLoss loss_for(uint32_t shard) {
  ShardLoss l;
  l.sum = {shard + 0.5, 2.0 * shard, 0, 0};
  l.count = {1, 2, 0, 0};
  l.compute_seconds = 0.25 + shard;  // travels with the statistics (protocol version 2)
  return l;
}

void fill_grad(std::span<const float> params, uint32_t shard, std::vector<float>& g) {
  for (size_t i = 0; i < params.size(); ++i) g[i] = params[i] + static_cast<float>(shard);
}

// Every kind of bad gradient chunk, once, around the real gradient of `shard` at `step`.
void inject_bad(WorkerLink& w, const CommConfig& cfg, const Admission& adm, uint64_t step, uint32_t shard,
                uint64_t version, const std::vector<float>& g) {
  inject::GradChunkFields f;
  f.run_id = cfg.run_id;
  f.step = step;
  f.shard = shard;
  f.chunk = 0;
  f.chunk_count = static_cast<uint32_t>((adm.param_count + adm.chunk_floats - 1) / adm.chunk_floats);
  f.worker_id = adm.worker_id;
  f.param_version = version;
  f.total_floats = adm.param_count;
  f.payload.assign(g.begin(), g.begin() + static_cast<ptrdiff_t>(std::min(adm.chunk_floats, g.size())));
  f.loss = loss_for(shard);
  auto send = [&](auto mutate) {
    inject::GradChunkFields b = f;
    mutate(b);
    inject::send_grad_chunk(w, b);
  };
  send([](auto& b) { b.run_id = "someone-else"; });  // foreign_run
  send([](auto& b) { b.step -= 1; });                // stale
  send([](auto& b) { b.step += 1; });                // future
  send([](auto& b) { b.worker_id += 100; });         // unknown_sender
  send([](auto& b) { b.corrupt_checksum = true; });  // bad_checksum
  send([](auto& b) { b.chunk = b.chunk_count; });    // malformed (index)
  send([](auto& b) { b.payload.pop_back(); });       // malformed (size)
  send([](auto& b) { b.shard = b.shard + 1; });      // unassigned (shard+1 is not ours)
}

int run_worker(const std::string& mode, const CommConfig& cfg) {
  WorkerLink w(cfg, WorkerOptions{1, static_cast<int32_t>(opt("id", -1))});
  Admission adm;
  try {
    adm = w.join(kWait);
  } catch (const Error& e) {
    std::fprintf(stderr, "comm_peer: %s\n", e.what());
    return std::strstr(e.what(), "refused") ? 3 : 5;
  }
  std::printf("admitted %u\n", adm.worker_id);
  std::fflush(stdout);
  std::vector<float> params(adm.param_count), grad(adm.param_count);
  // table=N: a stage-table buffer of N floats; an assignment that names a table version gets
  // params[i] + shard + table[i % N] back.
  std::vector<float> table(static_cast<size_t>(opt("table", 0)));
  w.attach_table(table);
  w.attach_parameters(params);
  bool injected = false;
  for (;;) {
    WorkerEvent e = w.next(mode == "hang" ? Millis(600000) : kWait);
    switch (e.kind) {
      case WorkerEvent::Kind::none:
        return 5;
      case WorkerEvent::Kind::coordinator_gone:
        return 4;
      case WorkerEvent::Kind::control:
        if (opt("forged", 0)) {
          const Counters& k = w.counters();
          std::printf("worker counters: bad_seal %lu, total %lu\n", (unsigned long)k.bad_seal,
                      (unsigned long)k.total());
          return k.bad_seal >= 1 && k.total() == k.bad_seal ? 0 : 6;
        }
        // allow_duplicates=1: a vector published again for a late worker is dropped as a duplicate;
        // allow_stale=1: chunks of a version dropped unfinished (CoordinatorLink::drop_staged) that
        // are read after the next version's are dropped as stale.
        if (const Counters& k = w.counters();
            k.total() != (opt("allow_duplicates", 0) ? k.duplicate : 0) + (opt("allow_stale", 0) ? k.stale : 0)) {
          std::printf("worker counters: stale %lu, duplicate %lu, total %lu\n", (unsigned long)k.stale,
                      (unsigned long)k.duplicate, (unsigned long)k.total());
          std::fflush(stdout);
          return 6;
        }
        return 0;
      case WorkerEvent::Kind::assignment: {
        const Assignment& a = e.assignment;
        ParamStatus st = w.receive_parameters(a.param_version, params, kWait);
        if (st == ParamStatus::coordinator_gone) return 4;
        if (st != ParamStatus::complete) return 5;
        // this version's size (stages differ); the gradient has the same size here
        const size_t n = w.parameters_floats();
        const std::span<const float> p = w.parameters();  // in `params`, or the coordinator's shared memory
        std::span<float> g(grad.data(), n);
        if (a.table_version != 0 && w.table_version() != int64_t(a.table_version)) {
          st = w.receive_table(a.table_version, table, kWait);
          if (st == ParamStatus::coordinator_gone) return 4;
          if (st != ParamStatus::complete || w.table_floats() != table.size() || table.empty()) return 5;
        }
        for (uint32_t sh : a.shards) {
          if (opt("bench", 0)) {  // transfer benchmark: the parameters go back untouched
            // shard 1: only the first float (measures the parameter direction alone)
            w.send_gradient(a.step, sh, a.param_version, sh == 1 ? p.first(1) : p, loss_for(sh));
            continue;
          }
          fill_grad(p, sh, grad);
          if (a.table_version != 0)
            for (size_t i = 0; i < n; ++i) grad[i] += table[i % table.size()];
          bool inj = opt("inject", 0) && !injected;
          if (inj) inject_bad(w, cfg, adm, a.step, sh, a.param_version, grad);
          w.send_gradient(a.step, sh, a.param_version, g, loss_for(sh));
          if (inj) {  // a second copy of the whole shard: every chunk is a duplicate
            w.send_gradient(a.step, sh, a.param_version, g, loss_for(sh));
            injected = true;
          }
        }
        break;
      }
    }
  }
}

int run_coordinator(const CommConfig& cfg) {
  const size_t P = static_cast<size_t>(opt("params", 300000));
  const uint32_t S = static_cast<uint32_t>(opt("shards", 3));
  CoordinatorLink c(cfg, CoordinatorOptions{P, S, "model = \"tiny\"\n"});
  auto ws = c.wait_for_workers(1, kWait);
  if (ws.empty()) return 5;
  std::vector<float> params(P), expect(P);
  for (uint64_t step = 1; step <= 3; ++step) {
    for (size_t i = 0; i < P; ++i) params[i] = static_cast<float>((i * 7 + step * 13) % 1000) * 0.001f;
    c.publish_parameters(step, params);
    c.begin_step(step);
    std::vector<uint32_t> all(S);
    for (uint32_t s = 0; s < S; ++s) all[s] = s;
    if (!c.assign(ws[0].worker_id, 0, step, all)) return 6;
    uint32_t done = 0;
    auto deadline = std::chrono::steady_clock::now() + kWait;
    while (done < S) {
      if (std::chrono::steady_clock::now() > deadline) return 5;
      auto ev = c.poll(Millis(1000));
      if (!ev.gone.empty()) return 4;
      for (auto& sg : ev.shards) {
        fill_grad(params, sg.shard, expect);
        if (std::memcmp(expect.data(), sg.grad.data(), P * sizeof(float)) != 0) return 6;
        if (!(sg.loss == loss_for(sg.shard))) return 6;
        ++done;
      }
    }
  }
  c.send_control(ControlKind::stop, 3);
  if (c.counters().total() != 0 || c.counters().joins_refused != 0) {
    std::fprintf(stderr, "comm_peer coordinator: %lu messages dropped\n", (unsigned long)c.counters().total());
    return 6;
  }
  // Stay until the worker has left, so it sees the stop, not the coordinator going away.
  auto deadline = std::chrono::steady_clock::now() + kWait;
  while (!c.workers().empty() && std::chrono::steady_clock::now() < deadline) c.poll(Millis(1000));
  return 0;
}

void say(const std::string& line) {
  std::printf("%s\n", line.c_str());
  std::fflush(stdout);
}

int run_hostile(const CommConfig& cfg) {
  hostile::Peer h(cfg);
  say("hostile up");
  // 1. A worker that joins now sees this peer before any coordinator: forge it a welcome.
  if (opt("forge", 1)) say(fmt::format("forged {}", h.forge_join_replies(kWait, 1)));
  // 2. Join with a guessed secret.
  auto deadline = std::chrono::steady_clock::now() + kWait;
  while (!h.sees_coordinator() && std::chrono::steady_clock::now() < deadline) h.capture_param_chunk(Millis(50));
  say("join: " + h.join(Millis(5000)));
  // 3. Eavesdrop on the parameters.
  bool opened = true;
  std::vector<uint8_t> p = h.capture_param_chunk(kWait, &opened);
  if (opts.count("capture")) {
    FILE* f = std::fopen(opts["capture"].c_str(), "wb");
    if (f) {
      std::fwrite(p.data(), 1, p.size(), f);
      std::fclose(f);
    }
  }
  say(fmt::format("params captured {} bytes, opened {}", p.size(), opened ? 1 : 0));
  // 4. Gradients: capture one, inject one of its own, replay the captured one.
  const bool got = h.capture_grad_chunk(Millis(opt("grad_wait_ms", kWait.count())));
  say(fmt::format("grad captured {}", got ? 1 : 0));
  h.inject_grad_chunk(0, 0, 16);
  say("grad injected");
  if (got) h.replay_grad_chunk();
  // 5. The workers' chain: capture a chunk of a sum on its way to worker 1, write it again to
  //    worker 1 and to worker 2, and write forged ones to both.
  //    Only with fold=1 (a run whose workers reduce).
  if (opt("fold", 0)) {
    const bool fold = h.capture_fold_chunk(1, Millis(opt("grad_wait_ms", kWait.count())));
    say(fmt::format("fold captured {}", fold ? 1 : 0));
    for (uint32_t to : {1u, 2u}) h.inject_fold_chunk(to, 0, 16);
    if (fold) h.replay_fold_chunk();
    say("fold replayed");
  }
  say("grad replayed");
  if (opt("exit", 0)) return 0;
  for (;;) h.capture_param_chunk(Millis(60000));  // keeps its readers drained until killed
}

int run_stall(const CommConfig& cfg) {
  hostile::Peer h(cfg);
  h.stall_readers();
  say("stalling");
  for (;;) h.capture_param_chunk(Millis(60000));
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 4) {
    std::fprintf(stderr, "usage: comm_peer MODE RUN_ID TOKEN [key=value ...]\n");
    return 2;
  }
  std::string mode = argv[1];
  for (int i = 4; i < argc; ++i) {
    std::string kv = argv[i];
    auto eq = kv.find('=');
    if (eq == std::string::npos) return 2;
    opts[kv.substr(0, eq)] = kv.substr(eq + 1);
  }
  init_logging("comm_peer", "", false);
  spdlog::set_level(spdlog::level::warn);
  CommConfig cfg;
  cfg.run_id = argv[2];
  cfg.join_token = argv[3];
  cfg.lease_ms = static_cast<int>(opt("lease_ms", 0));
  cfg.chunk_bytes = static_cast<size_t>(opt("chunk_bytes", 1 << 20));
  cfg.domain_id = static_cast<int>(opt("domain", -1));
  if (opts.count("dds")) cfg.dds_config = opts["dds"];
  if (opts.count("coordinator")) cfg.coordinator = opts["coordinator"];  // across hosts (netns tests)
  cfg.tune_malloc = opt("tune_malloc", 1) != 0;
  cfg.max_blocking_ms = static_cast<int>(opt("max_blocking_ms", cfg.max_blocking_ms));
  try {
    if (mode == "coordinator") return run_coordinator(cfg);
    if (mode == "hostile") return run_hostile(cfg);
    if (mode == "stall") return run_stall(cfg);
    if (mode == "join" || mode == "worker" || mode == "hang") return run_worker(mode, cfg);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "comm_peer: %s\n", e.what());
    return 7;
  }
  return 2;
}
