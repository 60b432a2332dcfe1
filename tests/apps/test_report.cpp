// covar report through the binary on real tiny runs: the page loads in headless Chromium with no
// outside resources and shows the run's numbers; a stopped-and-resumed run has one point per
// step on every curve and a resume marker; bad input fails with one line naming file and line
// and leaves the old page; the sweep page ranks a fixture trials.jsonl and links trial pages.
// Every child is reaped by its PID (Chromium's helpers too: this process is their subreaper).
#include <fmt/format.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <unistd.h>
#include <nlohmann/json.hpp>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <set>
#include <sstream>
#include <thread>

#include "report/compare.h"
#include "report/report.h"
#include "report/run_data.h"
#include "report/svg.h"
#include "report/variants.h"
#include "testing/process.h"

namespace {
namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;
using nlohmann::json;

const std::string kCovar = COVAR_BINARY;
const std::string kChromium = COVAR_CHROMIUM;
const std::string kTiny = std::string(COVAR_SOURCE_DIR) + "/configs/tiny.toml";

fs::path temp_dir(const std::string& name) {
  return covar::testing::temp_dir("report-" + name);
}

std::string read(const fs::path& p) {
  return covar::testing::read_file(p);
}

// Runs exe with args, stdout and stderr to out; waits by PID (kill after the timeout).
int run_exe(const std::string& exe, const std::vector<std::string>& args, const fs::path& out, double timeout_s = 120) {
  const pid_t pid = covar::testing::spawn_process(exe, args, out);
  return pid < 0 ? -1 : covar::testing::wait_process(pid, timeout_s, exe);
}

int covar(const std::vector<std::string>& args, const fs::path& out) {
  return run_exe(kCovar, args, out);
}

// The training-step lines of metrics.jsonl, or (evals) its evaluation lines ("eval": true).
std::vector<json> metrics_lines(const fs::path& run, bool evals = false) {
  std::vector<json> out;
  std::ifstream f(run / "metrics.jsonl");
  for (std::string line; std::getline(f, line);)
    if (!line.empty()) {
      json j = json::parse(line);
      if (j.value("eval", false) == evals) out.push_back(std::move(j));
    }
  return out;
}

struct Curve {
  std::string cls, series;
  int points = 0;
  std::vector<double> xs;  // from the path
};

// The value of attribute name in the tag text (empty if absent). No std::regex: it recurses per
// character and overflows the stack on a base64 image.
std::string attr(const std::string& tag, const std::string& name) {
  const size_t a = tag.find(" " + name + "=\"");
  if (a == std::string::npos) return "";
  const size_t b = a + name.size() + 3;
  return tag.substr(b, tag.find('"', b) - b);
}

// Every <path class="curve ..."> of one chart (id) or of the page (id empty).
std::vector<Curve> curves(const std::string& html, const std::string& chart_id = "") {
  std::string scope = html;
  if (!chart_id.empty()) {
    const size_t a = html.find("id=\"" + chart_id + "\"");
    if (a == std::string::npos) return {};
    scope = html.substr(a, html.find("</figure>", a) - a);
  }
  std::vector<Curve> out;
  for (size_t p = scope.find("<path class=\"curve "); p != std::string::npos;
       p = scope.find("<path class=\"curve ", p + 1)) {
    const std::string tag = scope.substr(p, scope.find('>', p) - p);
    Curve c{attr(tag, "class"), attr(tag, "data-series"), std::stoi(attr(tag, "data-points")), {}};
    std::istringstream d(attr(tag, "d"));
    std::string cmd;
    double y;
    while (d >> cmd) {
      c.xs.push_back(std::stod(cmd.substr(1)));
      d >> y;
    }
    out.push_back(c);
  }
  return out;
}

void expect_self_contained(const std::string& html) {
  EXPECT_EQ(html.find("src=\"http"), std::string::npos);
  EXPECT_EQ(html.find("href=\"http"), std::string::npos);
  EXPECT_EQ(html.find("url("), std::string::npos);
  EXPECT_EQ(html.find("<link"), std::string::npos);
  EXPECT_EQ(html.find("<script"), std::string::npos);
  EXPECT_EQ(html.find("@import"), std::string::npos);
  for (size_t p = html.find(" src=\""); p != std::string::npos; p = html.find(" src=\"", p + 1))
    EXPECT_TRUE(html.compare(p + 6, 22, "data:image/png;base64,") == 0 ||
                html.compare(p + 6, 22, "data:video/mp4;base64,") == 0)
        << html.substr(p, 60);
}

// Every start tag `<tag ...>` in html whose text contains `with`.
std::vector<std::string> tags(const std::string& html, const std::string& tag, const std::string& with = "") {
  std::vector<std::string> out;
  for (size_t p = html.find("<" + tag + " "); p != std::string::npos; p = html.find("<" + tag + " ", p + 1)) {
    const std::string t = html.substr(p, html.find('>', p) - p);
    if (t.find(with) != std::string::npos) out.push_back(t);
  }
  return out;
}

// The text of the element with id, up to the next '<' (empty if absent).
std::string element_text(const std::string& html, const std::string& id) {
  const size_t a = html.find("id=\"" + id + "\"");
  if (a == std::string::npos) return "";
  const size_t b = html.find('>', a) + 1;
  return html.substr(b, html.find('<', b) - b);
}

class Report : public ::testing::Test {
 protected:
  static void SetUpTestSuite() { covar::testing::become_subreaper(); }
  void TearDown() override {
    covar::testing::reap_children();
    if (!dir_.empty()) fs::remove_all(dir_);
  }
  fs::path dir_;
};

std::vector<std::string> chromium_args(const fs::path& profile) {
  return {"--headless",
          "--no-sandbox",
          "--disable-gpu",
          "--disable-quic",
          "--no-first-run",
          "--disable-background-networking",
          "--disable-component-update",
          "--disable-sync",
          "--user-data-dir=" + profile.string()};
}

TEST_F(Report, TinyRunPageLoadsInChromiumWithTheRunsNumbers) {
  dir_ = temp_dir("chromium");
  const fs::path run = dir_ / "run";
  ASSERT_EQ(covar({"train", kTiny, "--workers", "0", "--run-dir", run.string()}, dir_ / "train.txt"), 0)
      << read(dir_ / "train.txt");
  ASSERT_EQ(covar({"report", run.string()}, dir_ / "report.txt"), 0) << read(dir_ / "report.txt");
  const fs::path page = run / "report.html";
  ASSERT_TRUE(fs::is_regular_file(page));
  const std::string html = read(page);
  expect_self_contained(html);

  // The run's numbers: the last metrics line exactly as written, every eval step, the config.
  const auto lines = metrics_lines(run);
  ASSERT_EQ(lines.size(), 10u);
  const std::string last_loss = lines.back()["loss"].dump();
  EXPECT_NE(html.find("data-series=\"loss\" data-points=\"10\""), std::string::npos);
  EXPECT_NE(html.find("data-last=\"" + last_loss + "\""), std::string::npos) << last_loss;
  // The latest-metrics table is for people: 4 significant digits shown, the exact value its title;
  // a boolean as yes / no; and the skipped-steps chart draws the count, not the per-step boolean.
  EXPECT_NE(html.find("<td data-key=\"loss\" title=\"" + last_loss + "\">" +
                      fmt::format("{:.4g}", lines.back()["loss"].get<double>()) + "</td>"),
            std::string::npos)
      << last_loss;
  EXPECT_GT(last_loss.size(), 6u);  // so the rounding above shows fewer digits than the file has
  if (lines.back().contains("skipped")) {
    EXPECT_NE(html.find(std::string("<td data-key=\"skipped\" title=\"") + lines.back()["skipped"].dump() + "\">" +
                        (lines.back()["skipped"].get<bool>() ? "yes" : "no") + "</td>"),
              std::string::npos);
  }
  for (const auto& c : curves(html, "chart-skipped")) EXPECT_EQ(c.series, "skipped_steps");
  for (const char* id : {"chart-loss", "chart-success", "chart-success-groups", "chart-loss-video", "chart-loss-action",
                         "chart-loss-refine", "chart-lr", "chart-grad-norm", "chart-skipped", "chart-throughput",
                         "eval-table", "success-table", "samples-latest", "config"})
    EXPECT_NE(html.find(std::string("id=\"") + id + "\""), std::string::npos) << id;
  for (const auto& e : fs::directory_iterator(run / "eval")) {
    if (e.path().extension() != ".json" || e.path().filename() == "latest.json") continue;
    const json j = json::parse(read(e.path()));
    EXPECT_NE(html.find(fmt::format("class=\"eval-row\" data-step=\"{}\"", j["step"].get<int>())), std::string::npos);
    EXPECT_NE(html.find(fmt::format("title=\"{}\"", covar::report::num(j["psnr"].get<double>()))), std::string::npos);
  }
  // Success curves next to the losses, from the evaluation lines of metrics.jsonl (the stage
  // ends: step 7, cotrain; step 10, refine, which also has the refined rates).
  const auto evals = metrics_lines(run, true);
  ASSERT_EQ(evals.size(), 2u);
  const auto success = curves(html, "chart-success");
  std::map<std::string, Curve> by_series;
  for (const auto& c : success) by_series[c.series] = c;
  EXPECT_EQ(success.size(), 4u);  // raw curves only: a handful of points is not smoothed
  for (const auto& [key, points] : std::vector<std::pair<std::string, int>>{{"success_train", 2},
                                                                            {"success_held_out", 2},
                                                                            {"success_refined_train", 1},
                                                                            {"success_refined_held_out", 1}}) {
    ASSERT_TRUE(by_series.count(key)) << key;
    EXPECT_EQ(by_series[key].points, points) << key;
    EXPECT_EQ(by_series[key].cls, "curve raw") << key;
    const double last = evals.back()[key].get<double>();
    EXPECT_GE(last, 0.0);
    EXPECT_LE(last, 1.0);
    EXPECT_NE(html.find(fmt::format("data-series=\"{}\" data-points=\"{}\" data-drawn=\"{}\" data-last=\"{}\"", key,
                                    points, points, evals.back()[key].dump())),
              std::string::npos)
        << key;
  }
  {  // one dot per evaluation, on the chart's [0, 1] axis
    const size_t a = html.find("id=\"chart-success\"");
    const std::string chart = html.substr(a, html.find("</figure>", a) - a);
    size_t dots = 0;
    for (size_t p = chart.find("<circle class=\"dot\""); p != std::string::npos;
         p = chart.find("<circle class=\"dot\"", p + 1))
      ++dots;
    EXPECT_EQ(dots, 6u);
  }
  std::set<std::string> group_series;
  for (const auto& c : curves(html, "chart-success-groups")) group_series.insert(c.series);
  EXPECT_EQ(group_series, (std::set<std::string>{"success_train/cabinet", "success_train/drawer", "success_train/light",
                                                 "success_train/pick", "success_train/push"}));
  // The eval tables: both phrasing sets, coarse and refined.
  for (const char* set : {"train", "held_out"}) {
    EXPECT_NE(
        html.find(fmt::format("class=\"success-row\" data-kind=\"success\" data-set=\"{}\" data-step=\"7\"", set)),
        std::string::npos)
        << set;
    EXPECT_NE(html.find(fmt::format(
                  "class=\"success-row\" data-kind=\"success_refined\" data-set=\"{}\" data-step=\"10\"", set)),
              std::string::npos)
        << set;
    EXPECT_NE(html.find(fmt::format("<th data-kind=\"success\" data-set=\"{}\">", set)), std::string::npos) << set;
  }
  const json ev10 = json::parse(read(run / "eval" / "step-00000010.json"));
  EXPECT_NE(html.find(fmt::format("<td data-rate=\"{}\">",
                                  covar::report::num(ev10["success"]["held_out"]["all"]["rate"].get<double>()))),
            std::string::npos);
  EXPECT_NE(html.find("class=\"stage-boundary\" data-step=\"4\""), std::string::npos);  // cotrain starts
  EXPECT_NE(html.find("class=\"stage-boundary\" data-step=\"8\""), std::string::npos);  // refine starts
  EXPECT_EQ(html.find("class=\"resume-marker\""), std::string::npos);

  // Headless Chromium: the screenshot and the DOM after loading.
  const fs::path profile = dir_ / "profile", shot = dir_ / "shot.png";
  auto args = chromium_args(profile);
  args.push_back("--screenshot=" + shot.string());
  args.push_back("--window-size=1280,2400");
  args.push_back("file://" + page.string());
  ASSERT_EQ(run_exe(kChromium, args, dir_ / "chromium.txt", 60), 0) << read(dir_ / "chromium.txt");
  ASSERT_TRUE(fs::is_regular_file(shot)) << read(dir_ / "chromium.txt");
  EXPECT_GT(fs::file_size(shot), 20000u);
  EXPECT_EQ(read(shot).substr(1, 3), "PNG");

  fs::remove_all(profile);
  args = chromium_args(profile);
  args.push_back("--dump-dom");
  args.push_back("file://" + page.string());
  ASSERT_EQ(run_exe(kChromium, args, dir_ / "dom.html", 60), 0);
  const std::string dom = read(dir_ / "dom.html");
  for (const char* id : {"chart-loss", "chart-success", "chart-success-groups", "chart-lr", "chart-grad-norm",
                         "chart-throughput", "eval-table"})
    EXPECT_NE(dom.find(std::string("id=\"") + id + "\""), std::string::npos) << id;
  EXPECT_NE(dom.find("data-series=\"success_held_out\""), std::string::npos);
  EXPECT_NE(dom.find("class=\"curve raw\""), std::string::npos);
  EXPECT_NE(dom.find(last_loss), std::string::npos);

  // The sample clips are H.264 and play in the browser: a test-only copy of the page with a
  // script that writes each video's state into the DOM once its metadata has loaded (the page
  // itself has no scripts); virtual time lets Chromium finish loading before it dumps the DOM.
  const auto latest = tags(html, "div", "id=\"samples-latest\"");
  ASSERT_EQ(latest.size(), 1u);
  const std::string latest_prefix = fmt::format("step-{:08d}-", std::stoi(attr(latest[0], "data-step")));
  int clips = 0;
  for (const auto& e : fs::directory_iterator(run / "samples"))
    if (e.path().extension() == ".mp4") {
      EXPECT_EQ(covar::report::mp4_codec(read(e.path())), "avc1") << e.path();
      clips += e.path().filename().string().rfind(latest_prefix, 0) == 0;
    }
  const auto videos = tags(html, "video", "class=\"clip\"");
  ASSERT_GE(clips, 1);
  EXPECT_EQ(int(videos.size()), clips);
  for (const auto& v : videos) EXPECT_NE(v.find("data-codec=\"avc1\" controls"), std::string::npos) << v.substr(0, 200);
  std::string harness = html;
  harness.insert(harness.rfind("</body>"), R"(<pre id="video-probe">none</pre><script>
const vs = Array.from(document.querySelectorAll('video.clip'));
const show = () => { document.getElementById('video-probe').textContent =
  vs.map(v => [v.readyState, v.duration, v.error ? v.error.code : 0, v.videoWidth].join(' ')).join(';'); };
vs.forEach(v => ['loadedmetadata', 'loadeddata', 'error'].forEach(e => v.addEventListener(e, show)));
show();
</script>)");
  std::ofstream(dir_ / "harness.html") << harness;
  fs::remove_all(profile);
  args = chromium_args(profile);
  for (const char* a : {"--autoplay-policy=no-user-gesture-required", "--virtual-time-budget=10000", "--dump-dom"})
    args.push_back(a);
  args.push_back("file://" + (dir_ / "harness.html").string());
  ASSERT_EQ(run_exe(kChromium, args, dir_ / "harness-dom.html", 60), 0) << read(dir_ / "harness-dom.html");
  const std::string probe = element_text(read(dir_ / "harness-dom.html"), "video-probe");
  std::istringstream in(probe);
  int n = 0;
  for (std::string one; std::getline(in, one, ';'); ++n) {
    int ready = 0, error = -1, width = 0;
    double duration = 0;
    std::istringstream f(one);
    f >> ready >> duration >> error >> width;
    EXPECT_GE(ready, 1) << probe;  // HAVE_METADATA or better
    EXPECT_EQ(error, 0) << probe;
    EXPECT_GT(duration, 0) << probe;
    EXPECT_NEAR(duration, 4 / 4.0, 0.3) << probe;  // 4 frames at 4 frames per second
    EXPECT_EQ(width, 96) << probe;
  }
  EXPECT_EQ(n, clips) << probe;
}

TEST_F(Report, ResumedRunHasOnePointPerStepAndAResumeMarker) {
  dir_ = temp_dir("resume");
  const fs::path run = dir_ / "run";
  ASSERT_EQ(covar({"train", kTiny, "--workers", "0", "--run-dir", run.string(), "--stop-at-step", "5"}, dir_ / "a.txt"),
            0)
      << read(dir_ / "a.txt");
  ASSERT_EQ(covar({"report", run.string(), "--out", (dir_ / "partial.html").string()}, dir_ / "r1.txt"), 0)
      << read(dir_ / "r1.txt");
  EXPECT_NE(read(dir_ / "partial.html").find("data-series=\"loss\" data-points=\"5\""), std::string::npos);
  ASSERT_EQ(covar({"train", kTiny, "--workers", "0", "--run-dir", run.string(), "--resume"}, dir_ / "b.txt"), 0)
      << read(dir_ / "b.txt");
  const fs::path page = dir_ / "resumed.html";
  ASSERT_EQ(covar({"report", run.string(), "--out", page.string()}, dir_ / "r2.txt"), 0) << read(dir_ / "r2.txt");
  const std::string html = read(page);

  std::map<std::string, int> with_key;  // metric -> lines that have it (step lines and evaluation lines)
  for (bool evals : {false, true})
    for (const auto& l : metrics_lines(run, evals))
      for (const auto& [k, v] : l.items()) ++with_key[k];
  EXPECT_EQ(with_key["success_train"], 2);  // the stage ends, 7 and 10, each once
  const auto cs = curves(html);
  ASSERT_GE(cs.size(), 8u);
  for (const auto& c : cs) {
    // One point per step: as many points as lines with the key, all drawn, x strictly rising.
    EXPECT_EQ(c.points, with_key[c.series]) << c.series;
    EXPECT_EQ(int(c.xs.size()), c.points) << c.series;
    for (size_t i = 1; i < c.xs.size(); ++i) EXPECT_LT(c.xs[i - 1], c.xs[i]) << c.series << " point " << i;
  }
  for (const char* chart : {"chart-loss", "chart-lr", "chart-grad-norm", "chart-throughput", "chart-skipped"})
    for (const auto& c : curves(html, chart)) {
      if (c.series == "loss" || c.series == "lr" || c.series == "grad_norm" || c.series == "samples_per_s" ||
          c.series == "skipped_steps") {
        EXPECT_EQ(c.points, 10) << chart << " " << c.series;
      }
    }
  EXPECT_NE(html.find("class=\"resume-marker\" data-step=\"5\""), std::string::npos);
  EXPECT_NE(html.find("<li class=\"resume\" data-step=\"5\">"), std::string::npos);
  expect_self_contained(html);
}

TEST_F(Report, BadInputFailsWithOneLineAndLeavesTheOldPage) {
  dir_ = temp_dir("bad");
  const fs::path out = dir_ / "out.txt";
  EXPECT_EQ(covar({"report", (dir_ / "missing").string()}, out), 1);
  EXPECT_NE(read(out).find((dir_ / "missing").string() + ": no such run directory"), std::string::npos) << read(out);

  const fs::path run = dir_ / "run";
  fs::create_directories(run);
  EXPECT_EQ(covar({"report", run.string()}, out), 1);
  EXPECT_NE(read(out).find((run / "metrics.jsonl").string()), std::string::npos) << read(out);
  EXPECT_FALSE(fs::exists(run / "report.html"));

  const json ok = {{"step", 1}, {"stage", "video_pretrain"}, {"loss", 1.5}, {"loss_video", 1.5}, {"lr", 1e-3}};
  std::ofstream(run / "metrics.jsonl") << ok.dump() << "\n{\"step\": 2, \"loss\": \n";
  std::ofstream(run / "report.html") << "old page";
  EXPECT_EQ(covar({"report", run.string()}, out), 1);
  const std::string msg = read(out);
  EXPECT_NE(msg.find((run / "metrics.jsonl").string() + ":2: malformed JSON line"), std::string::npos) << msg;
  EXPECT_EQ(std::count(msg.begin(), msg.end(), '\n'), 1) << msg;
  EXPECT_EQ(read(run / "report.html"), "old page");
  for (const auto& e : fs::directory_iterator(run))
    EXPECT_EQ(e.path().filename().string().find(".tmp"), std::string::npos);

  std::ofstream(run / "metrics.jsonl") << ok.dump() << "\n" << json{{"loss", 2}}.dump() << "\n";
  EXPECT_EQ(covar({"report", run.string()}, out), 1);
  EXPECT_NE(read(out).find("metrics.jsonl:2: a metrics line needs an integer \"step\""), std::string::npos)
      << read(out);

  // A run in progress: a last line still being written (no newline) is left for the next refresh.
  std::ofstream(run / "metrics.jsonl") << ok.dump() << "\n{\"step\": 2, \"lo";
  EXPECT_EQ(covar({"report", run.string()}, out), 0) << read(out);
  const std::string html = read(run / "report.html");
  EXPECT_NE(html.find("data-series=\"loss\" data-points=\"1\""), std::string::npos);
  EXPECT_NE(html.find("id=\"eval-none\""), std::string::npos);
  EXPECT_NE(html.find("id=\"samples-none\""), std::string::npos);
}

TEST_F(Report, SweepPageRanksTrialsAndLinksTheirPages) {
  dir_ = temp_dir("sweep");
  const fs::path sweep = dir_ / "sweep";
  fs::create_directories(sweep);
  ASSERT_EQ(
      covar({"train", kTiny, "--workers", "0", "--run-dir", (sweep / "trial-000-aaaaaaaa").string()}, dir_ / "t.txt"),
      0)
      << read(dir_ / "t.txt");
  fs::copy(sweep / "trial-000-aaaaaaaa", sweep / "trial-002-cccccccc", fs::copy_options::recursive);
  std::ofstream(sweep / "sweep.toml")
      << "base_config = \"../tiny.toml\"\nobjective = \"eval:action_mse\"\nmode = \"minimize\"\n";
  const std::string k = "stages.cotrain.optim.lr";
  std::ofstream f(sweep / "trials.jsonl");
  f << json{{"trial", 0},        {"params", {{k, 3e-4}, {"train.optim", "adamw"}}},
            {"objective", 1.75}, {"status", "done"},
            {"error", ""},       {"run_dir", "trial-000-aaaaaaaa"},
            {"seconds", 2.1}}
           .dump()
    << "\n"
    << json{{"trial", 1},           {"params", {{k, 1e-3}, {"train.optim", "sgd"}}},
            {"objective", nullptr}, {"status", "failed"},
            {"error", "diverged"},  {"run_dir", "trial-001-bbbbbbbb"}}
           .dump()
    << "\n"
    << json{{"trial", 2},        {"params", {{k, 3e-3}, {"train.optim", "adamw"}}},
            {"objective", 1.25}, {"status", "done"},
            {"error", ""},       {"run_dir", (sweep / "trial-002-cccccccc").string()},
            {"seconds", 2.0}}
           .dump()
    << "\n"
    << json{{"trial", 3},           {"params", {{k, 2e-3}, {"train.optim", "sgd"}}},
            {"objective", nullptr}, {"status", "pruned"},
            {"error", ""},          {"run_dir", "trial-003-dddddddd"}}
           .dump()
    << "\n";
  f.close();
  std::ofstream(sweep / "summary.csv") << "rank,trial,status,objective\n";

  ASSERT_EQ(covar({"report", sweep.string()}, dir_ / "r.txt"), 0) << read(dir_ / "r.txt");
  const std::string html = read(sweep / "report.html");
  expect_self_contained(html);
  // Best first (minimize): 2, 0, then pruned 3, then failed 1.
  std::vector<int> order;
  const std::string row = "<tr class=\"trial\" data-trial=\"";
  for (size_t p = html.find(row); p != std::string::npos; p = html.find(row, p + 1))
    order.push_back(std::stoi(html.substr(p + row.size(), 8)));
  EXPECT_EQ(order, (std::vector<int>{2, 0, 3, 1}));
  EXPECT_NE(html.find("id=\"trials-table\""), std::string::npos);
  EXPECT_NE(html.find("diverged"), std::string::npos);
  EXPECT_NE(html.find("id=\"chart-param-0\" data-param=\"" + k + "\""), std::string::npos);
  EXPECT_NE(html.find("id=\"chart-param-1\" data-param=\"train.optim\""), std::string::npos);
  EXPECT_NE(html.find("data-points=\"2\""), std::string::npos);
  // Success by variant: no replicate key (seed) is swept here, so each done trial is its own
  // variant; failed and pruned trials are left out.
  const size_t vt = html.find("id=\"variants-table\"");
  ASSERT_NE(vt, std::string::npos);
  const std::string vtable = html.substr(vt, html.find("</table>", vt) - vt);
  size_t rows = 0;
  for (size_t p = vtable.find("<tr class=\"variant\""); p != std::string::npos;
       p = vtable.find("<tr class=\"variant\"", p + 1))
    ++rows;
  EXPECT_EQ(rows, 2u) << vtable;
  const json ev = json::parse(read(sweep / "trial-000-aaaaaaaa" / "eval" / "latest.json"));
  EXPECT_NE(vtable.find(fmt::format(
                "data-column=\"success.held_out\" data-group=\"all\" data-n=\"1\" data-mean=\"{}\" data-sd=\"\"",
                covar::report::num(ev["success"]["held_out"]["all"]["rate"].get<double>()))),
            std::string::npos)
      << vtable;
  EXPECT_NE(html.find("class=\"variant-groups\" data-column=\"success_refined.train\""), std::string::npos);
  for (const char* t : {"trial-000-aaaaaaaa", "trial-002-cccccccc"}) {
    EXPECT_NE(html.find(std::string("class=\"trial-report\" href=\"") + t + "/report.html\""), std::string::npos) << t;
    ASSERT_TRUE(fs::is_regular_file(sweep / t / "report.html")) << t;
    EXPECT_NE(read(sweep / t / "report.html").find("id=\"chart-loss\""), std::string::npos);
  }
}

// Every start tag of class cls (e.g. `tr class="final-eval"`) with data-run="run".
size_t count_run(const std::string& html, const std::string& start, const std::string& run) {
  size_t n = 0;
  const std::string needle = start + " data-run=\"" + run + "\"";
  for (size_t p = html.find(needle); p != std::string::npos; p = html.find(needle, p + 1)) ++n;
  return n;
}

// Two tiny runs that differ in the seed and the co-training learning rate, side by side: the
// curves of both overlaid with a legend naming each run and its values of the keys that differ
// (and no others: each run's own data directory does not count), their final evaluations in one
// table, and the page loading in headless Chromium with both runs' legend entries and rows.
TEST_F(Report, TwoRunsSideBySideLoadInChromium) {
  dir_ = temp_dir("compare");
  const fs::path a = dir_ / "a", b = dir_ / "b", page = dir_ / "cmp.html";
  ASSERT_EQ(covar({"train", kTiny, "--workers", "0", "--run-dir", a.string()}, dir_ / "a.txt"), 0)
      << read(dir_ / "a.txt");
  ASSERT_EQ(
      covar({"train", kTiny, "--workers", "0", "--run-dir", b.string(), "seed=2", "stages.cotrain.optim.lr=0.0005"},
            dir_ / "b.txt"),
      0)
      << read(dir_ / "b.txt");
  ASSERT_EQ(covar({"report", a.string(), b.string(), "--out", page.string()}, dir_ / "r.txt"), 0)
      << read(dir_ / "r.txt");
  EXPECT_EQ(read(dir_ / "r.txt"), page.string() + "\n");
  const std::string html = read(page);
  expect_self_contained(html);

  // The legend: the run's name and its values of exactly the keys that differ.
  std::vector<std::string> keys;
  for (const auto& t : tags(html, "th", "class=\"config-key\"")) keys.push_back(attr(t, "data-key"));
  EXPECT_EQ(keys, (std::vector<std::string>{"seed", "stages[1].optim.lr"}));
  const std::string label_a = "a: seed=1, stages[1].optim.lr=0.001";
  EXPECT_NE(html.find("<span class=\"key\" data-run=\"a\"><i style=\"background:#1f77b4\"></i>" + label_a + " <b"),
            std::string::npos);
  EXPECT_NE(html.find("b: seed=2, stages[1].optim.lr=0.0005"), std::string::npos);

  for (const auto& [run, dir] : std::vector<std::pair<std::string, fs::path>>{{"a", a}, {"b", b}}) {
    const auto lines = metrics_lines(dir);
    const auto evals = metrics_lines(dir, true);
    for (const char* chart :
         {"chart-loss", "chart-lr", "chart-success_train", "chart-success_held_out", "chart-success_refined_train",
          "chart-success_refined_held_out", "chart-loss-video", "chart-loss-action"}) {
      const size_t at = html.find(std::string("id=\"") + chart + "\"");
      ASSERT_NE(at, std::string::npos) << chart;
      const std::string fig = html.substr(at, html.find("</figure>", at) - at);
      EXPECT_EQ(count_run(fig, "<span class=\"key\"", run), 1u) << chart << " " << run;  // one legend entry
      EXPECT_NE(fig.find("data-run=\"" + run + "\" data-points="), std::string::npos) << chart << " " << run;
    }
    EXPECT_NE(html.find(fmt::format(
                  "data-series=\"loss\" data-run=\"{}\" data-points=\"{}\" data-drawn=\"{}\" data-last=\"{}\"", run,
                  lines.size(), lines.size(), lines.back()["loss"].dump())),
              std::string::npos)
        << run;
    EXPECT_NE(html.find(fmt::format("data-series=\"lr\" data-run=\"{}\" data-points=\"{}\"", run, lines.size())),
              std::string::npos)
        << run;
    EXPECT_NE(html.find(fmt::format(
                  "data-series=\"success_train\" data-run=\"{}\" data-points=\"{}\" data-drawn=\"{}\" data-last=\"{}\"",
                  run, evals.size(), evals.size(), evals.back()["success_train"].dump())),
              std::string::npos)
        << run;
    // Final evaluations: each policy and phrasing set of eval/latest.json, with its overall rate.
    const json ev = json::parse(read(dir / "eval" / "latest.json"));
    EXPECT_EQ(count_run(html, "<tr class=\"run\"", run), 1u);
    for (const char* kind : {"success", "success_refined"})
      for (const char* set : {"train", "held_out"}) {
        const std::string row =
            fmt::format("<tr class=\"final-eval\" data-run=\"{}\" data-kind=\"{}\" data-set=\"{}\">", run, kind, set);
        const size_t at = html.find(row);
        ASSERT_NE(at, std::string::npos) << row;
        const std::string tr = html.substr(at, html.find("</tr>", at) - at);
        EXPECT_NE(tr.find(fmt::format("<td data-rate=\"{}\">",
                                      covar::report::num(ev[kind][set]["all"]["rate"].get<double>()))),
                  std::string::npos)
            << tr;
        EXPECT_NE(tr.find(fmt::format("<td>{}</td>", ev["step"].get<int>())), std::string::npos) << tr;
      }
  }

  // Headless Chromium: the page loads, with both runs' legend entries and table rows.
  const fs::path profile = dir_ / "profile";
  auto args = chromium_args(profile);
  args.push_back("--dump-dom");
  args.push_back("file://" + page.string());
  ASSERT_EQ(run_exe(kChromium, args, dir_ / "dom.html", 60), 0) << read(dir_ / "dom.html");
  const std::string dom = read(dir_ / "dom.html");
  EXPECT_NE(dom.find("id=\"chart-loss\""), std::string::npos);
  for (const char* run : {"a", "b"}) {
    EXPECT_EQ(count_run(dom, "<span class=\"key\"", run), 8u) << run;  // one per chart
    EXPECT_EQ(count_run(dom, "<tr class=\"run\"", run), 1u) << run;
    EXPECT_EQ(count_run(dom, "<tr class=\"final-eval\"", run), 4u) << run;
  }
  EXPECT_NE(dom.find(label_a), std::string::npos);
}

// Comparing runs reads every run before writing: a missing directory, a malformed metrics line
// or eval/latest.json is one line naming the file (and line), exit 1, and no page (an old one
// stays). Several runs need --out; a sweep directory is not a run.
TEST_F(Report, ComparingBadRunsWritesNothing) {
  dir_ = temp_dir("compare-bad");
  const json line = {{"step", 1}, {"stage", "video_pretrain"}, {"loss", 1.5}, {"lr", 1e-3}};
  auto make_run = [&](const std::string& name, const std::string& metrics, const std::string& config) {
    fs::create_directories(dir_ / name);
    std::ofstream(dir_ / name / "metrics.jsonl") << metrics;
    std::ofstream(dir_ / name / "config.toml") << config;
    return (dir_ / name).string();
  };
  const std::string good = make_run("good", line.dump() + "\n", "name = 'g'\nseed = 1\n");
  const std::string other = make_run("other", line.dump() + "\n", "name = 'g'\nseed = 3\n");
  const std::string bad = make_run("bad", line.dump() + "\n{\"step\": 2,\n", "seed = 1\n");
  const fs::path out = dir_ / "out.txt", page = dir_ / "cmp.html";
  auto one_line = [&](const std::string& what) {
    const std::string msg = read(out);
    EXPECT_NE(msg.find(what), std::string::npos) << msg;
    EXPECT_EQ(std::count(msg.begin(), msg.end(), '\n'), 1) << msg;
  };
  EXPECT_EQ(covar({"report", good, (dir_ / "missing").string(), "--out", page.string()}, out), 1);
  one_line((dir_ / "missing").string() + ": no such run directory");
  EXPECT_FALSE(fs::exists(page));
  std::ofstream(page) << "old page";
  EXPECT_EQ(covar({"report", good, bad, "--out", page.string()}, out), 1);
  one_line(bad + "/metrics.jsonl:2: malformed JSON line");
  fs::create_directories(dir_ / "other" / "eval");
  std::ofstream(dir_ / "other" / "eval" / "latest.json") << "{\"step\": 1, ";
  EXPECT_EQ(covar({"report", good, other, "--out", page.string()}, out), 1);
  one_line(other + "/eval/latest.json: malformed JSON");
  EXPECT_EQ(covar({"report", good, other}, out), 1);
  one_line("needs --out FILE.html");
  fs::create_directories(dir_ / "sweep");
  std::ofstream(dir_ / "sweep" / "trials.jsonl") << "";
  EXPECT_EQ(covar({"report", good, (dir_ / "sweep").string(), "--out", page.string()}, out), 1);
  one_line((dir_ / "sweep").string() + ": a sweep directory");
  EXPECT_EQ(read(page), "old page");
  for (const auto& e : fs::directory_iterator(dir_))
    EXPECT_EQ(e.path().filename().string().find(".tmp"), std::string::npos);

  // Runs without evaluations compare too; the legend is each name and its seed.
  fs::remove(dir_ / "other" / "eval" / "latest.json");
  EXPECT_EQ(covar({"report", good, other, "--out", page.string()}, out), 0) << read(out);
  const std::string html = read(page);
  EXPECT_NE(html.find("good: seed=1"), std::string::npos);
  EXPECT_NE(html.find("other: seed=3"), std::string::npos);
  EXPECT_EQ(count_run(html, "<tr class=\"final-eval-none\"", "good"), 1u);
  EXPECT_NE(html.find("data-series=\"loss\" data-run=\"other\" data-points=\"1\""), std::string::npos);
}

// The legend's keys: those whose values differ (or that some run lacks), not `name`, and not a
// path inside each run's own directory; names from the directories, the path where two clash.
TEST(ReportUnits, RunConfigDiffAndLabels) {
  using covar::report::diff_run_configs;
  using M = std::map<std::string, std::string>;
  const M a = {
      {"name", "'x'"}, {"seed", "1"}, {"model.patch", "8"}, {"data.path", "'/r/a/data'"}, {"data.cache", "'/shared'"}};
  M b = a;
  b["name"] = "'y'", b["seed"] = "2", b["data.path"] = "'/r/b/data'", b["train.extra"] = "true";
  b["lr"] = "0.00050000000000000001";  // as config.toml spells 5e-4
  auto d = diff_run_configs({a, b}, {"/r/a", "/r/b"});
  EXPECT_EQ(d.keys, (std::vector<std::string>{"lr", "seed", "train.extra"}));
  EXPECT_EQ(d.values, (std::vector<std::vector<std::string>>{{"unset", "1", "unset"}, {"0.0005", "2", "true"}}));
  EXPECT_EQ(covar::report::run_label("a", d, 0), "a: lr=unset, seed=1, train.extra=unset");
  EXPECT_EQ(covar::report::run_label("b", d, 1), "b: lr=0.0005, seed=2, train.extra=true");
  // A path outside the run's directory tells runs apart; a path equal to another run's does not.
  b = a;
  b["data.path"] = "'/r/a/data'";
  d = diff_run_configs({a, b}, {"/r/a", "/r/b"});
  EXPECT_EQ(d.keys, (std::vector<std::string>{"data.path"}));
  EXPECT_EQ(d.values, (std::vector<std::vector<std::string>>{{"'RUN/data'"}, {"'/r/a/data'"}}));
  d = diff_run_configs({a, a}, {"/r/a", "/r/a"});
  EXPECT_TRUE(d.keys.empty());
  EXPECT_EQ(covar::report::run_label("a", d, 0), "a");
  EXPECT_EQ(covar::report::run_names({"x/a", "y/a", "z/b", "c/"}), (std::vector<std::string>{"x/a", "y/a", "b", "c"}));
}

// Fixture trials with known rates: the grouping (every swept key but the replicate key), which
// trials count (done ones; a done trial without eval/latest.json is counted apart), and the
// numbers (mean and sample standard deviation).
TEST(ReportUnits, VariantSummaryIsMeanAndSdOverReplicates) {
  const fs::path d = temp_dir("variants");
  auto run = [&](const std::string& name, double train, double held, double pick, double refined) {
    const fs::path r = d / name;
    fs::create_directories(r / "eval");
    json e = {{"step", 10},
              {"success",
               {{"train",
                 {{"pick", {{"successes", int(pick * 4)}, {"trials", 4}, {"rate", pick}}},
                  {"all", {{"successes", 0}, {"trials", 8}, {"rate", train}}}}},
                {"held_out", {{"all", {{"successes", 0}, {"trials", 8}, {"rate", held}}}}}}}};
    if (refined >= 0)
      e["success_refined"] = {{"train", {{"all", {{"successes", 0}, {"trials", 8}, {"rate", refined}}}}}};
    std::ofstream(r / "eval" / "latest.json") << e.dump(2);
    return r;
  };
  using covar::report::TrialRef;
  using oj = nlohmann::ordered_json;
  std::vector<TrialRef> trials = {
      {0, oj{{"variant", "a"}, {"seed", 1}}, "done", 0.5, run("t0", 0.5, 0.1, 1.0, 0.9)},
      {1, oj{{"variant", "a"}, {"seed", 2}}, "done", 0.25, run("t1", 0.25, 0.3, 0.0, -1)},
      {2, oj{{"variant", "b"}, {"seed", 1}}, "done", 0.75, run("t2", 0.75, 0.5, 0.5, -1)},
      {3, oj{{"variant", "b"}, {"seed", 2}}, "done", std::nullopt, d / "t3-no-eval"},
      {4, oj{{"variant", "b"}, {"seed", 3}}, "failed", std::nullopt, run("t4", 1.0, 1.0, 1.0, 1.0)},
  };
  const auto vs = covar::report::summarize_variants(trials, "seed", "eval:success.train.all.rate");
  EXPECT_EQ(vs.columns, (std::vector<std::string>{"success.train", "success.held_out", "success_refined.train"}));
  EXPECT_EQ(vs.groups, (std::vector<std::string>{"pick", "all"}));
  ASSERT_EQ(vs.variants.size(), 2u);
  const auto& a = vs.variants[0];
  EXPECT_EQ(a.label, "a");
  EXPECT_EQ(a.trials, (std::vector<int64_t>{0, 1}));
  EXPECT_EQ(a.replicates, (std::vector<oj>{1, 2}));
  EXPECT_EQ(a.without_eval, 0);
  const auto& ta = a.success.at("success.train").at("all");
  EXPECT_EQ(ta.n, 2);
  EXPECT_DOUBLE_EQ(ta.mean, 0.375);
  EXPECT_DOUBLE_EQ(ta.sd, std::sqrt(2 * 0.125 * 0.125));  // sample sd, n - 1 = 1
  EXPECT_DOUBLE_EQ(a.success.at("success.held_out").at("all").mean, 0.2);
  EXPECT_DOUBLE_EQ(a.success.at("success.held_out").at("all").sd, std::sqrt(0.02));
  EXPECT_DOUBLE_EQ(a.success.at("success.train").at("pick").sd, std::sqrt(0.5));
  const auto& ra = a.success.at("success_refined.train").at("all");
  EXPECT_EQ(ra.n, 1);
  EXPECT_DOUBLE_EQ(ra.mean, 0.9);
  EXPECT_TRUE(std::isnan(ra.sd));
  EXPECT_DOUBLE_EQ(a.objective.mean, 0.375);
  const auto& b = vs.variants[1];
  EXPECT_EQ(b.label, "b");
  EXPECT_EQ(b.trials, (std::vector<int64_t>{2, 3}));  // the failed trial 4 is left out
  EXPECT_EQ(b.without_eval, 1);
  EXPECT_EQ(b.success.at("success.train").at("all").n, 1);
  EXPECT_DOUBLE_EQ(b.success.at("success.train").at("all").mean, 0.75);
  EXPECT_EQ(b.success.count("success_refined.train"), 0u);
  const std::string md = vs.markdown();
  EXPECT_NE(md.find("| a | 1, 2 | 2 | 0.375 ± 0.18 | 37.5 ± 17.7 | 20.0 ± 14.1 | 90.0 ± – |"), std::string::npos) << md;
  EXPECT_NE(md.find("| b | 1, 2 | 1 (+1 without eval) | 0.75 ± – | 75.0 ± – | 50.0 ± – | – |"), std::string::npos)
      << md;
  EXPECT_NE(md.find("| a | 2 | 50.0 ± 70.7 | 37.5 ± 17.7 |"), std::string::npos) << md;  // training, by group
  const auto j = vs.to_json();
  EXPECT_EQ(j["replicate_key"], "seed");
  EXPECT_TRUE(j["variants"][0]["success"]["success_refined.train"]["all"]["sd"].is_null());
  EXPECT_EQ(j["variants"][0]["success"]["success.train"]["all"]["values"], (oj{0.5, 0.25}));
  // Grouping by every other swept key: two keys give "k=v, k=v" labels.
  const auto two = covar::report::summarize_variants(
      {{0, oj{{"lr", 0.001}, {"seed", 1}, {"head", "unet"}}, "done", 1.0, d / "t0"}}, "seed");
  ASSERT_EQ(two.variants.size(), 1u);
  EXPECT_EQ(two.variants[0].label, "lr=0.001, head=unet");
  fs::remove_all(d);
}

TEST(ReportUnits, ResumeLinesBase64AndSmoothing) {
  const auto r = covar::report::parse_resumes(
      "x info: resumed from /r/checkpoints/step-00000005 (step 5)\nx info: checkpoint saved\n"
      "resumed /r/checkpoints/step-00000012 at step 12 (cotrain 5/9)\n");
  ASSERT_EQ(r.size(), 2u);
  EXPECT_EQ(r[0].step, 5);
  EXPECT_EQ(r[1].step, 12);
  EXPECT_EQ(covar::report::base64(""), "");
  EXPECT_EQ(covar::report::base64("f"), "Zg==");
  EXPECT_EQ(covar::report::base64("fo"), "Zm8=");
  EXPECT_EQ(covar::report::base64("foobar"), "Zm9vYmFy");
  const auto s = covar::report::ema({1, 1, std::nan(""), 3, 3}, 0.8);
  EXPECT_DOUBLE_EQ(s[0], 1);
  EXPECT_DOUBLE_EQ(s[1], 1);
  EXPECT_TRUE(std::isnan(s[2]));
  EXPECT_DOUBLE_EQ(s[3], 3);  // restarts after a gap, debiased
  EXPECT_EQ(covar::report::escape_html("<a href=\"x\">&'"), "&lt;a href=&quot;x&quot;&gt;&amp;&#39;");
  EXPECT_EQ(covar::report::num(0.001), "0.001");
}

}  // namespace
