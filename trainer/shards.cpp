#include "trainer/shards.h"

#include <signal.h>

#include <fmt/format.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <map>
#include <optional>

#include "core/error.h"

namespace covar {

namespace {
using Clock = std::chrono::steady_clock;
double seconds_since(Clock::time_point t) {
  return std::chrono::duration<double>(Clock::now() - t).count();
}
}  // namespace

ShardReduction::ShardReduction(std::span<float> grads) : grads_(grads) {
  std::fill(grads_.begin(), grads_.end(), 0.0f);
}

void ShardReduction::add(uint32_t shard, std::span<const float> g, const ShardLoss& l) {
  uint32_t nonfinite = 0;
  for (size_t i = 0; i < grads_.size(); ++i) {
    grads_[i] += g[i];
    nonfinite |= nonfinite_bit(g[i]);
  }
  loss_.add(l);
  const bool loss_ok = std::all_of(l.sum.begin(), l.sum.end(), [](double v) { return std::isfinite(v); });
  if (!loss_ok || nonfinite != 0) bad_.push_back({shard, !loss_ok, nonfinite != 0});
}

void ShardReduction::take_total(std::span<const float> sum, std::span<const comm::ShardReport> reports) {
  std::copy(sum.begin(), sum.end(), grads_.begin());
  for (const comm::ShardReport& r : reports) {
    loss_.add(r.loss);
    const bool loss_ok = std::all_of(r.loss.sum.begin(), r.loss.sum.end(), [](double v) { return std::isfinite(v); });
    if (!loss_ok || r.nonfinite) bad_.push_back({r.shard, !loss_ok, r.nonfinite});
  }
}

ShardTiming InProcessShards::run(const Job& job, StageKind k, const ShardInputs& in, const OnShard& on_shard,
                                 const OnTotal&) {
  ShardTiming timing;
  for (uint32_t s = 0; s < uint32_t(runner_.config().shards); ++s) {
    ShardLoss loss;
    const auto tc = Clock::now();
    if (job.coarse())
      runner_.sample_coarse(s, in.pub, buf_);
    else
      loss = runner_.train_shard(k, job.step, s, in.pub, in.table, buf_);
    timing.compute_s += seconds_since(tc);
    const auto ta = Clock::now();
    on_shard(s, buf_, loss);
    timing.aggregate_s += seconds_since(ta);
  }
  return timing;
}

ShardTiming DdsShards::run(const Job& job, StageKind k, const ShardInputs& in, const OnShard& on_shard,
                           const OnTotal& on_total) {
  const uint64_t ls = job.link_step();
  const uint32_t S = uint32_t(c_.rc.train.shards);
  ShardTiming timing;
  // Only what this job needs goes out, and only its result comes back (issue 18 item 5).
  const std::span<const float> out = in.pub.first(c_.runner.published_floats(k, job.coarse()));
  // The stage table goes out once (table_sent_), and again with the parameters for late joiners.
  const std::span<const float> table = in.table;
  const uint64_t table_version = table.empty() ? 0 : in.table_version;
  auto publish = [&](bool again) {
    if (table_version != 0 && (again || table_sent_ != table_version)) {
      c_.link.publish_table(table_version, table);
      table_sent_ = table_version;
    }
    c_.link.publish_parameters(ls, out);
  };
  publish(false);
  c_.link.begin_step(ls, c_.runner.result_floats(k, job.coarse()));
  std::map<uint32_t, uint32_t> owner;                 // shard -> worker
  std::map<uint32_t, Clock::time_point> assigned_at;  // shard -> when it was last assigned
  std::vector<std::optional<comm::ShardGradient>> done(S);
  auto usable = [&] {
    auto ws = c_.link.workers();
    std::erase_if(ws, [&](const comm::WorkerInfo& w) { return stalled_.contains(w.worker_id); });
    return ws;
  };
  // train.min_workers is a floor for the whole run: below it, no shard is assigned and the run
  // waits (60 s at a time) for workers to join or restart.
  const size_t floor = size_t(std::max(1, c_.rc.train.min_workers));
  auto assign_all = [&](const std::vector<uint32_t>& shards) {
    auto ws = usable();
    while (ws.size() < floor) {
      if (const int n = c_.children.restart_dead())
        c_.progress.message(fmt::format("restarted {} local worker(s) that had exited", n));
      const std::string join = "`covar worker --join " + c_.run_dir.string() + "`";
      c_.progress.message(ws.empty()
                              ? "no live workers: waiting for one to join (" + join + ")"
                              : fmt::format("{} of train.min_workers = {} workers: waiting for more to join ({})",
                                            ws.size(), floor, join));
      c_.link.wait_for_workers(stalled_.size() + floor, comm::Millis(60000));
      ws = usable();
      if (c_.interrupted.load()) return;
      if (ws.empty()) fail("no worker joined within 60 s: giving up at step {}", job.step);
      if (ws.size() < floor)
        fail("only {} of train.min_workers = {} workers for 60 s: giving up at step {}", ws.size(), floor, job.step);
      publish(true);
    }
    std::map<uint32_t, std::vector<uint32_t>> per;
    for (size_t i = 0; i < shards.size(); ++i) per[ws[i % ws.size()].worker_id].push_back(shards[i]);
    for (auto& [w, list] : per) {
      if (!c_.link.assign(w, uint32_t(k), ls, list, job.tag(table_version)))
        continue;  // gone meanwhile: picked up by the gone event
      for (uint32_t s : list) owner[s] = w, assigned_at[s] = Clock::now();
    }
  };
  std::vector<uint32_t> all(S);
  for (uint32_t s = 0; s < S; ++s) all[s] = s;
  // The workers reduce when they can (train.reduce = "workers"): one chain per step; a worker of
  // it lost or stalled gives the chain up, and the step's shards are then collected one by one.
  const size_t floats = c_.runner.result_floats(k, job.coarse());
  std::vector<std::optional<comm::ShardReport>> reports(S);
  std::optional<comm::ReducedGradient> total;
  size_t reported = 0;
  Clock::time_point last_report = Clock::now();
  bool chain = false;
  if (on_total && c_.rc.train.reduce == ReduceKind::kWorkers && !chain_off_) {
    const auto parts = plan_chain(usable(), floats);
    if (!parts.empty() && parts.size() >= std::min<size_t>(floor, S) &&
        c_.link.assign_chain(uint32_t(k), ls, parts, job.tag(table_version))) {
      chain = true;
      for (const auto& p : parts)
        for (uint32_t s = p.first; s < p.end; ++s) owner[s] = p.worker_id, assigned_at[s] = Clock::now();
    }
  }
  if (!chain) assign_all(all);
  auto is_done = [&](uint32_t s) { return chain ? reports[s].has_value() : done[s].has_value(); };
  auto give_up_chain = [&](const std::string& why) {
    c_.progress.message(
        fmt::format("step {}: {}: the workers' reduction is given up for this step, its shards are "
                    "collected one by one",
                    job.step, why));
    c_.link.abandon_chain();
    chain = false;
    std::fill(reports.begin(), reports.end(), std::nullopt);
    reported = 0;
    total.reset();
    owner.clear();
  };
  // Fault injection for the tests: COVAR_FAULT_KILL_COORDINATOR=STEP kills the coordinator in
  // the middle of global step STEP (parameters published, shards assigned).
  if (const char* f = std::getenv("COVAR_FAULT_KILL_COORDINATOR"); f && !job.coarse() && job.step == std::atoll(f))
    ::raise(SIGKILL);
  size_t remaining = S;
  while (chain ? (reported < S || !total) : remaining > 0) {
    if (c_.interrupted.load()) return timing;
    const comm::CoordinatorEvents ev = c_.link.poll(comm::Millis(500));
    for (const auto& g : ev.shards)
      if (!chain && g.shard < S && !done[g.shard]) {
        done[g.shard] = g;
        --remaining;
      }
    if (chain) {
      for (const auto& r : ev.reports)
        if (r.shard < S && !reports[r.shard]) reports[r.shard] = r, ++reported, last_report = Clock::now();
      for (const auto& t : ev.reduced) total = t;
    }
    c_.record_mismatches(ev.mismatched);
    if (!ev.ready.empty()) publish(true);                        // a late joiner gets this version too
    for (const auto& w : ev.ready) stalled_.erase(w.worker_id);  // rejoined (a restarted local worker, say)
    std::vector<uint32_t> lost;
    if (!ev.gone.empty())
      if (const int n = c_.children.restart_dead())
        c_.progress.message(fmt::format("restarted {} local worker(s) that had exited", n));
    bool chain_broken = false;
    for (uint32_t w : ev.gone) {
      c_.progress.message(fmt::format("worker {} is gone: its shards of step {} are redone elsewhere", w, job.step));
      for (auto& [s, o] : owner) {
        if (o == w) chain_broken = chain_broken || chain;  // even its reported shards: their sum is lost
        if (o == w && !is_done(s)) lost.push_back(s);
      }
    }
    // A worker alive to DDS but past a shard's deadline is stalled: evicted, its shards redone
    // elsewhere; a local one is killed (and restarted by restart_dead()). Whichever copy of a
    // shard arrives first is taken: both are bitwise the same.
    const double deadline = shard_deadline(job.coarse());
    std::set<uint32_t> late;
    for (const auto& [s, o] : owner)
      if (!is_done(s) && !stalled_.contains(o) && seconds_since(assigned_at[s]) > deadline) late.insert(o);
    for (uint32_t w : late) {
      c_.progress.message(
          fmt::format("worker {} has not returned a shard of step {} within {:.0f} s: stalled, its "
                      "shards are redone elsewhere",
                      w, job.step, deadline));
      stalled_.insert(w);
      for (const auto& info : c_.link.workers())
        if (info.worker_id == w && c_.children.kill_if_ours(pid_t(info.pid)))
          c_.progress.message(fmt::format("killed stalled local worker {} (pid {}); it is restarted", w, info.pid));
      for (auto& [s, o] : owner)
        if (o == w && !is_done(s)) lost.push_back(s);
    }
    if (!late.empty())
      if (const int n = c_.children.restart_dead())
        c_.progress.message(fmt::format("restarted {} local worker(s) that had exited", n));
    if (chain) {
      const bool total_late = reported == S && !total && seconds_since(last_report) > deadline;
      if (!ev.unreachable.empty()) {
        chain_off_ = true;
        give_up_chain(
            fmt::format("worker {} cannot reach the next worker of the chain directly (workers on other "
                        "hosts must discover each other: docs/multihost.md); the coordinator reduces from "
                        "now on",
                        ev.unreachable.front()));
        lost = all;
      } else if (chain_broken || !lost.empty() || total_late) {
        give_up_chain(total_late ? fmt::format("the chain's total did not come within {:.0f} s", deadline)
                                 : std::string("a worker of the chain was lost"));
        lost = all;
      } else {
        continue;
      }
    }
    // Shards whose worker was never able to take them are reassigned too.
    for (uint32_t s = 0; s < S; ++s)
      if (!done[s] && !owner.contains(s) && std::find(lost.begin(), lost.end(), s) == lost.end()) lost.push_back(s);
    if (!lost.empty()) {
      for (uint32_t s : lost) owner.erase(s);
      assign_all(lost);
    }
  }
  // Compute on the critical path: each worker computes its shards one after another, the
  // workers in parallel; only the accepted copy of a shard counts.
  std::map<uint32_t, double> per_worker;
  auto& times = shard_times_[job.coarse() ? 1 : 0];
  for (uint32_t s = 0; s < S; ++s) {
    const auto w = chain ? reports[s]->worker_id : done[s]->worker_id;
    const double t = chain ? reports[s]->loss.compute_seconds : done[s]->loss.compute_seconds;
    per_worker[w] += t;
    times.push_back(t);
  }
  if (times.size() > 256) times.erase(times.begin(), times.end() - 256);
  for (const auto& [w, t] : per_worker) timing.compute_s = std::max(timing.compute_s, t);
  const auto ta = Clock::now();
  if (chain) {
    std::vector<comm::ShardReport> in_order(S);
    for (uint32_t s = 0; s < S; ++s) in_order[s] = *reports[s];
    on_total(total->grad, in_order);
  } else {
    for (uint32_t s = 0; s < S; ++s) on_shard(s, done[s]->grad, done[s]->loss);
  }
  timing.aggregate_s = seconds_since(ta);
  return timing;
}

std::vector<comm::CoordinatorLink::ChainPart> DdsShards::plan_chain(const std::vector<comm::WorkerInfo>& ws,
                                                                    size_t floats) {
  const uint32_t S = uint32_t(c_.rc.train.shards);
  const uint32_t W = uint32_t(std::min<size_t>(ws.size(), S));
  if (W == 0) return {};
  // A worker after the first keeps its shards' gradients until its predecessor's sum comes.
  const double keep_mib = double((S + W - 1) / W) * double(floats) * sizeof(float) / double(1 << 20);
  if (W > 1 && keep_mib > c_.rc.train.reduce_buffer_mib) {
    if (!warned_reduce_buffer_) {
      warned_reduce_buffer_ = true;
      c_.progress.message(
          fmt::format("the workers' reduction would keep {:.0f} MiB per worker, over "
                      "train.reduce_buffer_mib = {}: the coordinator reduces instead",
                      keep_mib, c_.rc.train.reduce_buffer_mib));
    }
    return {};
  }
  std::vector<comm::CoordinatorLink::ChainPart> parts(W);
  for (uint32_t i = 0; i < W; ++i)
    parts[i] = {ws[i].worker_id, uint32_t(uint64_t(i) * S / W), uint32_t(uint64_t(i + 1) * S / W)};
  return parts;
}

double DdsShards::shard_deadline(bool prep) const {
  if (c_.rc.train.shard_deadline_seconds > 0) return c_.rc.train.shard_deadline_seconds;
  const auto& times = shard_times_[prep ? 1 : 0];
  if (times.empty()) return 600.0;  // nothing measured yet of this kind (the first step warms up)
  std::vector<double> t = times;
  std::nth_element(t.begin(), t.begin() + t.size() / 2, t.end());
  return std::max(30.0, 20.0 * t[t.size() / 2]);
}

}  // namespace covar
