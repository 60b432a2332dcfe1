// Child processes for the end-to-end tests that run the `covar` binary (tests/trainer,
// tests/sweep, tests/apps): start one with its output in a file, wait for it by PID with a
// deadline, list the children of a process, and reap whatever this process was left with.
// A fixture makes the test process a child subreaper (become_subreaper() in SetUpTestSuite), so
// orphans of a killed coordinator come to it, and calls reap_children() in TearDown: no test
// leaves a process behind. (tests/comm/children.h is the fork+pidfd flavour of the comm tests.)
#pragma once

#include <fcntl.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <spawn.h>
#include <sys/prctl.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

extern char** environ;

namespace covar::testing {

// Starts `exe args...` with stdout and stderr to `out` (truncated), stdin inherited, and this
// process's environment plus env_add ("KEY=VALUE", appended: for keys the environment does not
// set). Returns the PID, or -1 (a test failure) when it cannot be started.
inline pid_t spawn_process(const std::string& exe, const std::vector<std::string>& args,
                           const std::filesystem::path& out, const std::vector<std::string>& env_add = {}) {
  std::vector<std::string> env;
  for (char** e = environ; *e; ++e) env.emplace_back(*e);
  env.insert(env.end(), env_add.begin(), env_add.end());
  std::vector<std::string> a = {exe};
  a.insert(a.end(), args.begin(), args.end());
  std::vector<char*> argv, envp;
  for (auto& s : a) argv.push_back(s.data());
  argv.push_back(nullptr);
  for (auto& s : env) envp.push_back(s.data());
  envp.push_back(nullptr);
  posix_spawn_file_actions_t fa;
  posix_spawn_file_actions_init(&fa);
  posix_spawn_file_actions_addopen(&fa, STDOUT_FILENO, out.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  posix_spawn_file_actions_adddup2(&fa, STDOUT_FILENO, STDERR_FILENO);
  pid_t pid = -1;
  const int rc = posix_spawn(&pid, exe.c_str(), &fa, nullptr, argv.data(), envp.data());
  posix_spawn_file_actions_destroy(&fa);
  if (rc != 0) {
    ADD_FAILURE() << "cannot start " << exe << ": " << std::strerror(rc);
    return -1;
  }
  return pid;
}

// Exit code of a wait status, or 128 + the signal that killed it.
inline int exit_code(int status) {
  return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
}

// Waits for pid (a child, or an orphan this subreaper adopted) and reaps it; SIGKILLs it after the
// timeout (a test failure). Returns exit_code(), or -1 when pid is not ours to wait for.
inline int wait_process(pid_t pid, double timeout_s, const std::string& what = "process") {
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::duration<double>(timeout_s);
  int status = 0;
  for (;;) {
    const pid_t r = ::waitpid(pid, &status, WNOHANG);
    if (r == pid) break;
    if (r < 0) return -1;
    if (std::chrono::steady_clock::now() > deadline) {
      ::kill(pid, SIGKILL);
      ::waitpid(pid, &status, 0);
      ADD_FAILURE() << what << " " << pid << " did not finish in " << timeout_s << " s";
      break;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(10));  // polling a child's exit
  }
  return exit_code(status);
}

// Whether child pid has exited (it stays unreaped, for wait_process).
inline bool has_exited(pid_t pid) {
  siginfo_t si{};
  return ::waitid(P_PID, pid, &si, WEXITED | WNOHANG | WNOWAIT) == 0 && si.si_pid == pid;
}

// The processes whose parent is `parent` (default: this one: what the test started or, as
// subreaper, inherited), from /proc.
inline std::vector<pid_t> child_pids(pid_t parent = ::getpid()) {
  std::vector<pid_t> out;
  for (const auto& e : std::filesystem::directory_iterator("/proc")) {
    const std::string name = e.path().filename();
    if (name.find_first_not_of("0123456789") != std::string::npos) continue;
    std::ifstream f(e.path() / "stat");
    std::string stat;
    std::getline(f, stat);
    const size_t rp = stat.rfind(')');
    if (rp == std::string::npos) continue;
    std::istringstream rest(stat.substr(rp + 2));
    char state;
    int ppid;
    rest >> state >> ppid;
    if (ppid == parent) out.push_back(std::stoi(name));
  }
  return out;
}

// Orphans (e.g. the workers of a killed coordinator) come to this process.
inline void become_subreaper() {
  ::prctl(PR_SET_CHILD_SUBREAPER, 1);
}

// For TearDown: waits up to `grace` for every remaining child to exit by itself (orphaned workers
// do when their coordinator's lease expires) and reaps it by PID, again and again while new
// orphans arrive (Chromium's helpers are reparented to us one by one as their parents exit); one
// still running at the deadline is SIGKILLed and reported as left behind. Expects no child
// afterwards.
inline void reap_children(std::chrono::milliseconds grace = std::chrono::seconds(20)) {
  const auto deadline = std::chrono::steady_clock::now() + grace;
  for (std::vector<pid_t> kids = child_pids(); !kids.empty(); kids = child_pids()) {
    for (pid_t pid : kids) {
      int status = 0;
      while (::waitpid(pid, &status, WNOHANG) == 0) {
        if (std::chrono::steady_clock::now() > deadline) {
          ::kill(pid, SIGKILL);
          ::waitpid(pid, &status, 0);
          ADD_FAILURE() << "process " << pid << " was left behind";
          break;
        }
        std::this_thread::sleep_for(std::chrono::milliseconds(10));  // polling a child's exit
      }
    }
    if (std::chrono::steady_clock::now() > deadline + std::chrono::seconds(5)) break;
  }
  EXPECT_TRUE(child_pids().empty());
}

// The whole of a file ("" when missing).
inline std::string read_file(const std::filesystem::path& p) {
  std::ifstream f(p, std::ios::binary);
  std::stringstream s;
  s << f.rdbuf();
  return s.str();
}

// An empty scratch directory covar-test-<name>-<pid> under the system's temporary directory.
inline std::filesystem::path temp_dir(const std::string& name) {
  const std::filesystem::path p =
      std::filesystem::temp_directory_path() / ("covar-test-" + name + "-" + std::to_string(::getpid()));
  std::filesystem::remove_all(p);
  std::filesystem::create_directories(p);
  return p;
}

}  // namespace covar::testing
