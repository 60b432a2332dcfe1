#include "report/report.h"

#include <fmt/format.h>
#include <fmt/ranges.h>
#include <toml++/toml.h>
#include <unistd.h>
#include <nlohmann/json.hpp>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <ctime>
#include <fstream>
#include <iterator>
#include <limits>
#include <optional>
#include <set>

#include "core/config_file.h"
#include "core/error.h"
#include "core/file_io.h"
#include "report/compare.h"
#include "report/run_data.h"
#include "report/svg.h"
#include "report/variants.h"

namespace covar {

namespace fs = std::filesystem;
using nlohmann::json;

namespace report {

namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

const char* kStyle = R"(
body{font:14px/1.4 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0;color:#1d2330;background:#f6f7f9}
main{max-width:1600px;margin:0 auto;padding:12px 24px 48px}
h1{font-size:22px;margin:8px 0 2px}h2{font-size:17px;margin:24px 0 8px;border-bottom:1px solid #d5d9e0;padding-bottom:4px}
.summary{color:#4a5263;margin:0 0 8px}
.warning{background:#fff4e0;border-left:4px solid #d98b00;padding:4px 12px;margin:8px 0}
.charts{display:grid;grid-template-columns:repeat(auto-fill,minmax(520px,1fr));gap:12px}
figure.chart{margin:0;background:#fff;border:1px solid #dde1e7;border-radius:6px;padding:8px}
figure.chart figcaption{font-weight:600;margin:0 0 4px}
figure.chart svg{width:100%;height:auto;display:block}
.plot-area{fill:#fff;stroke:#c9ced6}.grid{stroke:#eceef2}.tick{font-size:11px;fill:#6a7283}
.axis-label{font-size:12px;fill:#4a5263}.empty{fill:#98a0ad;font-size:14px}
.curve{fill:none;stroke-width:1.6;stroke-linejoin:round}.curve.smooth{display:none;stroke-width:2.2}
#smooth-toggle:checked~main .curve.smooth{display:inline}#smooth-toggle:checked~main .curve.raw{opacity:.3}
.stage-boundary line{stroke:#7a8294;stroke-dasharray:4 3}.stage-boundary text{font-size:11px;fill:#4a5263}
.resume-marker line{stroke:#d9480f;stroke-width:1.5;stroke-dasharray:2 2}.resume-marker text{font-size:11px;fill:#d9480f}
.point{fill:#1c7ed6;stroke:#fff;stroke-width:1}.scatter a:hover .point{fill:#d9480f}
.legend{font-size:12px;color:#4a5263;margin-top:4px}.legend .key{margin-right:14px;white-space:nowrap}
.legend i{display:inline-block;width:12px;height:3px;vertical-align:middle;margin-right:4px}
table{border-collapse:collapse;background:#fff;font-size:13px;margin-bottom:8px}
th,td{border:1px solid #dde1e7;padding:3px 8px;text-align:right;font-variant-numeric:tabular-nums}
th{background:#eef1f5}td.text,th.text{text-align:left}
.samples{display:flex;flex-wrap:wrap;gap:12px}.sample{margin:0;background:#fff;border:1px solid #dde1e7;padding:6px;border-radius:6px}
.sample .media{display:flex;flex-wrap:wrap;gap:8px;align-items:flex-start}
.sample img{image-rendering:pixelated;display:block;max-width:100%;min-width:256px}
.sample video{image-rendering:pixelated;display:block;width:192px;height:192px;background:#000}
pre#config{background:#fff;border:1px solid #dde1e7;padding:8px;overflow:auto;max-height:480px;font-size:12px}
.toggle{position:sticky;top:0;display:block;background:#f6f7f9e6;padding:6px 24px;border-bottom:1px solid #dde1e7;z-index:1}
#smooth-toggle{position:absolute;left:6px;top:9px}
i.swatch{display:inline-block;width:10px;height:10px;border-radius:2px;margin-right:6px;vertical-align:baseline}
)";

const char* kColors[] = {"#1d2330", "#1c7ed6", "#e8590c", "#2f9e44", "#ae3ec9", "#f08c00"};

std::string generated_at() {
  const std::time_t t = std::time(nullptr);
  char buf[64];
  std::strftime(buf, sizeof buf, "%Y-%m-%d %H:%M:%S UTC", std::gmtime(&t));
  return buf;
}

std::string head(const std::string& title) {
  return fmt::format(
      "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
      "<meta name=\"viewport\" content=\"width=device-width,initial-scale=1\">"
      "<meta name=\"generator\" content=\"covar report\"><title>{}</title><style>{}</style></head>\n",
      escape_html(title), kStyle);
}

double number_or_nan(const json& r, const std::string& key) {
  const auto it = r.find(key);
  if (it == r.end()) return kNaN;
  if (it->is_number()) return it->get<double>();
  if (it->is_boolean()) return it->get<bool>() ? 1 : 0;
  return kNaN;
}

std::string repr(const json& v) {
  return v.is_null() ? "" : v.dump();
}

Series series_of(const std::vector<MetricsRow>& rows, const std::string& key, const std::string& label, int color) {
  Series s{key, label, kColors[color % 6], {}, {}, ""};
  for (const auto& row : rows) {
    s.x.push_back(double(row.step));
    s.y.push_back(number_or_nan(row.record, key));
    if (row.record.contains(key)) s.last_repr = repr(row.record[key]);
  }
  return s;
}

Series series_of(const RunData& d, const std::string& key, const std::string& label, int color) {
  return series_of(d.metrics, key, label, color);
}

// The phrasing sets of an eval JSON's success tables, in report order, with their labels.
constexpr std::pair<const char*, const char*> kPhrasingSets[] = {{"train", "training phrasings"},
                                                                 {"held_out", "held-out phrasings"}};
constexpr std::pair<const char*, const char*> kSuccessKinds[] = {{"success", "coarse actions"},
                                                                 {"success_refined", "refined"}};

// Rollout success from the evaluation lines of metrics.jsonl: overall rate per phrasing set
// (and refined), and per task group of one phrasing set. Rates, so the y axis is [0, 1].
std::vector<std::string> success_charts(const RunData& d, const std::vector<Marker>& markers) {
  auto chart = [&](const std::string& id, const std::string& title, std::vector<Series> series) {
    LineChart c{id, title, "success rate", std::move(series), markers, false, false};
    c.y_min = 0, c.y_max = 1;
    c.dots = true;  // a few evaluations: points, not just a line
    if (!d.metrics.empty()) c.x_min = double(d.metrics.front().step), c.x_max = double(d.metrics.back().step);
    return render(c);
  };
  std::vector<Series> overall;
  int color = 1;
  for (const auto& [kind, kind_label] : kSuccessKinds)
    for (const auto& [set, set_label] : kPhrasingSets)
      overall.push_back(series_of(d.eval_lines, fmt::format("{}_{}", kind, set),
                                  std::string(kind) == "success" ? set_label : fmt::format("refined, {}", set_label),
                                  color++));
  // Per group: training phrasings when evaluated, else held-out ones.
  std::string set = "train", set_label = "training phrasings";
  const bool any_train = std::any_of(d.eval_lines.begin(), d.eval_lines.end(),
                                     [](const MetricsRow& r) { return r.record.contains("success_train"); });
  if (!any_train) set = "held_out", set_label = "held-out phrasings";
  const std::string prefix = "success_" + set + "/";
  std::vector<std::string> groups;
  for (const auto& row : d.eval_lines)
    for (const auto& [k, v] : row.record.items())
      if (k.rfind(prefix, 0) == 0 && std::find(groups.begin(), groups.end(), k.substr(prefix.size())) == groups.end())
        groups.push_back(k.substr(prefix.size()));
  std::sort(groups.begin(), groups.end());
  std::vector<Series> by_group;
  for (size_t i = 0; i < groups.size(); ++i)
    by_group.push_back(series_of(d.eval_lines, prefix + groups[i], groups[i], int(i)));
  return {chart("chart-success", "Rollout success (fresh scenes)", std::move(overall)),
          chart("chart-success-groups", fmt::format("Success by task group ({})", set_label), std::move(by_group))};
}

std::vector<Marker> markers_of(const RunData& d) {
  std::vector<Marker> m;
  std::string stage;
  for (const auto& row : d.metrics) {
    const std::string s = row.record.value("stage", std::string());
    if (!stage.empty() && s != stage) m.push_back({double(row.step) - 0.5, row.step, s, "stage-boundary"});
    stage = s;
  }
  for (const auto& r : d.resumes)
    m.push_back({double(r.step) + 0.5, r.step, fmt::format("resumed at step {}", r.step), "resume-marker"});
  return m;
}

bool all_positive(const std::vector<Series>& ss) {
  bool any = false;
  for (const auto& s : ss)
    for (double v : s.y)
      if (std::isfinite(v)) {
        if (v <= 0) return false;
        any = true;
      }
  return any;
}

std::string cell(const json& e, const std::string& key) {
  const double v = number_or_nan(e, key);
  return std::isfinite(v) ? fmt::format("<td title=\"{}\">{}</td>", num(v), num4(v)) : "<td>–</td>";
}

std::string rate_cell(const json& success, const std::string& group) {
  if (!success.is_object() || !success.contains(group)) return "<td>–</td>";
  const json& g = success[group];
  const double rate = number_or_nan(g, "rate");
  return fmt::format("<td data-rate=\"{}\">{:.1f}% <small>({}/{})</small></td>", num(rate), rate * 100,
                     g.value("successes", 0), g.value("trials", 0));
}

// An eval JSON's success table of one kind ("success", "success_refined") and phrasing set
// ("train", "held_out"): group -> {successes, trials, rate}; null when absent.
const json* success_table(const json& e, const std::string& kind, const std::string& set) {
  const auto k = e.find(kind);
  if (k == e.end() || !k->is_object()) return nullptr;
  const auto t = k->find(set);
  return t != k->end() && t->is_object() ? &*t : nullptr;
}

// The task groups of the success tables in evals (an entry that is not an object has none), in
// first-seen order, then "all".
std::vector<std::string> success_groups(const std::vector<json>& evals) {
  std::vector<std::string> groups;
  for (const auto& e : evals)
    if (e.is_object())
      for (const auto& [kind, kind_label] : kSuccessKinds)
        for (const auto& [set, set_label] : kPhrasingSets)
          if (const json* t = success_table(e, kind, set))
            for (const auto& [g, v] : t->items())
              if (g != "all" && std::find(groups.begin(), groups.end(), g) == groups.end()) groups.push_back(g);
  groups.push_back("all");
  return groups;
}

std::string eval_tables(const RunData& d) {
  if (d.evals.empty()) return "<p id=\"eval-none\">No evaluation yet.</p>\n";
  std::string o =
      "<table id=\"eval-table\"><thead><tr><th>step</th><th class=\"text\">stage</th><th class=\"text\">execution</th>"
      "<th>PSNR (dB)</th><th>SSIM</th><th>action MSE</th><th>action L1</th><th>action MSE raw</th><th>action L1 "
      "raw</th>"
      "<th>video clips</th>";
  for (const auto& [kind, kind_label] : kSuccessKinds)
    for (const auto& [set, set_label] : kPhrasingSets)
      o += fmt::format("<th data-kind=\"{}\" data-set=\"{}\">{}{}</th>", kind, set,
                       std::string(kind) == "success" ? "success, " : "refined, ", set_label);
  o += "</tr></thead><tbody>\n";
  for (const auto& e : d.evals) {
    o += fmt::format(
        "<tr class=\"eval-row\" data-step=\"{}\"><td>{}</td><td class=\"text\">{}</td><td class=\"text\">{}</td>",
        e.value("step", 0), e.value("step", 0), escape_html(e.value("stage", std::string())),
        escape_html(e.value("mode", std::string("–"))));
    for (const char* k : {"psnr", "ssim", "action_mse", "action_l1", "action_mse_raw", "action_l1_raw", "video_clips"})
      o += cell(e, k);
    for (const auto& [kind, kind_label] : kSuccessKinds)
      for (const auto& [set, set_label] : kPhrasingSets) {
        const json* t = success_table(e, kind, set);
        o += t ? rate_cell(*t, "all") : "<td>–</td>";
      }
    o += "</tr>\n";
  }
  o += "</tbody></table>\n";

  const std::vector<std::string> groups = success_groups(d.evals);
  o += "<table id=\"success-table\"><thead><tr><th>step</th><th class=\"text\">policy</th><th "
       "class=\"text\">phrasings</th>";
  for (const auto& g : groups) o += fmt::format("<th>{}</th>", escape_html(g));
  o += "</tr></thead><tbody>\n";
  for (const auto& e : d.evals)
    for (const auto& [kind, kind_label] : kSuccessKinds)
      for (const auto& [set, set_label] : kPhrasingSets) {
        const json* t = success_table(e, kind, set);
        if (!t) continue;
        o += fmt::format(
            "<tr class=\"success-row\" data-kind=\"{}\" data-set=\"{}\" data-step=\"{}\"><td>{}</td>"
            "<td class=\"text\">{}</td><td class=\"text\">{}</td>",
            kind, set, e.value("step", 0), e.value("step", 0), kind_label, set_label);
        for (const auto& g : groups) o += rate_cell(*t, g);
        o += "</tr>\n";
      }
  o += "</tbody></table>\n";
  return o;
}

// A clip larger than this is linked, not embedded (a page stays a page, not a video archive).
constexpr size_t kMaxEmbeddedVideo = size_t(16) << 20;

std::string samples_section(const RunData& d, const fs::path& out_dir) {
  if (d.samples.empty()) return "<p id=\"samples-none\">No samples yet.</p>\n";
  std::string o = fmt::format(
      "<p class=\"summary\">Step {}: ground truth (top row) over generated frames (bottom row), and the generated "
      "frames as a video; trajectories generated <span style=\"color:#1c7ed6\">blue</span>, ground truth "
      "<span style=\"color:#e03131\">red</span>.</p>"
      "<div class=\"samples\" id=\"samples-latest\" data-step=\"{}\">\n",
      d.samples_step, d.samples_step);
  for (const auto& s : d.samples) {
    std::string instr = s.instruction;
    while (!instr.empty() && (instr.back() == '\n' || instr.back() == '\r')) instr.pop_back();
    o += fmt::format(
        "<figure class=\"sample\" data-file=\"{}\"><div class=\"media\"><img alt=\"{}\" "
        "src=\"data:image/png;base64,{}\">",
        escape_html(s.png.filename().string()), escape_html(instr), base64(read_text(s.png)));
    // Browsers play H.264 only; an mp4v clip (a build without libx264, or an older run) is linked.
    std::string clip_note;
    if (!s.mp4.empty() && s.mp4_codec == "avc1" && fs::file_size(s.mp4) <= kMaxEmbeddedVideo)
      o += fmt::format(
          "<video class=\"clip\" data-file=\"{}\" data-codec=\"{}\" controls loop muted playsinline "
          "preload=\"auto\" src=\"data:video/mp4;base64,{}\"></video>",
          escape_html(s.mp4.filename().string()), s.mp4_codec, base64(read_text(s.mp4)));
    else if (!s.mp4.empty())
      clip_note = s.mp4_codec == "avc1"
                      ? " (too large to embed)"
                      : fmt::format(" ({}, which browsers do not play)",
                                    escape_html(s.mp4_codec.empty() ? "not a complete MP4" : s.mp4_codec));
    o += fmt::format("</div><figcaption>{}", escape_html(instr.empty() ? s.png.filename().string() : instr));
    if (!s.mp4.empty())
      o += fmt::format(" · <a class=\"clip\" href=\"{}\">clip</a>{}",
                       escape_html(fs::relative(fs::absolute(s.mp4), out_dir).generic_string()), clip_note);
    o += "</figcaption></figure>\n";
  }
  return o + "</div>\n";
}

}  // namespace

std::string base64(const std::string& in) {
  static const char* t = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
  std::string o;
  o.reserve((in.size() + 2) / 3 * 4);
  size_t i = 0;
  for (; i + 2 < in.size(); i += 3) {
    const uint32_t v = uint32_t(uint8_t(in[i])) << 16 | uint32_t(uint8_t(in[i + 1])) << 8 | uint8_t(in[i + 2]);
    o += t[v >> 18], o += t[(v >> 12) & 63], o += t[(v >> 6) & 63], o += t[v & 63];
  }
  if (i + 1 == in.size()) {
    const uint32_t v = uint32_t(uint8_t(in[i])) << 16;
    o += t[v >> 18], o += t[(v >> 12) & 63], o += "==";
  } else if (i + 2 == in.size()) {
    const uint32_t v = uint32_t(uint8_t(in[i])) << 16 | uint32_t(uint8_t(in[i + 1])) << 8;
    o += t[v >> 18], o += t[(v >> 12) & 63], o += t[(v >> 6) & 63], o += '=';
  }
  return o;
}

std::string render_run_page(const RunData& d, const fs::path& out_dir) {
  const int64_t last_step = d.metrics.empty() ? 0 : d.metrics.back().step;
  const std::string stage = d.metrics.empty() ? "" : d.metrics.back().record.value("stage", std::string());
  std::string o = head("covar report: " + d.name);
  o += "<body class=\"run-report\">\n<input type=\"checkbox\" id=\"smooth-toggle\">"
       "<label class=\"toggle\" for=\"smooth-toggle\">smooth the curves (EMA, weight 0.8; raw curves stay, "
       "faded)</label>\n<main>\n";
  o += fmt::format("<h1 id=\"run-name\">{}</h1>\n", escape_html(d.name));
  o += fmt::format(
      "<p class=\"summary\" id=\"run-summary\" data-last-step=\"{}\" data-planned-steps=\"{}\" data-finished=\"{}\">"
      "step {}{} · stage {} · {} · {} resume{} · {} evaluation{} · page written {}</p>\n",
      last_step, d.planned_steps, d.finished ? "true" : "false", last_step,
      d.planned_steps > 0 ? fmt::format(" of {}", d.planned_steps) : "", escape_html(stage.empty() ? "–" : stage),
      d.finished ? "finished" : "in progress (or stopped)", d.resumes.size(), d.resumes.size() == 1 ? "" : "s",
      d.evals.size(), d.evals.size() == 1 ? "" : "s", generated_at());
  if (!d.build_mismatches.empty()) {
    o += "<div class=\"warning\" id=\"build-mismatches\"><p>Workers of another build were admitted "
         "(<code>--accept-build-mismatch</code>): these results are not guaranteed bit for bit.</p><ul>";
    for (const auto& m : d.build_mismatches) o += "<li>" + escape_html(m) + "</li>";
    o += "</ul></div>\n";
  }
  if (!d.resumes.empty()) {
    o += "<ul id=\"resumes\">";
    for (const auto& r : d.resumes)
      o += fmt::format("<li class=\"resume\" data-step=\"{}\">resumed at step {}: <code>{}</code></li>", r.step, r.step,
                       escape_html(r.line));
    o += "</ul>\n";
  }

  // The last metrics line, as a table for people: reals to 4 significant digits (the exact value
  // as metrics.jsonl has it in the cell's title), booleans as yes / no.
  if (!d.metrics.empty()) {
    o += "<table id=\"latest-metrics\"><thead><tr>";
    const json& last = d.metrics.back().record;
    for (const auto& [k, v] : last.items()) o += fmt::format("<th>{}</th>", escape_html(k));
    o += "</tr></thead><tbody><tr>";
    for (const auto& [k, v] : last.items()) {
      const std::string exact = v.is_string() ? v.get<std::string>() : v.dump();
      const std::string shown = v.is_number_float() ? num4(v.get<double>())
                                : v.is_boolean()    ? (v.get<bool>() ? "yes" : "no")
                                                    : exact;
      o += fmt::format("<td data-key=\"{}\" title=\"{}\">{}</td>", escape_html(k), escape_html(exact),
                       escape_html(shown));
    }
    o += "</tr></tbody></table>\n";
  }

  const auto markers = markers_of(d);
  auto chart = [&](const std::string& id, const std::string& title, const std::string& y_label,
                   std::vector<Series> series, bool log_if_positive) {
    LineChart c{id, title, y_label, std::move(series), markers, false, true};
    c.log_y = log_if_positive && all_positive(c.series);
    if (c.log_y) c.y_label += " (log)";
    return render(c);
  };
  o += "<h2>Losses and success</h2>\n<div class=\"charts\">\n";
  o += chart("chart-loss", "Loss by modality", "loss",
             {series_of(d, "loss", "total", 0), series_of(d, "loss_video", "video", 1),
              series_of(d, "loss_action", "action", 2), series_of(d, "loss_refine", "refinement", 3)},
             true);
  for (const auto& c : success_charts(d, markers)) o += c;
  o += chart("chart-loss-video", "Video loss", "loss", {series_of(d, "loss_video", "video", 1)}, false);
  o += chart("chart-loss-action", "Action loss", "loss", {series_of(d, "loss_action", "action", 2)}, false);
  o += chart("chart-loss-refine", "Refinement loss", "loss", {series_of(d, "loss_refine", "refinement", 3)}, false);
  o += "</div>\n<h2>Optimisation</h2>\n<div class=\"charts\">\n";
  o += chart("chart-lr", "Learning rate", "lr", {series_of(d, "lr", "lr", 1)}, false);
  o += chart("chart-grad-norm", "Gradient norm (before clipping)", "grad norm",
             {series_of(d, "grad_norm", "grad norm", 4)}, true);
  // A count, not the per-step boolean (a 0/1 curve says less than the count's steps do).
  o += chart("chart-skipped", "Skipped steps (non-finite gradients)", "count",
             {series_of(d, "skipped_steps", "skipped so far", 2)}, false);
  o += chart("chart-throughput", "Throughput", "samples/s", {series_of(d, "samples_per_s", "samples/s", 3)}, false);
  o += "</div>\n<h2>Evaluations</h2>\n" + eval_tables(d);
  o += "<h2>Latest samples</h2>\n" + samples_section(d, out_dir);
  o += "<h2>Resolved config</h2>\n";
  o += d.config_text.empty() ? "<p id=\"config-none\">No config.toml.</p>\n"
                             : "<pre id=\"config\">" + escape_html(d.config_text) + "</pre>\n";
  o += "</main></body></html>\n";
  return o;
}

namespace {

// One colour per run on the comparison page (Tableau 10).
const char* kRunColors[] = {"#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd",
                            "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"};

std::string render_compare_page(const std::vector<RunData>& runs, const std::vector<json>& latest,
                                const std::vector<std::string>& names, const ConfigDiff& diff,
                                const fs::path& out_dir) {
  COVAR_ASSERT(runs.size() == latest.size() && runs.size() == names.size());
  auto color = [](size_t r) { return kRunColors[r % std::size(kRunColors)]; };
  std::string o = head(fmt::format("covar report: {} runs compared", runs.size()));
  o += "<body class=\"compare-report\">\n<input type=\"checkbox\" id=\"smooth-toggle\">"
       "<label class=\"toggle\" for=\"smooth-toggle\">smooth the curves (EMA, weight 0.8; raw curves stay, "
       "faded)</label>\n<main>\n";
  o += fmt::format("<h1 id=\"compare-name\">{} runs compared</h1>\n", runs.size());
  o += fmt::format(
      "<p class=\"summary\" id=\"compare-summary\" data-runs=\"{}\" data-differing-keys=\"{}\">"
      "Config keys in which the runs differ: {} · page written {}</p>\n",
      runs.size(), diff.keys.size(),
      diff.keys.empty() ? std::string("none") : escape_html(fmt::format("{}", fmt::join(diff.keys, ", "))),
      generated_at());

  // The runs: name, colour, where, how far, and their values of the differing keys.
  o += "<table id=\"runs-table\"><thead><tr><th class=\"text\">run</th><th class=\"text\">directory</th>"
       "<th>last step</th><th>planned</th><th class=\"text\">finished</th><th>last loss</th><th>evaluated at</th>"
       "<th>PSNR (dB)</th><th>action MSE</th>";
  for (const auto& k : diff.keys)
    o += fmt::format("<th class=\"config-key\" data-key=\"{}\">{}</th>", escape_html(k), escape_html(k));
  o += "</tr></thead><tbody>\n";
  for (size_t r = 0; r < runs.size(); ++r) {
    const RunData& d = runs[r];
    const fs::path page = d.root / "report.html";
    const std::string dir = fs::is_regular_file(page)
                                ? fmt::format("<a class=\"run-report\" href=\"{}\">{}</a>",
                                              escape_html(fs::relative(fs::absolute(page), out_dir).generic_string()),
                                              escape_html(d.root.generic_string()))
                                : escape_html(d.root.generic_string());
    const json* last = d.metrics.empty() ? nullptr : &d.metrics.back().record;
    o += fmt::format(
        "<tr class=\"run\" data-run=\"{}\"><td class=\"text\"><i class=\"swatch\" style=\"background:{}\"></i>{}</td>"
        "<td class=\"text\">{}</td><td>{}</td><td>{}</td><td class=\"text\">{}</td>{}",
        escape_html(names[r]), color(r), escape_html(names[r]), dir, d.metrics.empty() ? 0 : d.metrics.back().step,
        d.planned_steps > 0 ? std::to_string(d.planned_steps) : "–", d.finished ? "yes" : "no",
        last ? cell(*last, "loss") : "<td>–</td>");
    o += latest[r].is_object() ? fmt::format("<td>{}</td>", latest[r].value("step", 0)) + cell(latest[r], "psnr") +
                                     cell(latest[r], "action_mse")
                               : "<td>–</td><td>–</td><td>–</td>";
    for (size_t k = 0; k < diff.keys.size(); ++k)
      o += fmt::format("<td class=\"config-value text\" data-key=\"{}\">{}</td>", escape_html(diff.keys[k]),
                       escape_html(diff.values[r][k]));
    o += "</tr>\n";
  }
  o += "</tbody></table>\n";

  // One series per run of one metric, in the run's colour, labelled by name and differing keys.
  auto per_run = [&](const std::string& key, bool evals) {
    std::vector<Series> ss;
    for (size_t r = 0; r < runs.size(); ++r) {
      Series s = series_of(evals ? runs[r].eval_lines : runs[r].metrics, key, run_label(names[r], diff, r), 0);
      s.color = color(r);
      s.run = names[r];
      ss.push_back(std::move(s));
    }
    return ss;
  };
  auto chart = [&](const std::string& id, const std::string& title, const std::string& y_label, const std::string& key,
                   bool log_if_positive) {
    LineChart c{id, title, y_label, per_run(key, false), {}, false, true};
    c.log_y = log_if_positive && all_positive(c.series);
    if (c.log_y) c.y_label += " (log)";
    return render(c);
  };
  double x_lo = kNaN, x_hi = kNaN;  // success charts span every run's steps
  for (const auto& d : runs)
    if (!d.metrics.empty()) {
      x_lo = std::isnan(x_lo) ? double(d.metrics.front().step) : std::min(x_lo, double(d.metrics.front().step));
      x_hi = std::isnan(x_hi) ? double(d.metrics.back().step) : std::max(x_hi, double(d.metrics.back().step));
    }
  auto success_chart = [&](const std::string& id, const std::string& title, const std::string& key) {
    LineChart c{id, title, "success rate", per_run(key, true), {}, false, false};
    c.y_min = 0, c.y_max = 1, c.x_min = x_lo, c.x_max = x_hi;
    c.dots = true;
    return render(c);
  };
  o += "<h2>Losses and success</h2>\n<div class=\"charts\">\n";
  o += chart("chart-loss", "Total loss", "loss", "loss", true);
  for (const auto& [kind, kind_label] : kSuccessKinds)
    for (const auto& [set, set_label] : kPhrasingSets) {
      const std::string key = fmt::format("{}_{}", kind, set);
      const bool any = std::any_of(runs.begin(), runs.end(), [&](const RunData& d) {
        return std::any_of(d.eval_lines.begin(), d.eval_lines.end(),
                           [&](const MetricsRow& m) { return m.record.contains(key); });
      });
      if (!any && std::string(kind) == "success_refined") continue;  // no run has refinement
      o += success_chart(
          fmt::format("chart-{}", key),
          fmt::format("Rollout success, {}{}", std::string(kind) == "success" ? "" : "refined, ", set_label), key);
    }
  o += chart("chart-loss-video", "Video loss", "loss", "loss_video", false);
  o += chart("chart-loss-action", "Action loss", "loss", "loss_action", false);
  o += chart("chart-lr", "Learning rate", "lr", "lr", false);
  o += "</div>\n";

  // Final evaluations (eval/latest.json): success per task group, per policy and phrasing set.
  const std::vector<std::string> groups = success_groups(latest);
  o += "<h2>Final evaluations (<code>eval/latest.json</code>)</h2>\n<table id=\"final-eval\"><thead><tr>"
       "<th class=\"text\">run</th><th>step</th><th class=\"text\">policy</th><th class=\"text\">phrasings</th>";
  for (const auto& g : groups) o += fmt::format("<th>{}</th>", escape_html(g));
  o += "</tr></thead><tbody>\n";
  for (size_t r = 0; r < runs.size(); ++r) {
    const json& e = latest[r];
    if (!e.is_object()) {
      o += fmt::format(
          "<tr class=\"final-eval-none\" data-run=\"{}\"><td class=\"text\">{}</td><td colspan=\"{}\" "
          "class=\"text\">no evaluation yet</td></tr>\n",
          escape_html(names[r]), escape_html(names[r]), groups.size() + 3);
      continue;
    }
    bool any = false;
    for (const auto& [kind, kind_label] : kSuccessKinds)
      for (const auto& [set, set_label] : kPhrasingSets) {
        const json* t = success_table(e, kind, set);
        if (!t) continue;
        any = true;
        o += fmt::format(
            "<tr class=\"final-eval\" data-run=\"{}\" data-kind=\"{}\" data-set=\"{}\"><td class=\"text\">"
            "<i class=\"swatch\" style=\"background:{}\"></i>{}</td><td>{}</td><td class=\"text\">{}</td>"
            "<td class=\"text\">{}</td>",
            escape_html(names[r]), kind, set, color(r), escape_html(names[r]), e.value("step", 0), kind_label,
            set_label);
        for (const auto& g : groups) o += rate_cell(*t, g);
        o += "</tr>\n";
      }
    if (!any)
      o += fmt::format(
          "<tr class=\"final-eval\" data-run=\"{}\"><td class=\"text\">{}</td><td>{}</td><td colspan=\"{}\" "
          "class=\"text\">no success rates (no rollouts in this evaluation)</td></tr>\n",
          escape_html(names[r]), escape_html(names[r]), e.value("step", 0), groups.size() + 2);
  }
  o += "</tbody></table>\n</main></body></html>\n";
  return o;
}

}  // namespace

}  // namespace report

namespace {

void write_atomic(const fs::path& out, const std::string& text) {
  const fs::path dir = out.parent_path().empty() ? fs::path(".") : out.parent_path();
  if (!fs::is_directory(dir)) fail("{}: the output directory does not exist", dir.string());
  write_file_atomic(out, text);
}

// "62.5 ± 4.1%" with the exact numbers as data attributes; "–" when not measured.
std::string stat_cell(const report::MeanSd& m, const std::string& column, const std::string& group) {
  using report::num;
  if (m.n == 0)
    return fmt::format("<td class=\"stat\" data-column=\"{}\" data-group=\"{}\" data-n=\"0\">–</td>", column, group);
  const std::string sd = std::isfinite(m.sd) ? fmt::format("{:.1f}", 100 * m.sd) : "–";
  return fmt::format(
      "<td class=\"stat\" data-column=\"{}\" data-group=\"{}\" data-n=\"{}\" data-mean=\"{}\" data-sd=\"{}\" "
      "title=\"n = {}\">{:.1f} ± {}%</td>",
      column, group, m.n, num(m.mean), std::isfinite(m.sd) ? num(m.sd) : "", m.n, 100 * m.mean, sd);
}

// Success by variant (report/variants.h): the overall table, then one table per column by group.
std::string variants_section(const report::VariantSummary& vs) {
  using report::escape_html;
  std::string o =
      fmt::format("<h2>Success by variant: mean ± sd over <code>{}</code></h2>\n", escape_html(vs.replicate_key));
  if (!vs.has_success())
    return o + "<p id=\"variants-none\">No finished trial has success rates (eval/latest.json) yet.</p>\n";
  o += fmt::format(
      "<p class=\"summary\">Trials grouped by every swept key except <code>{}</code>; each cell is the mean ± "
      "sample standard deviation (n − 1) over the group's finished trials of the success rate in their final "
      "<code>eval/latest.json</code>.</p>\n",
      escape_html(vs.replicate_key));
  auto stat = [](const report::VariantStats& v, const std::string& col, const std::string& g) {
    const auto c = v.success.find(col);
    if (c == v.success.end()) return report::MeanSd{};
    const auto s = c->second.find(g);
    return s == c->second.end() ? report::MeanSd{} : s->second;
  };
  o += fmt::format(
      "<table id=\"variants-table\"><thead><tr><th class=\"text\">variant</th><th class=\"text\">{}</th>"
      "<th>n</th><th>{}</th>",
      escape_html(vs.replicate_key), escape_html(vs.objective));
  for (const auto& col : vs.columns)
    o += fmt::format("<th data-column=\"{}\">{}</th>", col, escape_html(report::column_label(col)));
  o += "</tr></thead><tbody>\n";
  for (const auto& v : vs.variants) {
    std::string reps;
    for (const auto& r : v.replicates)
      reps += (reps.empty() ? "" : ", ") + (r.is_string() ? r.get<std::string>() : r.dump());
    o += fmt::format(
        "<tr class=\"variant\" data-variant=\"{}\"><td class=\"text\">{}</td><td class=\"text\">{}</td><td>{}</td>",
        escape_html(v.label), escape_html(v.label), escape_html(reps), int(v.trials.size()) - v.without_eval);
    const auto& ob = v.objective;
    o += ob.n == 0 ? std::string("<td class=\"objective\">–</td>")
                   : fmt::format("<td class=\"objective\" data-mean=\"{}\">{} ± {}</td>", report::num(ob.mean),
                                 report::num4(ob.mean), std::isfinite(ob.sd) ? report::num4(ob.sd) : "–");
    for (const auto& col : vs.columns) o += stat_cell(stat(v, col, "all"), col, "all");
    o += "</tr>\n";
  }
  o += "</tbody></table>\n";
  for (const auto& col : vs.columns) {
    o += fmt::format(
        "<h3>{}, by task group</h3>\n<table class=\"variant-groups\" data-column=\"{}\"><thead><tr>"
        "<th class=\"text\">variant</th>",
        escape_html(report::column_label(col)), col);
    for (const auto& g : vs.groups) o += fmt::format("<th>{}</th>", escape_html(g));
    o += "</tr></thead><tbody>\n";
    for (const auto& v : vs.variants) {
      o += fmt::format("<tr class=\"variant\" data-variant=\"{}\"><td class=\"text\">{}</td>", escape_html(v.label),
                       escape_html(v.label));
      for (const auto& g : vs.groups) o += stat_cell(stat(v, col, g), col, g);
      o += "</tr>\n";
    }
    o += "</tbody></table>\n";
  }
  return o;
}

struct Trial {
  int64_t index = 0;
  nlohmann::ordered_json params;
  std::optional<double> objective;
  std::string status, error, run_dir;
  double seconds = std::numeric_limits<double>::quiet_NaN();
  fs::path run_path;
  std::string link, no_report;
};

}  // namespace

bool is_sweep_dir(const fs::path& dir) {
  return fs::is_regular_file(dir / "trials.jsonl");
}

void write_run_report(const fs::path& run_dir, const fs::path& out) {
  const report::RunData d = report::load_run(run_dir);
  write_atomic(out, report::render_run_page(d, fs::absolute(out).parent_path()));
}

void write_sweep_report(const fs::path& sweep_dir, const fs::path& out) {
  using namespace report;
  if (!fs::is_directory(sweep_dir)) fail("{}: no such sweep directory", sweep_dir.string());
  const fs::path jsonl = sweep_dir / "trials.jsonl";
  if (!fs::is_regular_file(jsonl)) fail("{}: not found (is {} a sweep directory?)", jsonl.string(), sweep_dir.string());
  std::string mode = "minimize", objective = "objective",
              name = fs::absolute(sweep_dir).lexically_normal().filename().string();
  std::string replicate_key = "seed";
  if (fs::is_regular_file(sweep_dir / "sweep.toml")) {
    try {
      const toml::table t = toml::parse_file((sweep_dir / "sweep.toml").string());
      mode = t["mode"].value_or(mode);
      objective = t["objective"].value_or(objective);
      name = t["name"].value_or(name);
      replicate_key = t["replicate_key"].value_or(replicate_key);
    } catch (const toml::parse_error& e) {
      fail("{}:{}: {}", (sweep_dir / "sweep.toml").string(), e.source().begin.line, e.description());
    }
  }
  const bool maximize = mode == "maximize" || mode == "max";

  std::vector<Trial> trials;
  std::vector<std::string> keys;
  const std::string text = read_text(jsonl);
  size_t pos = 0;
  int line_no = 0;
  while (pos < text.size()) {
    const size_t nl = text.find('\n', pos);
    ++line_no;
    if (nl == std::string::npos) break;  // being appended
    const std::string line = text.substr(pos, nl - pos);
    pos = nl + 1;
    if (line.find_first_not_of(" \t\r") == std::string::npos) continue;
    json j;
    try {
      j = json::parse(line);
    } catch (const json::exception& e) {
      fail("{}:{}: malformed JSON line ({})", jsonl.string(), line_no, e.what());
    }
    if (!j.is_object() || !j.contains("trial") || !j["trial"].is_number_integer() || !j.contains("params") ||
        !j["params"].is_object())
      fail("{}:{}: a trial line needs an integer \"trial\" and a \"params\" object", jsonl.string(), line_no);
    Trial t;
    t.index = j["trial"].get<int64_t>();
    t.params = nlohmann::ordered_json::parse(line)["params"];  // in sweep order
    if (j.contains("objective") && j["objective"].is_number()) t.objective = j["objective"].get<double>();
    t.status = j.value("status", std::string());
    t.error = j.value("error", std::string());
    t.run_dir = j.value("run_dir", std::string());
    if (j.contains("seconds") && j["seconds"].is_number()) t.seconds = j["seconds"].get<double>();
    for (const auto& [k, v] : t.params.items())
      if (std::find(keys.begin(), keys.end(), k) == keys.end()) keys.push_back(k);
    trials.push_back(std::move(t));
  }

  // Ranked as summary.csv is (report::ranks_before).
  std::stable_sort(trials.begin(), trials.end(), [&](const Trial& a, const Trial& b) {
    return ranks_before({a.status, a.objective, a.index}, {b.status, b.objective, b.index}, maximize);
  });

  const fs::path out_dir = fs::absolute(out).parent_path();
  for (auto& t : trials) {
    if (t.run_dir.empty()) {
      t.no_report = "no run_dir";
      continue;
    }
    t.run_path = fs::path(t.run_dir).is_absolute() ? fs::path(t.run_dir) : sweep_dir / t.run_dir;
    try {
      const fs::path page = t.run_path / "report.html";
      write_run_report(t.run_path, page);
      t.link = fs::relative(fs::absolute(page), out_dir).generic_string();
    } catch (const Error& e) {
      t.no_report = e.what();
    }
  }

  std::string o = report::head("covar sweep: " + name);
  o += "<body class=\"sweep-report\"><main>\n";
  o += fmt::format("<h1 id=\"sweep-name\">{}</h1>\n", escape_html(name));
  size_t done = 0;
  for (const auto& t : trials) done += t.objective ? 1 : 0;
  o += fmt::format(
      "<p class=\"summary\" id=\"sweep-summary\" data-trials=\"{}\">{} trials, {} with an objective · {} ({}) · page "
      "written {}</p>\n",
      trials.size(), trials.size(), done, escape_html(objective), maximize ? "maximize" : "minimize",
      report::generated_at());
  std::vector<report::TrialRef> refs;
  for (const auto& t : trials)
    if (!t.run_path.empty()) refs.push_back({t.index, t.params, t.status, t.objective, t.run_path});
  o += variants_section(report::summarize_variants(refs, replicate_key, objective));
  o += "<h2>Trials, best first</h2>\n<table id=\"trials-table\"><thead><tr><th>rank</th><th>trial</th><th "
       "class=\"text\">status</th>";
  o += fmt::format("<th>{}</th>", escape_html(objective));
  for (const auto& k : keys) o += fmt::format("<th class=\"param\">{}</th>", escape_html(k));
  o += "<th>seconds</th><th class=\"text\">report</th></tr></thead><tbody>\n";
  int rank = 0;
  for (const auto& t : trials) {
    ++rank;
    o += fmt::format(
        "<tr class=\"trial\" data-trial=\"{}\" data-rank=\"{}\"><td>{}</td><td>{}</td><td class=\"text\">{}</td>",
        t.index, rank, rank, t.index, escape_html(t.status));
    o += t.objective ? fmt::format("<td class=\"objective\" title=\"{}\">{}</td>", num(*t.objective), num(*t.objective))
                     : "<td class=\"objective\">–</td>";
    for (const auto& k : keys)
      o += t.params.contains(k)
               ? fmt::format("<td>{}</td>",
                             escape_html(t.params[k].is_string() ? t.params[k].get<std::string>() : t.params[k].dump()))
               : "<td>–</td>";
    o += std::isfinite(t.seconds) ? fmt::format("<td>{:.1f}</td>", t.seconds) : "<td>–</td>";
    if (!t.link.empty())
      o += fmt::format("<td class=\"text\"><a class=\"trial-report\" href=\"{}\">{}</a></td>", escape_html(t.link),
                       escape_html(t.run_dir));
    else
      o += fmt::format("<td class=\"text no-report\">{}{}</td>", escape_html(t.run_dir),
                       t.error.empty() ? "" : " · " + escape_html(t.error));
    o += "</tr>\n";
  }
  o += "</tbody></table>\n<h2>Objective against each swept parameter</h2>\n<div class=\"charts\">\n";
  for (size_t i = 0; i < keys.size(); ++i) {
    ScatterChart c;
    c.id = fmt::format("chart-param-{}", i);
    c.title = keys[i];
    c.x_label = keys[i];
    c.y_label = objective;
    bool numeric = true;
    double lo = std::numeric_limits<double>::infinity(), hi = 0;
    for (const auto& t : trials)
      if (t.params.contains(keys[i])) {
        const auto& v = t.params[keys[i]];
        if (!v.is_number())
          numeric = false;
        else
          lo = std::min(lo, v.get<double>()), hi = std::max(hi, v.get<double>());
      }
    if (!numeric)
      for (const auto& t : trials)
        if (t.params.contains(keys[i])) {
          const auto& v = t.params[keys[i]];
          const std::string s = v.is_string() ? v.get<std::string>() : v.dump();
          if (std::find(c.categories.begin(), c.categories.end(), s) == c.categories.end()) c.categories.push_back(s);
        }
    c.log_x = numeric && lo > 0 && hi / lo >= 10;
    for (const auto& t : trials) {
      if (!t.objective || !t.params.contains(keys[i])) continue;
      const auto& v = t.params[keys[i]];
      const std::string vs = v.is_string() ? v.get<std::string>() : v.dump();
      const double x = numeric ? v.get<double>()
                               : double(std::find(c.categories.begin(), c.categories.end(), vs) - c.categories.begin());
      c.points.push_back({x, *t.objective,
                          fmt::format("trial {}: {} = {}, {} = {}", t.index, keys[i], vs, objective, num(*t.objective)),
                          t.link});
    }
    std::string svg = render(c);
    // data-param names the swept key for tests and readers.
    svg.insert(svg.find('>'), fmt::format(" data-param=\"{}\"", escape_html(keys[i])));
    o += svg;
  }
  o += "</div>\n</main></body></html>\n";
  write_atomic(out, o);
}

void write_compare_report(const std::vector<fs::path>& run_dirs, const fs::path& out) {
  using namespace report;
  COVAR_ASSERT(!run_dirs.empty());
  std::vector<RunData> runs;
  std::vector<json> latest;
  std::vector<std::map<std::string, std::string>> configs;
  for (const auto& dir : run_dirs) {
    if (is_sweep_dir(dir))
      fail("{}: a sweep directory; compare its trials' run directories, or report the sweep alone", dir.string());
    runs.push_back(load_run(dir));
    const fs::path config = dir / "config.toml";
    // load_run has parsed it already (and named the line of a syntax error).
    configs.push_back(runs.back().config_text.empty()
                          ? std::map<std::string, std::string>{}
                          : flatten_config(toml::parse(runs.back().config_text, config.string())));
    const fs::path l = dir / "eval" / "latest.json";
    json e = nullptr;
    if (fs::is_regular_file(l)) {
      try {
        e = json::parse(read_text(l));
      } catch (const json::exception& ex) {
        fail("{}: malformed JSON ({})", l.string(), ex.what());
      }
      if (!e.is_object()) fail("{}: not a JSON object", l.string());
    }
    latest.push_back(std::move(e));
  }
  const ConfigDiff diff = diff_run_configs(std::move(configs), run_dirs);
  write_atomic(out, render_compare_page(runs, latest, run_names(run_dirs), diff, fs::absolute(out).parent_path()));
}

fs::path write_report(const std::vector<fs::path>& dirs, const fs::path& out) {
  if (dirs.size() == 1) return write_report(dirs[0], out);
  if (dirs.empty()) fail("name a run directory, a sweep directory, or several run directories");
  if (out.empty())
    fail("comparing {} runs needs --out FILE.html (no one run directory is the place for it)", dirs.size());
  write_compare_report(dirs, out);
  return out;
}

fs::path write_report(const fs::path& dir, const fs::path& out) {
  const fs::path target = out.empty() ? dir / "report.html" : out;
  if (is_sweep_dir(dir))
    write_sweep_report(dir, target);
  else
    write_run_report(dir, target);
  return target;
}

}  // namespace covar
