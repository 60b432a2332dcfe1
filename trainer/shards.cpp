#include "trainer/shards.h"

#include <signal.h>

#include <fmt/format.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdlib>
#include <exception>
#include <map>
#include <mutex>
#include <optional>
#include <thread>
#include <utility>

#include "core/error.h"

namespace covar {

namespace {
using Clock = std::chrono::steady_clock;
double seconds_since(Clock::time_point t) {
  return std::chrono::duration<double>(Clock::now() - t).count();
}
}  // namespace

void ShardReduction::add(uint32_t shard, std::span<const float> g, const ShardLoss& l) {
  if (!zeroed_) std::fill(grads_.begin(), grads_.end(), 0.0f), zeroed_ = true;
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
  COVAR_ASSERT(sum.size() == grads_.size(), "a total of {} floats for {} parameters", sum.size(), grads_.size());
  total_ = sum;
  for (const comm::ShardReport& r : reports) {
    loss_.add(r.loss);
    const bool loss_ok = std::all_of(r.loss.sum.begin(), r.loss.sum.end(), [](double v) { return std::isfinite(v); });
    if (!loss_ok || r.nonfinite) bad_.push_back({r.shard, !loss_ok, r.nonfinite});
  }
}

ShardTiming InProcessShards::run(const Job& job, StageKind k, const ShardInputs& in, const OnShard& on_shard,
                                 const OnTotal& on_total) {
  ShardTiming timing;
  const uint32_t S = uint32_t(runner_.config().shards);
  if (on_total && !job.coarse()) {
    // The reduction's left fold, made as the shards come out of the model: each is added straight
    // into the sum (the same additions in the same order as ShardReduction::add), with the
    // non-finite test in the same pass; the total and the reports then go to on_total.
    std::vector<comm::ShardReport> reports(S);
    for (uint32_t s = 0; s < S; ++s) {
      const auto tc = Clock::now();
      bool nonfinite = false;
      reports[s].shard = s;
      reports[s].step = uint64_t(job.step);
      // The first shard is written (the bits of 0 + its gradient), the others added.
      reports[s].loss = runner_.train_shard(k, job.step, s, in.pub, in.table, buf_, &nonfinite, /*accumulate=*/s > 0);
      reports[s].nonfinite = nonfinite;
      timing.compute_s += seconds_since(tc);
    }
    const auto ta = Clock::now();
    on_total(buf_, reports);
    timing.aggregate_s += seconds_since(ta);
    return timing;
  }
  for (uint32_t s = 0; s < S; ++s) {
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

// One job's shards while they are out: who has which, what came back, the chain if there is one.
class DdsShards::Round {
 public:
  Round(DdsShards& d, const Job& job, StageKind k, const ShardInputs& in)
      : d_(d),
        c_(d.c_),
        job_(job),
        k_(k),
        ls_(job.link_step()),
        S_(uint32_t(c_.rc.shards)),
        // train.min_workers is a floor for the whole run: below it, no shard is assigned and the
        // run waits (60 s at a time) for workers to join or restart.
        floor_(size_t(std::max(1, c_.rc.train.min_workers))),
        // Only what this job needs goes out, and only its result comes back (issue 18 item 5).
        out_(in.pub.first(c_.runner.published_floats(k, job.coarse()))),
        table_(in.table),
        table_version_(in.table.empty() ? 0 : in.table_version),
        floats_(c_.runner.result_floats(k, job.coarse())),
        // Shard times change only once the round is over (critical_path): one deadline per round.
        deadline_(d.shard_deadline(job.coarse())),
        done_(S_),
        reports_(S_) {
    for (uint32_t s = 0; s < S_; ++s) all_.push_back(s);
    remaining_ = S_;
    // Published ahead, while the optimizer made it (DdsShards::stage_next), or a new version.
    published_ahead_ = d.ahead_.version != 0 && d.ahead_.link_step == ls_;
    version_ = published_ahead_ ? d.ahead_.version : d.new_version(ls_);
    d.ahead_ = {};
  }

  // The parameters, and the stage table the first time (table_sent_) or `again` (a late joiner).
  void publish(bool again) {
    if (table_version_ != 0 && (again || d_.table_sent_ != table_version_)) {
      c_.link.publish_table(table_version_, table_);
      d_.table_sent_ = table_version_;
    }
    if (again || !published_ahead_) c_.link.publish_parameters(version_, out_);
  }
  void begin() { c_.link.begin_step(ls_, floats_); }

  // The workers reduce when they can (train.reduce = "workers"): one chain per step, over the
  // usable workers; false when there is none (the shards are then assigned one by one).
  bool start_chain() {
    const auto parts = d_.plan_chain(usable(), floats_);
    if (parts.empty() || parts.size() < std::min<size_t>(floor_, S_) ||
        !c_.link.assign_chain(uint32_t(k_), version_, parts, job_.tag(table_version_)))
      return false;
    chain_ = true;
    for (const auto& p : parts)
      for (uint32_t s = p.first; s < p.end; ++s) owner_[s] = p.worker_id, assigned_at_[s] = Clock::now();
    return true;
  }

  // Shards round-robin over the usable workers, once there are train.min_workers of them.
  void assign(const std::vector<uint32_t>& shards) {
    auto ws = usable();
    while (ws.size() < floor_) {
      if (const int n = c_.children.restart_dead())
        c_.progress.message(fmt::format("restarted {} local worker(s) that had exited", n));
      const std::string join = "`covar worker --join " + c_.run_dir.string() + "`";
      c_.progress.message(ws.empty()
                              ? "no live workers: waiting for one to join (" + join + ")"
                              : fmt::format("{} of train.min_workers = {} workers: waiting for more to join ({})",
                                            ws.size(), floor_, join));
      c_.link.wait_for_workers(d_.stalled_.size() + floor_, comm::Millis(60000));
      ws = usable();
      if (c_.interrupted.load()) return;
      if (ws.empty()) fail("no worker joined within 60 s: giving up at step {}", job_.step);
      if (ws.size() < floor_)
        fail("only {} of train.min_workers = {} workers for 60 s: giving up at step {}", ws.size(), floor_, job_.step);
      publish(true);
    }
    std::map<uint32_t, std::vector<uint32_t>> per;
    for (size_t i = 0; i < shards.size(); ++i) per[ws[i % ws.size()].worker_id].push_back(shards[i]);
    for (auto& [w, list] : per) {
      if (!c_.link.assign(w, uint32_t(k_), version_, list, job_.tag(table_version_)))
        continue;  // gone meanwhile: picked up by the gone event
      for (uint32_t s : list) owner_[s] = w, assigned_at_[s] = Clock::now();
    }
  }
  const std::vector<uint32_t>& all() const { return all_; }
  bool chain() const { return chain_; }
  bool complete() const { return chain_ ? reported_ == S_ && total_ : remaining_ == 0; }

  // What came back, and the workers that became ready meanwhile.
  void take(const comm::CoordinatorEvents& ev) {
    for (const auto& g : ev.shards)
      if (!chain_ && g.shard < S_ && !done_[g.shard]) done_[g.shard] = g, --remaining_;
    if (chain_) {
      for (const auto& r : ev.reports)
        if (r.shard < S_ && !reports_[r.shard]) reports_[r.shard] = r, ++reported_, last_report_ = Clock::now();
      for (const auto& t : ev.reduced) total_ = t;
    }
    c_.record_mismatches(ev.mismatched);
    if (!ev.ready.empty()) publish(true);                           // a late joiner gets this version too
    for (const auto& w : ev.ready) d_.stalled_.erase(w.worker_id);  // rejoined (a restarted local worker, say)
  }

  // The shards to redo: those of workers gone, and of workers past a shard's deadline (stalled:
  // evicted, a local one killed and restarted). Whichever copy of a shard arrives first is taken:
  // both are bitwise the same. Sets chain_broken_ when a worker of the chain was among them.
  std::vector<uint32_t> lost(const comm::CoordinatorEvents& ev) {
    std::vector<uint32_t> lost;
    if (!ev.gone.empty())
      if (const int n = c_.children.restart_dead())
        c_.progress.message(fmt::format("restarted {} local worker(s) that had exited", n));
    for (uint32_t w : ev.gone) {
      c_.progress.message(fmt::format("worker {} is gone: its shards of step {} are redone elsewhere", w, job_.step));
      for (auto& [s, o] : owner_) {
        if (o == w) chain_broken_ = chain_broken_ || chain_;  // even its reported shards: their sum is lost
        if (o == w && !is_done(s)) lost.push_back(s);
      }
    }
    std::set<uint32_t> late;
    for (const auto& [s, o] : owner_)
      if (!is_done(s) && !d_.stalled_.contains(o) && seconds_since(assigned_at_[s]) > deadline_) late.insert(o);
    for (uint32_t w : late) {
      c_.progress.message(
          fmt::format("worker {} has not returned a shard of step {} within {:.0f} s: stalled, its "
                      "shards are redone elsewhere",
                      w, job_.step, deadline_));
      d_.stalled_.insert(w);
      for (const auto& info : c_.link.workers())
        if (info.worker_id == w && c_.children.kill_if_ours(pid_t(info.pid)))
          c_.progress.message(fmt::format("killed stalled local worker {} (pid {}); it is restarted", w, info.pid));
      for (auto& [s, o] : owner_)
        if (o == w && !is_done(s)) lost.push_back(s);
    }
    if (!late.empty())
      if (const int n = c_.children.restart_dead())
        c_.progress.message(fmt::format("restarted {} local worker(s) that had exited", n));
    return lost;
  }

  // With a chain: whether it can go on (nothing lost, its total not overdue, every worker reaches
  // the next); else it is given up, and every shard is to be collected one by one.
  bool keep_chain(const comm::CoordinatorEvents& ev, const std::vector<uint32_t>& lost) {
    const bool total_late = reported_ == S_ && !total_ && seconds_since(last_report_) > deadline_;
    if (!ev.unreachable.empty()) {
      d_.chain_off_ = true;
      give_up_chain(
          fmt::format("worker {} cannot reach the next worker of the chain directly (workers on other "
                      "hosts must discover each other: docs/multihost.md; workers on one host must map "
                      "each other's memory: its log says why not); the coordinator reduces from now on",
                      ev.unreachable.front()));
      return false;
    }
    if (chain_broken_ || !lost.empty() || total_late) {
      give_up_chain(total_late ? fmt::format("the chain's total did not come within {:.0f} s", deadline_)
                               : std::string("a worker of the chain was lost"));
      return false;
    }
    return true;
  }

  // Assigns the lost shards again, with those whose worker was never able to take them.
  void reassign(std::vector<uint32_t> lost) {
    for (uint32_t s = 0; s < S_; ++s)
      if (!done_[s] && !owner_.contains(s) && std::find(lost.begin(), lost.end(), s) == lost.end()) lost.push_back(s);
    if (lost.empty()) return;
    for (uint32_t s : lost) owner_.erase(s);
    assign(lost);
  }

  // Compute on the critical path: each worker computes its shards one after another, the workers
  // in parallel; only the accepted copy of a shard counts. The shard times feed the deadline.
  double critical_path() {
    std::map<uint32_t, double> per_worker;
    auto& times = d_.shard_times_[job_.coarse() ? 1 : 0];
    for (uint32_t s = 0; s < S_; ++s) {
      const auto w = chain_ ? reports_[s]->worker_id : done_[s]->worker_id;
      const double t = chain_ ? reports_[s]->loss.compute_seconds : done_[s]->loss.compute_seconds;
      per_worker[w] += t;
      times.push_back(t);
    }
    if (times.size() > 256) times.erase(times.begin(), times.end() - 256);
    double most = 0;
    for (const auto& [w, t] : per_worker) most = std::max(most, t);
    return most;
  }

  // The results to the step's reduction, in shard order.
  void hand_over(const OnShard& on_shard, const OnTotal& on_total) {
    if (chain_) {
      std::vector<comm::ShardReport> in_order(S_);
      for (uint32_t s = 0; s < S_; ++s) in_order[s] = *reports_[s];
      on_total(total_->grad, in_order);
    } else {
      for (uint32_t s = 0; s < S_; ++s) on_shard(s, done_[s]->grad, done_[s]->loss);
    }
  }

 private:
  std::vector<comm::WorkerInfo> usable() const {
    auto ws = c_.link.workers();
    std::erase_if(ws, [&](const comm::WorkerInfo& w) { return d_.stalled_.contains(w.worker_id); });
    return ws;
  }
  bool is_done(uint32_t s) const { return chain_ ? reports_[s].has_value() : done_[s].has_value(); }
  void give_up_chain(const std::string& why) {
    c_.progress.message(
        fmt::format("step {}: {}: the workers' reduction is given up for this step, its shards are "
                    "collected one by one",
                    job_.step, why));
    c_.link.abandon_chain();
    chain_ = chain_broken_ = false;
    std::fill(reports_.begin(), reports_.end(), std::nullopt);
    reported_ = 0;
    total_.reset();
    owner_.clear();
  }

  DdsShards& d_;
  const Context& c_;
  const Job job_;
  const StageKind k_;
  const uint64_t ls_;
  uint64_t version_ = 0;  // of the parameters the shards are computed with
  bool published_ahead_ = false;
  const uint32_t S_;
  const size_t floor_;
  const std::span<const float> out_, table_;
  const uint64_t table_version_;
  const size_t floats_;    // of the job's result (JobRunner::result_floats)
  const double deadline_;  // seconds a shard may take (DdsShards::shard_deadline)
  std::vector<uint32_t> all_;
  std::map<uint32_t, uint32_t> owner_;                 // shard -> worker
  std::map<uint32_t, Clock::time_point> assigned_at_;  // shard -> when it was last assigned
  std::vector<std::optional<comm::ShardGradient>> done_;
  size_t remaining_ = 0;
  bool chain_ = false, chain_broken_ = false;
  std::vector<std::optional<comm::ShardReport>> reports_;
  std::optional<comm::ReducedGradient> total_;
  size_t reported_ = 0;
  Clock::time_point last_report_ = Clock::now();
};

// The next job's parameters, sent while AdamW::step writes them: into the same-host slot when
// workers on this host read one (else the optimizer's scratch), and over DDS for the others, band
// by band from a thread of its own, so that sending overlaps the update of the bands after it and
// the EMA. The link is not touched by anything else until finish().
class DdsShards::Publication final : public UpdateSink {
 public:
  Publication(comm::CoordinatorLink& link, uint64_t link_step, uint64_t version, size_t floats)
      : link_(link),
        link_step_(link_step),
        version_(version),
        dest_(link.stage_parameters(version, floats)),
        band_(link.staged_band()) {
    sender_ = std::thread([this] { send_loop(); });
  }
  ~Publication() override {
    try {
      finish();
    } catch (...) {  // settle_next() or ~DdsShards() took the error already, or the run is failing
    }
  }
  std::span<float> destination() override { return dest_; }
  size_t band() const override { return band_; }
  void ready(std::span<const float> updated, size_t end) override {
    {
      std::lock_guard<std::mutex> l(mu_);
      updated_ = updated, end_ = end;
    }
    cv_.notify_one();
  }
  // Waits for the sender; rethrows what it threw.
  void finish() {
    {
      std::lock_guard<std::mutex> l(mu_);
      done_ = true;
    }
    cv_.notify_one();
    if (sender_.joinable()) sender_.join();
    if (error_) std::rethrow_exception(std::exchange(error_, nullptr));
  }
  uint64_t link_step() const { return link_step_; }
  uint64_t version() const { return version_; }

 private:
  void send_loop() {
    std::unique_lock<std::mutex> l(mu_);
    for (size_t sent = 0;;) {
      cv_.wait(l, [&] { return end_ > sent || done_; });
      if (end_ == sent) return;  // done, and nothing more came
      const std::span<const float> v = updated_;
      const size_t e = end_;
      l.unlock();
      try {
        link_.send_staged(v, e);
      } catch (...) {
        error_ = std::current_exception();
        return;
      }
      sent = e;
      l.lock();
    }
  }

  comm::CoordinatorLink& link_;
  const uint64_t link_step_, version_;
  const std::span<float> dest_;
  const size_t band_;
  std::mutex mu_;
  std::condition_variable cv_;
  std::span<const float> updated_;
  size_t end_ = 0;
  bool done_ = false;
  std::exception_ptr error_;
  std::thread sender_;
};

DdsShards::DdsShards(Context c) : c_(std::move(c)) {}
DdsShards::~DdsShards() {
  try {
    settle_next(false);  // a version still staged is forgotten
  } catch (...) {        // the run is failing already
  }
}

uint64_t DdsShards::new_version(uint64_t link_step) {
  last_version_ = std::max(2 * link_step, last_version_ + 1);
  return last_version_;
}

UpdateSink* DdsShards::stage_next(const Job& next, StageKind k) {
  COVAR_ASSERT(!staging_, "stage_next() while version {} is staged", staging_->version());
  const uint64_t ls = next.link_step();
  staging_ = std::make_unique<Publication>(c_.link, ls, new_version(ls), c_.runner.published_floats(k, next.coarse()));
  return staging_.get();
}

void DdsShards::settle_next(bool applied) {
  if (!staging_) return;
  const std::unique_ptr<Publication> p = std::move(staging_);
  try {
    p->finish();
  } catch (...) {
    c_.link.drop_staged();
    throw;
  }
  if (!applied) {
    c_.link.drop_staged();
    return;
  }
  c_.link.seal_staged();
  ahead_ = {p->link_step(), p->version()};
}

ShardTiming DdsShards::run(const Job& job, StageKind k, const ShardInputs& in, const OnShard& on_shard,
                           const OnTotal& on_total) {
  Round r(*this, job, k, in);
  r.publish(false);
  r.begin();
  const bool chained = on_total && c_.rc.train.reduce == ReduceKind::kWorkers && !chain_off_ && r.start_chain();
  if (!chained) r.assign(r.all());
  // Fault injection for the tests: COVAR_FAULT_KILL_COORDINATOR=STEP kills the coordinator in
  // the middle of global step STEP (parameters published, shards assigned).
  if (const char* f = std::getenv("COVAR_FAULT_KILL_COORDINATOR"); f && !job.coarse() && job.step == std::atoll(f))
    ::raise(SIGKILL);
  while (!r.complete()) {
    if (c_.interrupted.load()) return {};
    const comm::CoordinatorEvents ev = c_.link.poll(comm::Millis(500));
    r.take(ev);
    std::vector<uint32_t> lost = r.lost(ev);
    if (r.chain()) {
      if (r.keep_chain(ev, lost)) continue;
      lost = r.all();
    }
    r.reassign(std::move(lost));
  }
  ShardTiming timing;
  timing.compute_s = r.critical_path();
  const auto ta = Clock::now();
  r.hand_over(on_shard, on_total);
  timing.aggregate_s = seconds_since(ta);
  return timing;
}

std::vector<comm::CoordinatorLink::ChainPart> DdsShards::plan_chain(const std::vector<comm::WorkerInfo>& ws,
                                                                    size_t floats) {
  const uint32_t S = uint32_t(c_.rc.shards);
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
