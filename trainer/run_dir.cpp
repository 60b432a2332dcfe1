#include "trainer/run_dir.h"

#include <fcntl.h>
#include <unistd.h>

#include <fstream>
#include <sstream>
#include <vector>

#include "core/error.h"

namespace covar {
namespace fs = std::filesystem;

void RunDir::create() const {
  for (const auto& d : {root, checkpoints(), stages(), samples(), eval(), logs()}) {
    std::error_code ec;
    fs::create_directories(d, ec);
    if (ec) fail("{}: cannot create directory ({})", d.string(), ec.message());
  }
}

MetricsLog::MetricsLog(const fs::path& path, int64_t keep_step) {
  std::vector<std::string> kept;
  if (std::ifstream in(path); in) {
    std::string line;
    while (std::getline(in, line)) {
      if (line.empty()) continue;
      try {
        const auto j = nlohmann::json::parse(line);
        if (j.value("step", int64_t(0)) > keep_step) continue;
        kept.push_back(line);
        if (j.value("eval", false)) evals_.emplace(j.value("step", int64_t(0)), j.value("stage", std::string()));
      } catch (const std::exception&) {
        // a torn last line from a killed process: dropped
      }
    }
  }
  std::string text;
  for (const auto& l : kept) text += l + "\n";
  write_file_atomic(path, text);
  out_ = AppendFile(path);
}

void MetricsLog::append(const nlohmann::json& record) {
  out_.line(record.dump());
}

bool MetricsLog::append_eval(const nlohmann::json& record) {
  if (!evals_.emplace(record.value("step", int64_t(0)), record.value("stage", std::string())).second) return false;
  append(record);
  return true;
}

}  // namespace covar
