#include <gtest/gtest.h>

#include <fcntl.h>
#include <sys/mount.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <numbers>
#include <set>
#include <vector>

#include "core/config.h"
#include "core/config_file.h"
#include "core/dir_lock.h"
#include "core/error.h"
#include "core/file_io.h"
#include "core/log.h"
#include "core/parallel.h"
#include "core/rng.h"
#include "core/spawn.h"
#include "testing/faulty_fs.h"

namespace covar {
namespace {

TEST(Rng, PhiloxKnownAnswer) {
  // Random123's known-answer vectors for Philox4x32-10.
  const auto zero = philox4x32({0, 0, 0, 0}, {0, 0});
  EXPECT_EQ(zero[0], 0x6627e8d5u);
  EXPECT_EQ(zero[1], 0xe169c58du);
  EXPECT_EQ(zero[2], 0xbc57ac4cu);
  EXPECT_EQ(zero[3], 0x9b00dbd8u);
  const auto pi = philox4x32({0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344}, {0xa4093822, 0x299f31d0});
  EXPECT_EQ(pi[0], 0xd16cfe09u);
  EXPECT_EQ(pi[1], 0x94fdccebu);
  EXPECT_EQ(pi[2], 0x5001e420u);
  EXPECT_EQ(pi[3], 0x24126ea1u);
}

TEST(Rng, Fnv1a64KnownAnswers) {
  static_assert(fnv1a64("") == 0xcbf29ce484222325ull);
  EXPECT_EQ(fnv1a64("a"), 0xaf63dc4c8601ec8cull);
  EXPECT_EQ(fnv1a64("foobar"), 0x85944171f73967e8ull);
}

TEST(Rng, PureFunctionOfKey) {
  const CounterRng a(7, RngStream::kNoise, 1, 100, 3), b(7, RngStream::kNoise, 1, 100, 3);
  for (uint64_t i = 0; i < 100; ++i) EXPECT_EQ(a.draw(i), b.draw(i));
  // Any change of seed, stream, stage, step or sample changes the sequence.
  const CounterRng others[] = {{8, RngStream::kNoise, 1, 100, 3},
                               {7, RngStream::kTimestep, 1, 100, 3},
                               {7, RngStream::kNoise, 2, 100, 3},
                               {7, RngStream::kNoise, 1, 101, 3},
                               {7, RngStream::kNoise, 1, 100, 4}};
  for (const auto& o : others) {
    int same = 0;
    for (uint64_t i = 0; i < 64; ++i) same += o.draw(i) == a.draw(i);
    EXPECT_LT(same, 2);
  }
}

TEST(Rng, UniformAndNormalMoments) {
  const CounterRng r(1, RngStream::kTest, 0, 0, 0);
  const int n = 200000;
  double su = 0, sn = 0, sn2 = 0;
  for (int i = 0; i < n; ++i) {
    const double u = r.uniform(i);
    ASSERT_GT(u, 0.0);
    ASSERT_LT(u, 1.0);
    su += u;
    const double z = r.normal(i);
    sn += z;
    sn2 += z * z;
  }
  EXPECT_NEAR(su / n, 0.5, 0.005);
  EXPECT_NEAR(sn / n, 0.0, 0.01);
  EXPECT_NEAR(sn2 / n, 1.0, 0.015);
}

// normal(i) is Box–Muller on draws 2i and 2i+1, whichever path computes it: one value, the
// batched normals() from any first index (odd ones start mid-block) and for_each_normal's chunks.
TEST(Rng, NormalsAreBoxMullerOnTheirTwoDraws) {
  const CounterRng r(3, RngStream::kNoise, 2, 17, 5);
  auto reference = [&](uint64_t i) {
    return std::sqrt(-2.0 * std::log(r.uniform(2 * i))) * std::cos(2.0 * std::numbers::pi * r.uniform(2 * i + 1));
  };
  for (uint64_t i = 0; i < 64; ++i) EXPECT_EQ(r.normal(i), reference(i)) << i;
  for (uint64_t first : {0ull, 1ull, 6ull, 11ull})
    for (int64_t n : {0, 1, 2, 5, 8}) {
      std::vector<double> out(size_t(n) + 1, -99.0);
      r.normals(first, n, out.data());
      for (int64_t j = 0; j < n; ++j) EXPECT_EQ(out[size_t(j)], reference(first + uint64_t(j))) << first << "+" << j;
      EXPECT_EQ(out[size_t(n)], -99.0) << "normals wrote past n";
    }
  std::vector<double> seen;
  r.for_each_normal(7, 600, [&](int64_t j, double z) {
    EXPECT_EQ(j, int64_t(seen.size()));
    seen.push_back(z);
  });
  ASSERT_EQ(seen.size(), 600u);
  for (uint64_t j = 0; j < 600; ++j) EXPECT_EQ(seen[j], reference(7 + j)) << j;
}

TEST(Parallel, EveryIndexOnceForAnyThreadCount) {
  for (int threads : {1, 2, 3}) {
    set_num_threads(threads);
    std::vector<std::atomic<int>> hits(1000);
    parallel_for(1000, [&](int i) { hits[i]++; });
    for (auto& h : hits) EXPECT_EQ(h.load(), 1);
    // Nested calls run inline and still cover everything.
    std::atomic<int> total{0};
    parallel_for(10, [&](int) { parallel_for(10, [&](int) { total++; }); });
    EXPECT_EQ(total.load(), 100);
  }
  set_num_threads(1);
  EXPECT_THROW(set_num_threads(0), Error);
}

toml::table parse(std::string_view text) {
  return toml::parse(text, std::string("test.toml"));
}

struct OptimConfig {
  double lr = 1e-3;
  int warmup = 0;
  std::string kind = "cosine";
};

void read_config(const ConfigNode& n, OptimConfig& c) {
  n.read_in_range("lr", c.lr, 0.0, 1.0);
  n.read("warmup", c.warmup);
  n.read_choice("kind", c.kind, {"constant", "cosine", "step"});
  n.check_unknown();
}

TEST(Config, ReadsFieldsAndKeepsDefaults) {
  const auto t = parse("[optim]\nlr = 0.01\n");
  OptimConfig c;
  read_config(ConfigNode(&t, "", "test.toml").child("optim"), c);
  EXPECT_DOUBLE_EQ(c.lr, 0.01);
  EXPECT_EQ(c.warmup, 0);
  EXPECT_EQ(c.kind, "cosine");
}

std::string error_of(std::string_view text) {
  const auto t = parse(text);
  OptimConfig c;
  try {
    read_config(ConfigNode(&t, "", "test.toml").child("optim"), c);
  } catch (const Error& e) {
    return e.what();
  }
  return "";
}

TEST(Config, OneLineErrorsWithLocationAndNearestKey) {
  EXPECT_EQ(error_of("[optim]\nlr = 0.01\nwarmpu = 3\n"),
            "test.toml:3:1: unknown key 'optim.warmpu' (did you mean 'optim.warmup'?)");
  EXPECT_EQ(error_of("[optim]\nwarmup = \"ten\"\n"),
            "test.toml:2:10: key 'optim.warmup': expected an integer, got a string");
  EXPECT_EQ(error_of("[optim]\nlr = 2.0\n"), "test.toml:2:6: key 'optim.lr': 2 is out of range [0, 1]");
  EXPECT_EQ(error_of("[optim]\nkind = \"cosin\"\n"),
            "test.toml:2:8: key 'optim.kind': 'cosin' is not one of constant, cosine, step (did "
            "you mean 'cosine'?)");
  EXPECT_EQ(error_of("[optim]\nbogus = 1\n"), "test.toml:2:1: unknown key 'optim.bogus'");
}

TEST(Config, RangedReadsRejectNanAndInfinities) {
  EXPECT_EQ(error_of("[optim]\nlr = nan\n"),
            "test.toml:2:6: key 'optim.lr': nan is not a finite number (range [0, 1])");
  EXPECT_EQ(error_of("[optim]\nlr = -nan\n"),
            "test.toml:2:6: key 'optim.lr': nan is not a finite number (range [0, 1])");
  EXPECT_EQ(error_of("[optim]\nlr = inf\n"),
            "test.toml:2:6: key 'optim.lr': inf is not a finite number (range [0, 1])");
  EXPECT_EQ(error_of("[optim]\nlr = -inf\n"),
            "test.toml:2:6: key 'optim.lr': -inf is not a finite number (range [0, 1])");
}

TEST(DirLock, OneHolderNamedInTheErrorAndTakenOverOnceReleased) {
  const std::filesystem::path dir =
      std::filesystem::temp_directory_path() / ("covar-lock-" + std::to_string(::getpid()));
  std::filesystem::remove_all(dir);
  char host[256] = {};
  ::gethostname(host, sizeof host - 1);
  const std::string holder = "pid " + std::to_string(::getpid()) + " on host " + host;
  {
    DirLock a = DirLock::acquire(dir / "run", "run directory");
    EXPECT_TRUE(a.held());
    std::ifstream f(dir / "run" / "lock");
    std::string line;
    std::getline(f, line);
    EXPECT_EQ(line, holder);
    // flock is per open file: a second acquire, even in this process, is refused.
    try {
      DirLock b = DirLock::acquire(dir / "run", "run directory");
      ADD_FAILURE() << "second acquire succeeded";
    } catch (const Error& e) {
      EXPECT_EQ(std::string(e.what()), "run directory " + (dir / "run").string() +
                                           " is in use by another covar process (" + holder +
                                           "): wait for it to finish or stop it, or choose another directory");
    }
  }
  // Released (as when the holder dies): the lock file of the old holder is taken over.
  std::ofstream(dir / "run" / "lock") << "pid 999999 on host elsewhere\n";
  DirLock c = DirLock::acquire(dir / "run", "run directory");
  EXPECT_TRUE(c.held());
  std::ifstream f(dir / "run" / "lock");
  std::string line;
  std::getline(f, line);
  EXPECT_EQ(line, holder);
  std::filesystem::remove_all(dir);
}

// A spawned child inherits only stdin, stdout and stderr: a descriptor the parent opened without
// close-on-exec (as Cyclone DDS opens its sockets) is closed in the child. The control: a shell
// reports its own stdout as open.
TEST(Spawn, ChildrenInheritOnlyTheStandardDescriptors) {
  const int fd = ::open("/dev/null", O_RDONLY);  // deliberately without O_CLOEXEC
  ASSERT_GE(fd, 3);
  const std::filesystem::path log =
      std::filesystem::temp_directory_path() / ("covar-spawn-" + std::to_string(::getpid()) + ".txt");
  const std::string script = "for n in 1 " + std::to_string(fd) +
                             "; do if [ -e /proc/$$/fd/$n ]; then echo $n open; else echo $n closed; fi; done";
  std::string error;
  const pid_t pid = spawn_logged({"/bin/sh", "-c", script}, log, false, &error);
  ASSERT_GT(pid, 0) << error;
  int status = 0;
  ASSERT_EQ(::waitpid(pid, &status, 0), pid);
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0);
  std::ifstream in(log);
  const std::string text((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  EXPECT_EQ(text, "1 open\n" + std::to_string(fd) + " closed\n");
  ::close(fd);
  std::filesystem::remove(log);
}

namespace fsn = std::filesystem;

std::string slurp(const fsn::path& p) {
  std::ifstream f(p, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(f), std::istreambuf_iterator<char>());
}

std::vector<std::string> dir_names(const fsn::path& d) {
  std::vector<std::string> out;
  for (const auto& e : fsn::directory_iterator(d)) out.push_back(e.path().filename().string());
  std::sort(out.begin(), out.end());
  return out;
}

struct ScratchDir {
  fsn::path path = fsn::temp_directory_path() / ("covar-fileio-" + std::to_string(::getpid()));
  ScratchDir() { fsn::remove_all(path), fsn::create_directories(path); }
  ~ScratchDir() { fsn::remove_all(path); }
};

TEST(FileIo, AtomicWriteSyncsThenRenamesThenSyncsTheDirectory) {
  ScratchDir d;
  testing::FaultyFileSystem f;
  write_file_atomic(d.path / "a.txt", "one\n", 0644, f);
  ASSERT_EQ(f.log.size(), 4u);
  EXPECT_TRUE(f.log[0].starts_with("create .a.txt.tmp-")) << f.log[0];
  EXPECT_TRUE(f.log[1].starts_with("fsync .a.txt.tmp-")) << f.log[1];
  EXPECT_TRUE(f.log[2].starts_with("rename .a.txt.tmp-") && f.log[2].ends_with(" a.txt")) << f.log[2];
  EXPECT_EQ(f.log[3], "sync_dir " + d.path.filename().string());
  EXPECT_EQ(slurp(d.path / "a.txt"), "one\n");
  write_file_atomic(d.path / "a.txt", "two\n", 0644, f);
  EXPECT_EQ(slurp(d.path / "a.txt"), "two\n");
  EXPECT_EQ(dir_names(d.path), std::vector<std::string>{"a.txt"});
}

TEST(FileIo, AFullDiskKeepsThePreviousFileAndNamesIt) {
  ScratchDir d;
  write_file_atomic(d.path / "m.json", "old contents\n");
  testing::FaultyFileSystem f;
  f.budget = 5;  // the device fills after 5 bytes
  try {
    write_file_atomic(d.path / "m.json", "new contents that do not fit\n", 0644, f);
    FAIL() << "no error";
  } catch (const Error& e) {
    EXPECT_EQ(std::string(e.what()),
              (d.path / "m.json").string() + ": write failed: No space left on device (injected)");
  }
  EXPECT_EQ(slurp(d.path / "m.json"), "old contents\n");
  EXPECT_EQ(dir_names(d.path), std::vector<std::string>{"m.json"});  // the temporary is removed
  // A failed rename leaves the same.
  f.budget = SIZE_MAX, f.fail_rename = true;
  EXPECT_THROW(write_file_atomic(d.path / "m.json", "x", 0644, f), Error);
  EXPECT_EQ(slurp(d.path / "m.json"), "old contents\n");
  EXPECT_EQ(dir_names(d.path), std::vector<std::string>{"m.json"});
}

TEST(FileIo, AtomicWriteCreatesWithTheModeAndReplacesALinkNotItsTarget) {
  ScratchDir d;
  ::umask(022);
  write_file_atomic(d.path / "secret.json", "token\n", 0600);
  EXPECT_EQ(fsn::status(d.path / "secret.json").permissions() & fsn::perms::all,
            fsn::perms::owner_read | fsn::perms::owner_write);
  // A link planted at the destination is replaced; what it pointed at is untouched.
  write_file_atomic(d.path / "victim", "keep\n");
  fsn::create_symlink(d.path / "victim", d.path / "join.json");
  write_file_atomic(d.path / "join.json", "mine\n", 0600);
  EXPECT_FALSE(fsn::is_symlink(d.path / "join.json"));
  EXPECT_EQ(slurp(d.path / "join.json"), "mine\n");
  EXPECT_EQ(slurp(d.path / "victim"), "keep\n");
}

TEST(FileIo, LogsAreCreatedPrivateAndNeverThroughALink) {
  ScratchDir d;
  ::umask(022);
  const auto mode = [](const fsn::path& p) { return fsn::status(p).permissions() & fsn::perms::all; };
  const auto private_mode = fsn::perms::owner_read | fsn::perms::owner_write;
  init_logging("test", (d.path / "a.log").string());
  spdlog::info("the run's domain and partition");
  EXPECT_EQ(mode(d.path / "a.log"), private_mode);
  // A log left world-readable by an older covar is narrowed when it is opened again.
  write_file_atomic(d.path / "b.log", "old\n", 0644);
  init_logging("test", (d.path / "b.log").string());
  EXPECT_EQ(mode(d.path / "b.log"), private_mode);
  EXPECT_EQ(slurp(d.path / "b.log").substr(0, 4), "old\n");  // appended to, not truncated
  // A link planted at the log's path is refused; its target is untouched.
  write_file_atomic(d.path / "victim", "keep\n", 0644);
  fsn::create_symlink(d.path / "victim", d.path / "c.log");
  EXPECT_THROW(init_logging("test", (d.path / "c.log").string()), Error);
  EXPECT_EQ(slurp(d.path / "victim"), "keep\n");
  EXPECT_EQ(mode(d.path / "victim"),
            fsn::perms::owner_read | fsn::perms::owner_write | fsn::perms::group_read | fsn::perms::others_read);
  init_logging("test_core", "");
}

TEST(FileIo, AppendFileWritesWholeLinesAndNamesTheFileWhenFull) {
  ScratchDir d;
  {
    AppendFile a(d.path / "metrics.jsonl");
    a.line("{\"step\": 1}");
    EXPECT_EQ(slurp(d.path / "metrics.jsonl"), "{\"step\": 1}\n");  // in the file on return
  }
  testing::FaultyFileSystem f;
  AppendFile a(d.path / "metrics.jsonl", f);
  a.line("{\"step\": 2}");
  f.budget = 4;
  try {
    a.line("{\"step\": 3}");
    FAIL() << "no error";
  } catch (const Error& e) {
    EXPECT_EQ(std::string(e.what()),
              (d.path / "metrics.jsonl").string() + ": write failed: No space left on device (injected)");
  }
  EXPECT_EQ(slurp(d.path / "metrics.jsonl"), "{\"step\": 1}\n{\"step\": 2}\n{\"st");  // a torn last line
}

TEST(FileIo, ReadOnlyDirectoryIsAOneLineErrorNamingTheFile) {
  ScratchDir d;
  const fsn::path ro = d.path / "ro";
  fsn::create_directories(ro);
  // As root (CI), a read-only tmpfs; otherwise a directory without write permission.
  const bool mounted = ::geteuid() == 0 && ::mount("tmpfs", ro.c_str(), "tmpfs", MS_RDONLY, "size=64k") == 0;
  if (!mounted) {
    if (::geteuid() == 0) GTEST_SKIP() << "root without CAP_SYS_ADMIN: cannot mount a read-only tmpfs";
    fsn::permissions(ro, fsn::perms::owner_read | fsn::perms::owner_exec);
  }
  std::string what;
  try {
    write_file_atomic(ro / "config.toml", "x");
  } catch (const Error& e) {
    what = e.what();
  }
  if (mounted)
    ::umount(ro.c_str());
  else
    fsn::permissions(ro, fsn::perms::owner_all);
  const std::string reason = mounted ? "Read-only file system" : "Permission denied";
  EXPECT_EQ(what, (ro / "config.toml").string() + ": cannot create: " + reason);
  EXPECT_FALSE(fsn::exists(ro / "config.toml"));
}

// What `covar config show` prints and runs/NAME/config.toml holds loads again to the same
// values, whatever the strings hold (fuzz/regressions/config/: a line break was written as a
// one-line literal string that no parser reads).
TEST(ConfigFile, ShownConfigLoadsAgainToTheSameValues) {
  const toml::table t{{"a", "line\nbreak"}, {"b", "it's \"quoted\"\t\\"}, {"c", "\nleading break"},
                      {"d", "'''"},         {"e", "\x01\x7f\r"},          {"f", toml::table{{"g", "\u00e9\n"}}}};
  const std::string shown = to_toml_string(t);
  toml::table again;
  ASSERT_NO_THROW(again = toml::parse(shown)) << shown;
  EXPECT_TRUE(config_differences(t, again).empty()) << shown;
  EXPECT_EQ(again["a"].value<std::string>(), "line\nbreak");
  EXPECT_EQ(again["c"].value<std::string>(), "\nleading break");
}

// A config nesting tables past 64 levels is refused at load with one line naming the file and the
// key: printed back, its inline tables went past toml++'s 256 nested values and config.toml did
// not load again (fuzz/regressions/config/nesting_deeper_than_it_prints). 64 levels still load.
TEST(ConfigFile, NestingDeeperThanItCanBeWrittenBackIsRefused) {
  const std::string path = ::testing::TempDir() + "/covar-deep.toml";
  auto nested = [](int depth) {
    std::string s = "a = ";
    for (int i = 1; i < depth; ++i) s += "{ a = ";
    s += "1";
    for (int i = 1; i < depth; ++i) s += " }";
    return s + "\n";
  };
  std::ofstream(path) << nested(64);
  const toml::table ok = load_config_file(path, {});
  EXPECT_NO_THROW((void)toml::parse(to_toml_string(ok)));
  std::ofstream(path, std::ios::trunc) << nested(65);
  try {
    load_config_file(path, {});
    ADD_FAILURE() << "65 levels accepted";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find(path + ": 'a.a.a."), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find("more than 64 deep"), std::string::npos) << e.what();
  }
  std::remove(path.c_str());
}

// An override that is not UTF-8 is refused: its key (taken as it is, not parsed) was written to
// config.toml as other characters (fuzz/regressions/config/override_key_invalid_utf8).
TEST(ConfigFile, OverrideThatIsNotUtf8IsRefused) {
  for (const std::string bad : {"stage\xff.lr=1", "name=caf\xc3", "a=\xed\xa0\x80", "a=\xc0\xaf"}) {
    toml::table t;
    try {
      apply_override(t, bad);
      ADD_FAILURE() << "accepted: " << bad;
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find("not valid UTF-8"), std::string::npos) << e.what();
    }
  }
  toml::table t;
  apply_override(t, "model.name=caf\xc3\xa9\xe2\x82\xac\xf0\x9f\x99\x82");  // é, €, an emoji
  const toml::table again = toml::parse(to_toml_string(t));
  EXPECT_TRUE(config_differences(t, again).empty()) << to_toml_string(t);
}

// A key an override creates is a bare key (fuzz/regressions/config/override_key_tab: a tab was
// printed unquoted, and config.toml did not parse); existing keys are matched as they are.
TEST(ConfigFile, OverrideCreatesOnlyBareKeys) {
  for (const std::string bad : {"\t=1", "a b=1", "train.st\teps=1", "x.\"q\"=1", "caf\xc3\xa9=1"}) {
    toml::table t{{"train", toml::table{}}};
    try {
      apply_override(t, bad);
      ADD_FAILURE() << "accepted: " << bad;
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find("is not a bare TOML key"), std::string::npos) << e.what();
    }
  }
  toml::table t = toml::parse("[\"odd key\"]\nx = 1\n[[stages]]\nname = \"co train\"\n");
  apply_override(t, "odd key.x=2");
  apply_override(t, "stages.co train.optim-2.lr_x=3");
  apply_override(t, "stages.*.steps=4");
  EXPECT_EQ(t["odd key"]["x"].value<int64_t>(), 2);
  EXPECT_EQ(t["stages"][0]["optim-2"]["lr_x"].value<int64_t>(), 3);
  const toml::table again = toml::parse(to_toml_string(t));
  EXPECT_TRUE(config_differences(t, again).empty()) << to_toml_string(t);
}

