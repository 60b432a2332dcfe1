// Checkpoint save/load throughput for an arena of the `bench` model's size (~3.6 M float
// params over 200 tensors; the real bench model is C=128, depth 4) against the disk's
// sequential write rate measured the same way (plain write() + fsync of the same bytes in
// files of the same sizes). Not a test; run by hand:
//   ckpt_bench [DIR] [RUNS]     (DIR defaults to the system temp dir)
#include <fcntl.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <vector>

#include "checkpoints/checkpoint.h"
#include "core/error.h"
#include "core/log.h"
#include "optim/adamw.h"
#include "optim/ema.h"

namespace fs = std::filesystem;
using namespace covar;

static double now() {
  return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

static double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

int main(int argc, char** argv) {
  init_logging("ckpt_bench", "");
  const fs::path base = argc > 1 ? fs::path(argv[1]) : fs::temp_directory_path();
  const int runs = argc > 2 ? std::atoi(argv[2]) : 5;
  const fs::path dir = base / ("covar-ckpt-bench-" + std::to_string(::getpid()));
  fs::create_directories(dir);

  ParamArena<float> arena;
  for (int i = 0; i < 100; ++i) {
    arena.add(fmt::format("blocks.{}.w", i), {128, 280});
    arena.add(fmt::format("blocks.{}.b", i), {128});
  }
  arena.allocate();
  for (size_t i = 0; i < arena.size(); ++i) arena.params()[i] = static_cast<float>(i % 1000) * 1e-3f;
  AdamW opt(OptimConfig{}, arena);
  Ema ema(EmaConfig{}, arena.params());
  size_t numel = 0;
  for (const auto& e : arena.entries()) numel += e.numel;

  std::vector<double> save_s, load_s, cold_s, disk_s;
  uint64_t bytes = 0;
  std::vector<uint64_t> file_sizes;
  for (int r = 0; r < runs; ++r) {
    CheckpointManager mgr(dir / "checkpoints", CheckpointConfig{.keep_last = 0});
    TrainState st;
    st.step = r + 1;
    double t0 = now();
    const fs::path p = mgr.save(arena, &ema, &opt, st);
    save_s.push_back(now() - t0);
    bytes = 0, file_sizes.clear();
    for (const auto& e : fs::directory_iterator(p)) bytes += e.file_size(), file_sizes.push_back(e.file_size());

    t0 = now();
    load_checkpoint(p, {&arena, &ema, &opt});
    load_s.push_back(now() - t0);
    // Again with this checkpoint's pages dropped from the page cache (only these files).
    for (const auto& e : fs::directory_iterator(p)) {
      const int fd = ::open(e.path().c_str(), O_RDONLY);
      ::posix_fadvise(fd, 0, 0, POSIX_FADV_DONTNEED);
      ::close(fd);
    }
    t0 = now();
    load_checkpoint(p, {&arena, &ema, &opt});
    cold_s.push_back(now() - t0);

    // The disk, the same way: same file sizes, write() + fsync each, fsync the directory.
    const fs::path raw = dir / "raw";
    fs::create_directories(raw);
    std::vector<char> buf(*std::max_element(file_sizes.begin(), file_sizes.end()), 'x');
    t0 = now();
    for (size_t i = 0; i < file_sizes.size(); ++i) {
      const int fd = ::open((raw / std::to_string(i)).c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
      size_t off = 0;
      while (off < file_sizes[i]) off += static_cast<size_t>(::write(fd, buf.data() + off, file_sizes[i] - off));
      ::fsync(fd);
      ::close(fd);
    }
    const int dfd = ::open(raw.c_str(), O_RDONLY | O_DIRECTORY);
    ::fsync(dfd);
    ::close(dfd);
    disk_s.push_back(now() - t0);
    fs::remove_all(raw);
    fs::remove_all(p);  // outside the timings: retention's deletes are not part of a save's cost here
  }
  fs::remove_all(dir);
  // One AdamW step (clip on) over the same arena, for scale.
  std::vector<double> step_s;
  for (size_t i = 0; i < arena.size(); ++i) arena.grads()[i] = 1e-3f * static_cast<float>(i % 17);
  AdamW clipped(OptimConfig{.grad_clip = 1.0}, arena);
  for (int r = 0; r < runs; ++r) {
    const double t0 = now();
    clipped.step(arena, 1e-4, r);
    step_s.push_back(now() - t0);
  }
  const double mb = static_cast<double>(bytes) / 1e6;
  std::printf(
      "arena: %zu tensors, %zu params (%.1f MB F32); checkpoint: %.1f MB in %zu files; %d runs, "
      "medians\n",
      arena.entries().size(), numel, numel * 4 / 1e6, mb, file_sizes.size(), runs);
  std::printf("save (write+hash+fsync+rename):  %7.1f MB/s  (%.3f s)\n", mb / median(save_s), median(save_s));
  std::printf("load (read+verify+parse+copy):   %7.1f MB/s  (%.3f s, page cache warm)\n", mb / median(load_s),
              median(load_s));
  std::printf("load, files dropped from cache:    %7.1f MB/s  (%.3f s)\n", mb / median(cold_s), median(cold_s));
  std::printf("disk (write()+fsync same bytes): %7.1f MB/s  (%.3f s)\n", mb / median(disk_s), median(disk_s));
  std::printf("AdamW step (norm + clip + update, 1 thread): %.1f ms\n", 1e3 * median(step_s));
  return 0;
}
