#include "trainer/run_dir.h"

#include <fcntl.h>
#include <unistd.h>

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

void write_file_atomic(const fs::path& path, const std::string& text) {
  const fs::path tmp = path.string() + ".tmp";
  const int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  if (fd < 0) fail("{}: cannot write", tmp.string());
  size_t done = 0;
  while (done < text.size()) {
    const ssize_t n = ::write(fd, text.data() + done, text.size() - done);
    if (n <= 0) {
      ::close(fd);
      fail("{}: write failed", tmp.string());
    }
    done += size_t(n);
  }
  ::fsync(fd);
  ::close(fd);
  fs::rename(tmp, path);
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
  out_.open(path, std::ios::app);
  if (!out_) fail("{}: cannot append", path.string());
}

void MetricsLog::append(const nlohmann::json& record) {
  out_ << record.dump() << "\n";
  out_.flush();
}

bool MetricsLog::append_eval(const nlohmann::json& record) {
  if (!evals_.emplace(record.value("step", int64_t(0)), record.value("stage", std::string())).second) return false;
  append(record);
  return true;
}

}  // namespace covar
