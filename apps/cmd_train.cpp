// covar train CONFIG [--workers N] [--threads T] [--run-dir DIR] [--resume [PATH]]
//             [--stop-at-step N] [key=value ...]
//             [--listen ADDR|IFACE] [--accept-build-mismatch]
// covar worker --join RUN_DIR|JOIN_FILE [--threads T] [--data PATH] [--dds-config XML]
#include <unistd.h>

#include <algorithm>
#include <cctype>
#include <climits>

#include "apps/build_info.h"
#include "apps/commands.h"
#include "trainer/trainer.h"
#include "worker/worker.h"

namespace covar::cli {

namespace {
// This binary's fingerprint; COVAR_FAULT_BUILD_FINGERPRINT replaces it (the tests' way to be
// another build).
std::string fingerprint() {
  if (const char* f = std::getenv("COVAR_FAULT_BUILD_FINGERPRINT")) return f;
  return build_fingerprint();
}

std::string self_exe() {
  char buf[PATH_MAX];
  const ssize_t n = ::readlink("/proc/self/exe", buf, sizeof buf - 1);
  return n > 0 ? std::string(buf, size_t(n)) : std::string("covar");
}

// key=value with a dotted key (letters, digits, '_', '.', '[', ']'): an override. A checkpoint
// path with '=' in it can still be given as ./PATH.
bool looks_like_override(const std::string& arg) {
  const size_t eq = arg.find('=');
  if (eq == std::string::npos || eq == 0) return false;
  return std::all_of(arg.begin(), arg.begin() + eq, [](char c) {
    return std::isalnum(static_cast<unsigned char>(c)) || c == '_' || c == '.' || c == '[' || c == ']';
  });
}
}  // namespace

void add_train_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("train", "Train a config: coordinator plus N local workers");
  auto o = std::make_shared<TrainOptions>();
  auto resume = std::make_shared<std::string>();
  config_arg(cmd->add_option("config", o->config, "Run config (TOML)"))->required();
  overrides_arg(cmd->add_option("overrides", o->overrides, "key=value overrides (e.g. train.global_batch=16)"));
  cmd->add_option("--workers", o->workers, "Local worker processes (0 = compute in this process)")
      ->capture_default_str();
  cmd->add_option("--threads", o->threads, "Threads per worker")->capture_default_str();
  cmd->add_option("--coordinator-threads", o->coordinator_threads,
                  "The coordinator's threads while workers wait for it (optimizer, EMA, evaluation); 0 = "
                  "every CPU it may run on (with --workers 0 it computes with --threads)")
      ->check(CLI::NonNegativeNumber)
      ->capture_default_str();
  cmd->add_option("--run-dir", o->run_dir, "Run directory (default runs/<name>)");
  auto* r =
      cmd->add_option("--resume", *resume, "Resume from the latest valid checkpoint, or from PATH")->expected(0, 1);
  cmd->add_option("--stop-at-step", o->stop_at_step, "Stop (checkpointed) once N steps are done");
  cmd->add_flag("--no-eval", o->skip_eval, "Skip sampling and evaluation hooks");
  auto listen = std::make_shared<std::string>();
  cmd->add_option("--listen", *listen,
                  "Also accept workers from other hosts on this interface (name or IPv4 address; sets dds.listen)");
  cmd->add_flag(
      "--accept-build-mismatch", o->accept_build_mismatch,
      "Admit workers built differently (logged, recorded in build-mismatches.jsonl; results no longer bit for bit)");
  cmd->add_flag(
      "--accept-config-change", o->accept_config_change,
      "With --resume: continue although keys that change the training differ (recorded in config-changes.jsonl)");
  cmd->callback([o, resume, r, listen] {
    if (!listen->empty()) o->overrides.push_back("dds.listen=" + *listen);
    o->build_fingerprint = fingerprint();
    o->resume = r->count() > 0;
    o->resume_path = *resume;
    // `--resume key=value` is a plain --resume followed by an override, not a path.
    if (looks_like_override(o->resume_path)) {
      o->overrides.push_back(o->resume_path);
      o->resume_path.clear();
    }
    o->self_exe = self_exe();
    const int code = train(*o);
    if (code != 0) std::exit(code);
  });
}

void add_worker_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("worker", "Join a running training run as a worker");
  auto o = std::make_shared<WorkerProcessOptions>();
  cmd->add_option("--join", o->join, "The run directory (holds join.json) or a copy of its join.json")->required();
  cmd->add_option("--threads", o->threads, "Compute threads")->capture_default_str();
  cmd->add_option("--worker-id", o->worker_id, "Preferred worker id");
  cmd->add_option("--dds-config", o->dds_config,
                  "Cyclone DDS XML (default: the join file's: loopback, or made for the coordinator's address)");
  cmd->add_option("--data", o->data,
                  "This host's copy of the run's dataset (default: the coordinator's path; simulator data is generated "
                  "here when missing)");
  cmd->add_option("--join-timeout", o->join_timeout_s, "Seconds to wait for the coordinator")->capture_default_str();
  cmd->callback([o] {
    o->build_fingerprint = fingerprint();
    const int code = run_worker(*o);
    if (code != 0) std::exit(code);
  });
}

}  // namespace covar::cli
