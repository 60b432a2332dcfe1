// The terminal's view of a run: one progress line per step (rewritten in place on a terminal,
// every 5 s otherwise) and messages between them.
#pragma once

#include <unistd.h>

#include <fmt/format.h>

#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <string>

namespace covar {

class Progress {
 public:
  Progress(bool enabled, int64_t total, int64_t from)
      : enabled_(enabled),
        tty_(::isatty(STDERR_FILENO)),
        total_(total),
        from_(from),
        start_(std::chrono::steady_clock::now()),
        last_(start_) {}
  void update(const std::string& stage, int64_t step, double loss, double lv, double la, double sps) {
    if (!enabled_) return;
    const auto now = std::chrono::steady_clock::now();
    const double elapsed = std::chrono::duration<double>(now - start_).count();
    const int64_t done = step - from_;
    const double eta = done > 0 ? elapsed / done * double(total_ - step) : 0;
    const std::string line =
        fmt::format("[{}] step {}/{}  loss {:.4f} (video {:.4f} action {:.4f})  {:.2f} samples/s  ETA {}", stage, step,
                    total_, loss, lv, la, sps, format_eta(eta));
    if (tty_) {
      std::fprintf(stderr, "\r%s\x1b[K", line.c_str());
    } else if (std::chrono::duration<double>(now - last_).count() >= 5.0 || step == total_) {
      std::fprintf(stderr, "%s\n", line.c_str());
      last_ = now;
    }
    std::fflush(stderr);
  }
  void message(const std::string& text) {
    if (tty_ && enabled_) std::fprintf(stderr, "\r\x1b[K");
    std::fprintf(stderr, "%s\n", text.c_str());
    std::fflush(stderr);
  }
  static std::string format_eta(double s) {
    if (!std::isfinite(s) || s < 0) return "?";
    const int64_t t = int64_t(s + 0.5);
    return t >= 3600 ? fmt::format("{}h{:02}m", t / 3600, t / 60 % 60) : fmt::format("{}m{:02}s", t / 60, t % 60);
  }

 private:
  bool enabled_, tty_;
  int64_t total_, from_;
  std::chrono::steady_clock::time_point start_, last_;
};

}  // namespace covar
