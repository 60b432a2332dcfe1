// Child processes for the comm tests: started by fork+exec, each reaped by its PID; waiting is
// on a pidfd with a timeout (no sleeps); a fixture's TearDown kills and reaps what is left.
#pragma once

#include <gtest/gtest.h>
#include <poll.h>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/syscall.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <string>
#include <vector>

namespace covar::testing {

struct Child {
  pid_t pid = -1;
  int pidfd = -1;
  bool reaped = false;
  int status = 0;
};

class Children {
 public:
  ~Children() { kill_all(); }

  // Starts `exe args...`; the child dies with us (PR_SET_PDEATHSIG) should the test crash.
  // With stdout_fd, the child's stdout goes to a pipe whose read end is stored there.
  Child* spawn(const std::string& exe, const std::vector<std::string>& args, int* stdout_fd = nullptr) {
    int pfd[2] = {-1, -1};
    if (stdout_fd && pipe(pfd) != 0) ADD_FAILURE() << "pipe failed";
    std::vector<std::string> all{exe};
    all.insert(all.end(), args.begin(), args.end());
    std::vector<char*> argv;
    for (auto& a : all) argv.push_back(a.data());
    argv.push_back(nullptr);
    pid_t parent = getpid();
    pid_t pid = fork();
    if (pid == 0) {
      prctl(PR_SET_PDEATHSIG, SIGKILL);
      if (getppid() != parent) _exit(127);
      if (stdout_fd) {
        dup2(pfd[1], 1);
        close(pfd[0]);
        close(pfd[1]);
      }
      execv(exe.c_str(), argv.data());
      _exit(127);
    }
    EXPECT_GT(pid, 0) << "fork failed";
    if (stdout_fd) {
      close(pfd[1]);
      *stdout_fd = pfd[0];
    }
    auto c = std::make_unique<Child>();
    c->pid = pid;
    c->pidfd = static_cast<int>(syscall(SYS_pidfd_open, pid, 0));
    EXPECT_GE(c->pidfd, 0) << "pidfd_open failed";
    kids_.push_back(std::move(c));
    return kids_.back().get();
  }

  // Waits up to timeout for the child to exit and reaps it; returns its exit code, or -1 when it
  // did not exit in time (it is then still running), or 128+signal when killed by a signal.
  static int wait(Child* c, std::chrono::milliseconds timeout) {
    if (!c->reaped) {
      pollfd p{c->pidfd, POLLIN, 0};
      int r = poll(&p, 1, static_cast<int>(timeout.count()));
      if (r <= 0) return -1;
      if (waitpid(c->pid, &c->status, 0) != c->pid) return -1;
      c->reaped = true;
      close(c->pidfd);
      c->pidfd = -1;
    }
    if (WIFEXITED(c->status)) return WEXITSTATUS(c->status);
    if (WIFSIGNALED(c->status)) return 128 + WTERMSIG(c->status);
    return -1;
  }

  // Reads fd until a line starting with `prefix` arrived (true) or timeout/EOF (false).
  static bool wait_line(int fd, const std::string& prefix, std::chrono::milliseconds timeout) {
    std::string buf;
    auto deadline = std::chrono::steady_clock::now() + timeout;
    for (;;) {
      for (size_t at = 0, nl; (nl = buf.find('\n', at)) != std::string::npos; at = nl + 1)
        if (buf.compare(at, prefix.size(), prefix) == 0) return true;
      auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - std::chrono::steady_clock::now());
      if (left.count() <= 0) return false;
      pollfd p{fd, POLLIN, 0};
      if (poll(&p, 1, static_cast<int>(left.count())) <= 0) return false;
      char tmp[512];
      ssize_t n = read(fd, tmp, sizeof tmp);
      if (n <= 0) return false;
      buf.append(tmp, static_cast<size_t>(n));
    }
  }

  static void kill_and_reap(Child* c) {
    if (c->reaped) return;
    kill(c->pid, SIGKILL);
    wait(c, std::chrono::milliseconds(10000));
  }

  void kill_all() {
    for (auto& c : kids_) kill_and_reap(c.get());
  }

 private:
  std::vector<std::unique_ptr<Child>> kids_;
};

}  // namespace covar::testing
