#include "trainer/run_config.h"

#include "core/config_file.h"
#include "core/error.h"

namespace covar {

void read_config(const ConfigNode& n, DataConfig& c) {
  data::read_config(n.child("generate"), c.generate);
  n.check_unknown();  // after read_job_config has read path, text_embeddings and clip
}

void read_config(const ConfigNode& n, TrainConfig& c) {
  n.read_in_range("min_workers", c.min_workers, 0, 1024);
  n.read_in_range("log_every", c.log_every, 1, 1 << 30);
  n.read_in_range("eval_every", c.eval_every, 0, 1 << 30);
  n.read_in_range("eval_episodes", c.eval_episodes, 0, 100000);
  n.read_in_range("sample_episodes", c.sample_episodes, 0, 1000);
  n.read_in_range("lease_seconds", c.lease_seconds, 0.1, 600.0);
  n.read_in_range("shard_deadline_seconds", c.shard_deadline_seconds, 0.0, 1e6);
  n.read("checkpoint_on_interrupt", c.checkpoint_on_interrupt);
  n.read_in_range("max_nonfinite_steps", c.max_nonfinite_steps, 1, 1 << 30);
  n.read_kind("reduce", c.reduce, kReduceKindNames);
  n.read_in_range("reduce_buffer_mib", c.reduce_buffer_mib, 0, 1 << 24);
  n.check_unknown();  // after read_job_config has read the job's keys
}

void read_config(const ConfigNode& n, EvalConfig& c) {
  n.read_choice("phrasings", c.phrasings, {"both", "train", "held_out"});
  n.read_in_range("replan_every", c.replan_every, 0, 1 << 20);
  n.read_in_range("max_frames", c.max_frames, 1, 1 << 20);
  n.read_in_range("hold_frames", c.hold_frames, -1, 1 << 20);
  n.read("binary_gripper", c.binary_gripper);
  n.check_unknown();
}

int64_t RunConfig::total_steps() const {
  int64_t s = 0;
  for (const auto& st : stages) s += st.steps;
  return s;
}

int64_t RunConfig::stage_start(size_t i) const {
  int64_t s = 0;
  for (size_t k = 0; k < i && k < stages.size(); ++k) s += stages[k].steps;
  return s;
}

RunConfig parse_run_config(const toml::table& t, const std::string& source, bool require_stages) {
  RunConfig rc;
  rc.resolved = t;  // a copy (toml++ copies drop source positions: messages read from t)
  const ConfigNode root(&t, "", source);
  root.read_path_component("name", rc.name);  // runs/NAME
  const ConfigNode data = root.child("data"), train = root.child("train");
  const std::vector<ConfigNode> stages = root.children("stages");
  read_job_config(root, data, train, stages, rc.job());
  read_config(data, rc.data);
  read_config(train, rc.train);
  read_config(root.child("eval"), rc.eval);
  read_config(root.child("ema"), rc.ema);
  read_config(root.child("checkpoint"), rc.checkpoint);
  read_config(root.child("init"), rc.init);
  read_config(root.child("dds"), rc.dds);
  {
    // A stopped worker must be declared gone (its lease expires) before a write to it gives up,
    // or the coordinator's write times out first and the run aborts.
    const int lease_ms = rc.dds.lease_ms > 0 ? rc.dds.lease_ms : int(std::lround(rc.train.lease_seconds * 1000));
    if (rc.dds.max_blocking_ms < 2 * lease_ms)
      root.child("dds").fail(
          "max_blocking_ms",
          fmt::format("{} ms is less than twice the worker lease ({} ms, from {}): a write to a "
                      "stopped worker would time out before its lease expires",
                      rc.dds.max_blocking_ms, lease_ms, rc.dds.lease_ms > 0 ? "dds.lease_ms" : "train.lease_seconds"));
  }
  size_t order = 0;
  for (size_t i = 0; i < stages.size(); ++i) {
    const ConfigNode& s = stages[i];
    StageConfig st;
    st.name = stage_name(rc.stage_kinds[i]);  // read by read_job_config
    s.read_in_range("steps", st.steps, int64_t(0), int64_t(1) << 40);
    read_config(s.child("optim"), st.optim);
    read_config(s.child("schedule"), st.schedule);
    s.check_unknown();
    // Stages run in the paper's order; any may be left out (start later with init.from).
    const size_t k = size_t(rc.stage_kinds[i]);
    if (k < order)
      s.fail("name", fmt::format("stage '{}' must come before the stages above it "
                                 "(order: video_pretrain, cotrain, refine)",
                                 st.name));
    order = k + 1;
    rc.stages.push_back(std::move(st));
  }
  if (rc.stages.empty() && require_stages)
    throw Error(fmt::format("{}: no [[stages]]: a run needs at least one", source));
  root.check_unknown();
  rc.keys = root.log();
  fill_defaults(rc.resolved, rc.keys);  // config.toml and the workers' config: defaults included
  return rc;
}

RunConfig load_run_config(const std::string& path, const std::vector<std::string>& overrides, bool require_stages) {
  return parse_run_config(load_config_file(path, overrides), path, require_stages);
}

}  // namespace covar