// A config file's keys are what the written config can hold: toml++ prints a key with a tab,
// a line break or a single quote bare, so such keys are refused where the file is read.
TEST(ConfigFile, KeysTheWrittenConfigCannotHoldAreRefused) {
  const auto dir = std::filesystem::temp_directory_path() / ("covar_keys_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  for (const std::string text : {"\"a\\tb\" = 1\n", "[x]\n\"it's\" = 1\n", "y = [{ \"l\\nm\" = 2 }]\n"}) {
    std::ofstream(dir / "k.toml") << text;
    try {
      load_config_file((dir / "k.toml").string());
      ADD_FAILURE() << "accepted: " << text;
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find("k.toml:"), std::string::npos) << e.what();
      EXPECT_NE(std::string(e.what()).find("a key holding a tab"), std::string::npos) << e.what();
    }
  }
  std::ofstream(dir / "k.toml") << "[init.name_map]\n\"video.blocks.0\" = \"a b\"\n";
  EXPECT_EQ(load_config_file((dir / "k.toml").string())["init"]["name_map"]["video.blocks.0"].value<std::string>(),
            "a b");
  std::filesystem::remove_all(dir);
}

// A `base` whose name is too long for the file system is a one-line error
// (fuzz/regressions/config/base_name_too_long: std::filesystem_error escaped and aborted).
TEST(ConfigFile, BaseNameTooLongIsAnError) {
  const auto dir = std::filesystem::temp_directory_path() / ("covar_long_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  std::ofstream(dir / "run.toml") << "base = \"/" << std::string(300, 'x') << "/" << std::string(5000, 'y') << "\"\n";
  try {
    load_config_file((dir / "run.toml").string());
    ADD_FAILURE() << "accepted";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("config file not found"), std::string::npos) << e.what();
  }
  std::filesystem::remove_all(dir);
}

