// Where a step's shards are computed (docs/architecture.md, "One step"): a ShardExecutor runs every
// shard of a job and hands the results, in shard order, to the step's reduction. InProcessShards
// computes them one after another in the coordinator (--workers 0); DdsShards sends them to the
// workers over DDS (comm/comm.h) and survives their loss, stalls and late joins. Either way the
// reduction sees the same bits.
#pragma once

#include <array>
#include <atomic>
#include <cstdint>
#include <filesystem>
#include <functional>
#include <memory>
#include <set>
#include <span>
#include <vector>

#include "comm/comm.h"
#include "core/loss.h"
#include "optim/adamw.h"
#include "trainer/local_workers.h"
#include "trainer/progress.h"
#include "trainer/run_config.h"
#include "worker/job.h"

namespace covar {

// A shard whose loss or gradient was not finite (the step is then skipped).
struct BadShard {
  uint32_t shard;
  bool loss, grad;
};

// The step's reduction: the shards' gradients added in shard order straight into the model's
// gradient buffer, so the sum is bitwise the same for any worker count; the NaN/Inf test rides
// along in the same pass.
class ShardReduction {
 public:
  // Sums into `grads` (zeroed by the first add()).
  explicit ShardReduction(std::span<float> grads) : grads_(grads) {}
  void add(uint32_t shard, std::span<const float> g, const ShardLoss& l);
  // The adding was done elsewhere (the workers' chain, or InProcessShards as the shards came out):
  // `sum` is the gradient, read where it lies, and must stay there until the step's update is
  // made; the reports (in shard order) give the loss and which shards were not finite.
  void take_total(std::span<const float> sum, std::span<const comm::ShardReport> reports);
  // The step's gradient: the buffer add() summed into, or take_total()'s sum.
  std::span<const float> gradient() const { return total_.data() ? total_ : std::span<const float>(grads_); }
  const ShardLoss& loss() const { return loss_; }
  const std::vector<BadShard>& bad() const { return bad_; }

 private:
  std::span<float> grads_;
  std::span<const float> total_;
  bool zeroed_ = false;
  ShardLoss loss_;
  std::vector<BadShard> bad_;
};

// What a job's shards work on: the published vector (the stage's parameters, or the co-trained
// model for the coarse-action job) and the stage table (the refine stage's coarse actions) with
// its version, empty and 0 when the job has none.
struct ShardInputs {
  std::span<const float> pub;
  std::span<const float> table;
  uint64_t table_version = 0;
};

// The time a round took, split as docs/training.md "Step timing" says: compute on the critical
// path (the largest per-worker sum of reported shard compute times; in-process, the shards'
// computation) and the time spent in on_shard / on_total.
struct ShardTiming {
  double compute_s = 0, aggregate_s = 0;
};

class ShardExecutor {
 public:
  using OnShard = std::function<void(uint32_t, std::span<const float>, const ShardLoss&)>;
  using OnTotal = std::function<void(std::span<const float>, std::span<const comm::ShardReport>)>;
  virtual ~ShardExecutor() = default;
  // Every shard of `job` of stage k: on_shard(shard, result, loss) in shard order once all are in;
  // or, when on_total is given and the executor made the sum itself (in-process; over DDS when the
  // workers reduce, train.reduce = "workers"), on_total(sum, reports in shard order). Returns
  // early, with nothing handed over, when *interrupted becomes non-zero.
  virtual ShardTiming run(const Job& job, StageKind k, const ShardInputs& in, const OnShard& on_shard,
                          const OnTotal& on_total) = 0;
  // The next job's parameters published while the optimizer makes them (docs/training.md,
  // "Publishing while the optimizer runs"): a sink for AdamW::step that sends them as they come,
  // or nullptr (nothing to send: in-process). settle_next(applied) ends it: the version is
  // announced, and used by the next run() if that is `next`; or, the step skipped, forgotten.
  virtual UpdateSink* stage_next(const Job& next, StageKind k) { return nullptr; }
  virtual void settle_next(bool applied) {}
};

// --workers 0: the coordinator computes each shard itself. Given on_total (a training job), it
// adds each shard's gradient straight into one sum as it computes, and hands over the total.
class InProcessShards final : public ShardExecutor {
 public:
  InProcessShards(JobRunner& runner, size_t capacity) : runner_(runner), buf_(capacity) {}
  ShardTiming run(const Job& job, StageKind k, const ShardInputs& in, const OnShard& on_shard,
                  const OnTotal& on_total) override;

 private:
  JobRunner& runner_;
  std::vector<float> buf_;
};

// The workers over DDS: publishes what the job needs (the stage table once, docs/protocol.md "The
// stage table"), assigns the shards (a reduction chain when the workers reduce), redoes the shards
// of a worker that is lost or misses its deadline elsewhere, restarts local workers that exited,
// and waits for workers while fewer than train.min_workers are there.
class DdsShards final : public ShardExecutor {
 public:
  struct Context {
    const RunConfig& rc;
    JobRunner& runner;
    comm::CoordinatorLink& link;
    LocalWorkers& children;
    Progress& progress;
    std::filesystem::path run_dir;  // for the `covar worker --join` hint
    const std::atomic<int>& interrupted;
    // Workers admitted with another build (--accept-build-mismatch), as they become ready.
    std::function<void(const std::vector<comm::BuildMismatch>&)> record_mismatches;
  };
  explicit DdsShards(Context c);
  ~DdsShards() override;
  ShardTiming run(const Job& job, StageKind k, const ShardInputs& in, const OnShard& on_shard,
                  const OnTotal& on_total) override;
  UpdateSink* stage_next(const Job& next, StageKind k) override;
  void settle_next(bool applied) override;

 private:
  // The chain of a step (CoordinatorLink::assign_chain): the usable workers by id, each with a
  // contiguous, balanced range of shards; empty when the coordinator reduces this step.
  std::vector<comm::CoordinatorLink::ChainPart> plan_chain(const std::vector<comm::WorkerInfo>& ws, size_t floats);
  // Seconds a shard may take before its worker counts as stalled: train.shard_deadline_seconds,
  // or max(30 s, 20 × the median of recent shards of the kind).
  double shard_deadline(bool prep) const;

  // The parameter version a job's round publishes: 2 × its link step, or one more when a version
  // was staged and dropped there (never assigned, and workers may hold part of it).
  uint64_t new_version(uint64_t link_step);

  class Round;        // one job's shards while they are out (shards.cpp)
  class Publication;  // the next job's parameters while the optimizer makes them (shards.cpp)
  Context c_;
  uint64_t table_sent_ = 0;    // the stage table version last published
  uint64_t last_version_ = 0;  // the parameter version last published or staged
  std::unique_ptr<Publication> staging_;
  // A version published ahead (settle_next(true)) for the round of link step `link_step`.
  struct Ahead {
    uint64_t link_step = 0, version = 0;  // version 0: none
  } ahead_;
  bool warned_reduce_buffer_ = false;
  bool chain_off_ = false;      // the workers could not reach each other: the coordinator reduces
  std::set<uint32_t> stalled_;  // workers evicted for missing a shard deadline (until they rejoin)
  // Recent shard compute times (s) for the automatic deadline: [0] training, [1] sampling shards.
  std::array<std::vector<double>, 2> shard_times_;
};

}  // namespace covar
