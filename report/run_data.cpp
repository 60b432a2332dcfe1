#include "report/run_data.h"

#include <fmt/format.h>
#include <toml++/toml.h>

#include <algorithm>
#include <fstream>
#include <regex>
#include <sstream>
#include <tuple>

#include "core/error.h"

namespace covar::report {

namespace fs = std::filesystem;

std::string read_text(const fs::path& p) {
  std::ifstream f(p, std::ios::binary);
  if (!f) fail("{}: cannot read", p.string());
  std::stringstream s;
  s << f.rdbuf();
  return s.str();
}

namespace {

// Step-named files: "step-00000007.json" -> 7, "step-00000007-0.png" -> (7, 0).
bool step_of(const std::string& name, int64_t& step, int& episode, std::string& ext) {
  static const std::regex re(R"(step-(\d+)(?:-(\d+))?\.(\w+))");
  std::smatch m;
  if (!std::regex_match(name, m, re)) return false;
  step = std::stoll(m[1].str());
  episode = m[2].matched ? std::stoi(m[2].str()) : -1;
  ext = m[3].str();
  return true;
}

// Training-step lines and evaluation lines ("eval": true) of metrics.jsonl, each sorted by step.
std::pair<std::vector<MetricsRow>, std::vector<MetricsRow>> load_metrics(const fs::path& path) {
  const std::string text = read_text(path);
  std::map<int64_t, nlohmann::json> by_step, evals;  // a repeated step keeps its last line
  size_t pos = 0;
  int line_no = 0;
  while (pos < text.size()) {
    const size_t nl = text.find('\n', pos);
    ++line_no;
    if (nl == std::string::npos) break;  // being written: the next refresh will have it
    const std::string line = text.substr(pos, nl - pos);
    pos = nl + 1;
    if (line.find_first_not_of(" \t\r") == std::string::npos) continue;
    nlohmann::json j;
    try {
      j = nlohmann::json::parse(line);
    } catch (const nlohmann::json::exception& e) {
      fail("{}:{}: malformed JSON line ({})", path.string(), line_no, e.what());
    }
    if (!j.is_object() || !j.contains("step") || !j["step"].is_number_integer())
      fail("{}:{}: a metrics line needs an integer \"step\"", path.string(), line_no);
    const int64_t step = j["step"].get<int64_t>();
    const auto e = j.find("eval");
    const bool is_eval = e != j.end() && e->is_boolean() && e->get<bool>();
    (is_eval ? evals : by_step)[step] = std::move(j);
  }
  auto rows_of = [](std::map<int64_t, nlohmann::json>& m) {
    std::vector<MetricsRow> rows;
    rows.reserve(m.size());
    for (auto& [step, j] : m) rows.push_back({step, std::move(j)});
    return rows;
  };
  return {rows_of(by_step), rows_of(evals)};
}

}  // namespace

std::string mp4_codec(const std::string& bytes) {
  // stsd: size, "stsd", version and flags, entry count, then the first entry: size, fourcc.
  const size_t at = bytes.find("stsd");
  if (at == std::string::npos || at < 4 || at + 20 > bytes.size()) return "";
  const std::string fourcc = bytes.substr(at + 16, 4);
  for (char c : fourcc)
    if (c < 0x20 || c > 0x7e) return "";
  return fourcc;
}

std::vector<Resume> parse_resumes(const std::string& log_text) {
  static const std::regex re(R"(resumed\b.*?(?:\(step (\d+)\)|at step (\d+)))");
  std::vector<Resume> out;
  std::istringstream in(log_text);
  std::string line;
  while (std::getline(in, line)) {
    std::smatch m;
    if (!std::regex_search(line, m, re)) continue;
    out.push_back({std::stoll(m[1].matched ? m[1].str() : m[2].str()), line});
  }
  return out;
}

RunData load_run(const fs::path& run_dir) {
  if (!fs::is_directory(run_dir)) fail("{}: no such run directory", run_dir.string());
  const fs::path metrics = run_dir / "metrics.jsonl";
  if (!fs::is_regular_file(metrics)) fail("{}: not found (is {} a run directory?)", metrics.string(), run_dir.string());
  RunData d;
  d.root = run_dir;
  d.name = fs::absolute(run_dir).lexically_normal().filename().string();
  if (d.name.empty()) d.name = fs::absolute(run_dir).parent_path().filename().string();
  std::tie(d.metrics, d.eval_lines) = load_metrics(metrics);

  const fs::path config = run_dir / "config.toml";
  if (fs::is_regular_file(config)) {
    d.config_text = read_text(config);
    try {
      const toml::table t = toml::parse(d.config_text, config.string());
      if (auto n = t["name"].value<std::string>()) d.name = *n;
      if (const auto* stages = t["stages"].as_array())
        for (const auto& s : *stages)
          if (const auto* st = s.as_table()) {
            const int64_t steps = (*st)["steps"].value_or(int64_t{0});
            d.stages.emplace_back((*st)["name"].value_or(std::string("?")), steps);
            d.planned_steps += steps;
          }
    } catch (const toml::parse_error& e) {
      fail("{}:{}: {}", config.string(), e.source().begin.line, e.description());
    }
  }
  d.finished = !d.stages.empty() && std::all_of(d.stages.begin(), d.stages.end(), [&](const auto& s) {
    return fs::is_directory(run_dir / "stages" / s.first);
  });

  const fs::path log = run_dir / "logs" / "coordinator.log";
  if (fs::is_regular_file(log)) d.resumes = parse_resumes(read_text(log));
  if (const fs::path mm = run_dir / "build-mismatches.jsonl"; fs::is_regular_file(mm)) {
    std::istringstream in(read_text(mm));
    for (std::string line; std::getline(in, line);) {
      const auto j = nlohmann::json::parse(line, nullptr, false);
      if (j.is_discarded() || !j.is_object()) continue;  // a line being written
      d.build_mismatches.push_back(fmt::format("worker {} ({}) at step {}: {}", j.value("worker", -1),
                                               j.value("host", std::string("?")), j.value("step", int64_t{-1}),
                                               j.value("difference", std::string())));
    }
  }

  int64_t step;
  int episode;
  std::string ext;
  if (fs::is_directory(run_dir / "eval")) {
    std::map<int64_t, nlohmann::json> evals;
    for (const auto& e : fs::directory_iterator(run_dir / "eval")) {
      if (!step_of(e.path().filename().string(), step, episode, ext) || ext != "json" || episode >= 0) continue;
      try {
        evals[step] = nlohmann::json::parse(read_text(e.path()));
      } catch (const nlohmann::json::exception& ex) {
        fail("{}: malformed JSON ({})", e.path().string(), ex.what());
      }
    }
    for (auto& [s, j] : evals) d.evals.push_back(std::move(j));
  }

  if (fs::is_directory(run_dir / "samples")) {
    std::map<int64_t, std::map<int, Sample>> samples;
    for (const auto& e : fs::directory_iterator(run_dir / "samples")) {
      if (!step_of(e.path().filename().string(), step, episode, ext) || episode < 0) continue;
      Sample& s = samples[step][episode];
      if (ext == "png") s.png = e.path();
      if (ext == "mp4") s.mp4 = e.path();
      if (ext == "txt") s.instruction = read_text(e.path());
    }
    for (auto it = samples.rbegin(); it != samples.rend(); ++it) {
      std::vector<Sample> with_png;
      for (auto& [ep, s] : it->second)
        if (!s.png.empty()) {
          if (!s.mp4.empty()) s.mp4_codec = mp4_codec(read_text(s.mp4));
          with_png.push_back(s);
        }
      if (with_png.empty()) continue;
      d.samples_step = it->first;
      d.samples = std::move(with_png);
      break;
    }
  }
  return d;
}

}  // namespace covar::report