// One differing-keys helper for the resume check and the run comparison page: a key whose value
// is not the same everywhere, or that some configs lack; arrays of tables by index.
TEST(ConfigFile, FlattenAndDifferingKeysOverSeveralConfigs) {
  const toml::table a =
      toml::parse("seed = 1\nname = 'a'\n[model]\npatch = 8\nkind = 'x'\n[[stages]]\nname = 's'\nsteps = 3\n");
  const auto fa = flatten_config(a);
  EXPECT_EQ(fa.at("seed"), "1");
  EXPECT_EQ(fa.at("model.kind"), "\"x\"");  // basic strings, as config.toml has them
  EXPECT_EQ(fa.at("stages[0].steps"), "3");
  auto fb = fa, fc = fa;
  fb["seed"] = "2";
  fc["model.patch"] = "4";
  fc.erase("model.kind");
  EXPECT_TRUE(differing_keys({fa, fa, fa}).empty());
  EXPECT_EQ(differing_keys({fa, fb}), (std::vector<std::string>{"seed"}));
  // b and c differ from a in different keys, and c lacks one: every such key, sorted.
  EXPECT_EQ(differing_keys({fa, fb, fc}), (std::vector<std::string>{"model.kind", "model.patch", "seed"}));
  EXPECT_EQ(differing_keys({fb, fa, fa}), (std::vector<std::string>{"seed"}));  // the odd one first
  EXPECT_EQ(differing_keys({fa}), std::vector<std::string>{});
  toml::table b = a;
  b.insert_or_assign("seed", 2);
  EXPECT_EQ(config_differences(a, b), (std::vector<std::string>{"seed"}));
  EXPECT_TRUE(config_differences(a, b, {"seed"}).empty());
}

TEST(Config, EditDistance) {
  EXPECT_EQ(edit_distance("kitten", "sitting"), 3u);
  EXPECT_EQ(nearest("widht", {"width", "depth"}), "width");
  EXPECT_EQ(nearest("zzzzz", {"width", "depth"}), "");
}

}  // namespace
}  // namespace covar
