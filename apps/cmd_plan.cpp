// covar plan CONFIG [--workers N] [--link GBIT/S,MS]: parameters per component, FLOPs per training sample,
// activation and state memory, and with workers the traffic per step and a projected step time.
#include <fmt/format.h>

#include <cmath>
#include <cstdio>

#include "apps/commands.h"
#include "core/error.h"
#include "model/plan.h"
#include "trainer/run_config.h"

namespace covar::cli {

void add_plan_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("plan", "Parameters, FLOPs, memory and traffic per step of a config");
  struct Opts {
    std::string config;
    std::vector<std::string> overrides;
    int workers = 0;
    double gflops = 100.0;
    double bandwidth_gbs = 1.0;
    std::string link;  // "GBIT/S,MS": a link's rate and one-way delay (overrides --bandwidth)
  };
  auto o = std::make_shared<Opts>();
  config_arg(cmd->add_option("config", o->config, "Run or model config (TOML)"))->required();
  overrides_arg(cmd->add_option("overrides", o->overrides, "key=value overrides"));
  cmd->add_option("--workers", o->workers, "Workers, for traffic and projected step time");
  cmd->add_option("--gflops", o->gflops, "Sustained GFLOP/s per worker for the projection")->capture_default_str();
  cmd->add_option("--bandwidth", o->bandwidth_gbs, "Coordinator link, GB/s, for the projection")->capture_default_str();
  cmd->add_option("--link", o->link,
                  "GBIT/S,MS: every link's rate (Gbit/s) and one-way delay (ms), for the projection (instead of "
                  "--bandwidth)");
  cmd->callback([o] {
    // --link "1,0.5": the rate in Gbit/s and the one-way delay in ms of every link.
    double delay_s = 0.0;
    if (!o->link.empty()) {
      double gbit = 0, ms = 0;
      char extra = 0;
      if (std::sscanf(o->link.c_str(), "%lf,%lf%c", &gbit, &ms, &extra) != 2 || !(gbit > 0) || !(ms >= 0) ||
          !std::isfinite(gbit) || !std::isfinite(ms))
        fail("--link '{}' must be GBIT/S,MS (e.g. 1,0.5): a positive rate and a delay >= 0", o->link);
      o->bandwidth_gbs = gbit / 8.0;
      delay_s = ms / 1000.0;
    }
    const RunConfig rc = load_run_config(o->config, o->overrides, false);
    const ModelConfig& m = rc.model;
    const ModelPlan p = plan_model(m, &rc.refine);
    auto human = [](double v, const char* unit) {
      const char* pre[] = {"", "K", "M", "G", "T", "P"};
      int i = 0;
      while (v >= 1000 && i < 5) v /= 1000, ++i;
      return fmt::format("{:.3g} {}{}", v, pre[i], unit);
    };
    fmt::print("config: {}\n", o->config);
    fmt::print(
        "model: F={} {}x{}x{} p={} tokens/frame={} C={} depth={} heads={} | T={} L={} "
        "C_a={} coupling={} head={} | text {} x {} ({})\n",
        m.frames, m.channels, m.height, m.width, m.patch, m.tokens_per_frame(), m.hidden, m.depth, m.heads,
        m.action_steps, m.action_dim, m.action_hidden, kind_name(m.coupling, kCouplingNames),
        kind_name(m.action_head, kActionHeadNames), m.text.tokens, m.text.width,
        kind_name(m.text.encoder, kTextSourceNames));
    fmt::print("\nparameters\n");
    for (const auto& [k, v] : p.params) fmt::print("  {:<10} {:>15L}  ({})\n", k, v, human(double(v), ""));
    fmt::print("  {:<10} {:>15L}  ({})\n", "total", p.total_params, human(double(p.total_params), ""));
    int64_t fresh = 0;
    for (const auto& [k, v] : p.params)
      if (k == "action" || k == "coupling" || k == "head") fresh += v;
    fmt::print("  new modules (action + coupling + head): {}\n", human(double(fresh), ""));
    fmt::print("\nper training sample (forward + backward, matrix products)\n");
    fmt::print("  co-generation model  {}  (forward {})\n", human(p.train_flops_per_sample, "FLOP"),
               human(p.forward_flops_per_sample, "FLOP"));
    fmt::print("  refinement model     {}\n", human(p.refine_train_flops_per_sample, "FLOP"));
    fmt::print("  activations (est.)   {}\n", human(p.activation_bytes_per_sample, "B"));
    fmt::print("\nstate: params + grads + AdamW moments + EMA = {}\n", human(p.state_bytes, "B"));
    const int B = rc.global_batch, S = rc.shards;
    fmt::print("step: global batch {} in {} shards: {} per step\n", B, S, human(p.train_flops_per_sample * B, "FLOP"));
    if (o->workers > 0) {
      const int N = o->workers;
      // co-training moves the co-generation model (the refinement model is far smaller)
      const double pbytes = 4.0 * double(p.total_params - (p.params.contains("refine") ? p.params.at("refine") : 0));
      // Both reductions (docs/training.md, "Reduction"): the workers' chain, where each worker
      // but the first receives its predecessor's sum and each sends one sum on (the last to the
      // coordinator); and the coordinator's, where every shard's gradient comes in. Workers with
      // no shard (N > S) are not counted.
      const int W = std::min(N, S);
      const double compute = p.train_flops_per_sample * B / (W * o->gflops * 1e9);
      const double coord_out = pbytes * W;
      fmt::print("\ntraffic per step with {} workers (the parameters out to each, gradients back)\n", N);
      const bool chain_default = rc.train.reduce == ReduceKind::kWorkers;
      for (const bool chain : {true, false}) {
        const double coord_in = chain ? pbytes : pbytes * S;
        const double first_in = pbytes, other_in = chain ? 2 * pbytes : pbytes;
        const double worker_out = chain ? pbytes : pbytes * double(S) / W;
        fmt::print("  train.reduce = \"{}\"{}\n", chain ? "workers" : "coordinator",
                   chain == chain_default ? " (this config)" : "");
        fmt::print("    coordinator: {} out, {} in\n", human(coord_out, "B"), human(coord_in, "B"));
        if (chain && W > 1)
          fmt::print("    per worker: {} in ({} the first), {} out\n", human(other_in, "B"), human(first_in, "B"),
                     human(worker_out, "B"));
        else
          fmt::print("    per worker: {} in, {} out{}\n", human(first_in, "B"), human(worker_out, "B"),
                     chain ? "" : " (averaged over the workers)");
        // The coordinator's link carries the most; the chain adds one worker-to-worker hop per
        // worker after the first on the critical path (its sum cannot leave before it arrives).
        // Delays on the critical path: the parameters out and the gradient(s) back, plus one per
        // worker-to-worker hop of the chain.
        const double transfer =
            (coord_out + coord_in + (chain ? pbytes * double(W - 1) : 0.0)) / (o->bandwidth_gbs * 1e9) +
            delay_s * (2.0 + (chain ? double(W - 1) : 0.0));
        fmt::print(
            "    projected step: compute {:.3f} s at {} GFLOP/s per worker + transfer {:.3f} s at "
            "{} GB/s{} = {:.3f} s\n",
            compute, o->gflops, transfer, o->bandwidth_gbs,
            delay_s > 0 ? fmt::format(", {} ms delay", delay_s * 1000) : std::string(), compute + transfer);
      }
    }
  });
}

}  // namespace covar::cli
