// Transfer benchmark of the chunked protocol between two processes (not a test):
//
//   comm_bench [MB=64] [reps=7] [chunk_bytes=1048576] [dds.xml] [tune_malloc=1]
//
// Starts `comm_peer worker ... bench=1` (which returns the parameters it receives as the
// gradient of its shard, untouched) and measures, median over reps:
//   grad one-way  assign (tiny) -> the worker sends MB as a gradient -> complete here
//   round trip    publish MB of parameters + assign -> worker receives -> sends MB back
//   latency       the same round trip with 1 KB; one-way = half of it
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <vector>

#include "children.h"
#include "comm/comm.h"
#include "core/log.h"

using namespace covar;
using namespace covar::comm;
using Clock = std::chrono::steady_clock;

namespace {

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

struct Run {
  CoordinatorLink& c;
  uint32_t worker;
  uint64_t step = 0;
  double publish_s = 0;
  // One step; returns seconds from start to the shard being complete here.
  double step_once(std::vector<float>* params, uint64_t version, bool params_only = false) {
    auto t0 = Clock::now();
    // Assignment first: the worker then drains parameter chunks while they arrive.
    c.begin_step(++step, params_only ? 1 : 0);
    uint32_t sh = params_only ? 1 : 0;  // comm_peer bench: shard 1 answers with one float
    if (!c.assign(worker, 0, version, std::span<const uint32_t>(&sh, 1))) std::exit(3);
    if (params) c.publish_parameters(version, *params);
    publish_s = std::chrono::duration<double>(Clock::now() - t0).count();
    for (;;) {
      auto ev = c.poll(Millis(20000));
      if (!ev.gone.empty()) std::exit(4);
      if (!ev.shards.empty()) break;
      if (ev.empty()) std::exit(5);
    }
    return std::chrono::duration<double>(Clock::now() - t0).count();
  }
};

void bench(size_t bytes, int reps, size_t chunk_bytes, const char* label, const std::string& xml, bool tune) {
  const size_t P = bytes / 4;
  CommConfig cfg;
  cfg.run_id = "bench-" + std::to_string(getpid()) + "-" + std::to_string(bytes);
  cfg.join_token = "bench";
  cfg.chunk_bytes = chunk_bytes;
  cfg.dds_config = xml;
  cfg.tune_malloc = tune;
  CoordinatorLink c(cfg, CoordinatorOptions{P, 2, ""});
  covar::testing::Children kids;
  auto* w = kids.spawn(COMM_PEER_EXE,
                       {"worker", cfg.run_id, cfg.join_token, "bench=1", "chunk_bytes=" + std::to_string(chunk_bytes),
                        "dds=" + xml, std::string("tune_malloc=") + (tune ? "1" : "0")});
  auto ws = c.wait_for_workers(1, Millis(20000));
  if (ws.empty()) std::exit(2);
  Run r{c, ws[0].worker_id};
  std::vector<float> params(P, 1.0f);
  uint64_t version = 1;
  r.step_once(&params, version);  // warm up: buffers faulted in on both sides
  r.step_once(&params, ++version);
  std::vector<double> one_way, round;
  for (int i = 0; i < reps; ++i) one_way.push_back(r.step_once(nullptr, version));
  std::vector<double> pub, params_way;
  for (int i = 0; i < reps; ++i) params_way.push_back(r.step_once(&params, ++version, true));
  for (int i = 0; i < reps; ++i) {
    round.push_back(r.step_once(&params, ++version));
    pub.push_back(r.publish_s);
  }
  double mb = bytes / 1e6;
  if (bytes >= (1 << 20)) {
    std::printf("%s: %.1f MB, chunks %zu KiB, %d reps\n", label, mb, chunk_bytes >> 10, reps);
    std::printf("  gradient one-way  median %.1f ms  -> %.0f MB/s\n", median(one_way) * 1e3, mb / median(one_way));
    std::printf("  params one-way    median %.1f ms  -> %.0f MB/s\n", median(params_way) * 1e3,
                mb / median(params_way));
    std::printf("  params+grad round median %.1f ms  -> %.0f MB/s (2 x %.1f MB moved)\n", median(round) * 1e3,
                2 * mb / median(round), mb);
    std::printf("  of which publish_parameters returned after median %.1f ms\n", median(pub) * 1e3);
  } else {
    std::printf("%s: %zu B round trip median %.3f ms, one-way ~%.3f ms (%d reps)\n", label, bytes,
                median(one_way) * 1e3, median(one_way) * 1e3 / 2, reps);
  }
  c.send_control(ControlKind::stop, r.step);
  covar::testing::Children::wait(w, Millis(20000));
}

}  // namespace

int main(int argc, char** argv) {
  init_logging("comm_bench", "", false);
  size_t mb = argc > 1 ? std::strtoul(argv[1], nullptr, 10) : 64;
  int reps = argc > 2 ? std::atoi(argv[2]) : 7;
  size_t chunk = argc > 3 ? std::strtoul(argv[3], nullptr, 10) : (1u << 20);
  std::string xml = argc > 4 ? argv[4] : "";
  bool tune = argc > 5 ? std::atoi(argv[5]) != 0 : true;
  bench(mb << 20, reps, chunk, "bulk", xml, tune);
  bench(1024, 201, chunk, "latency", xml, tune);
}
