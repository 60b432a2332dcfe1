// The limits `covar bench` measures the step against (issue 17 item 3): the FMA peak of this CPU
// (registers only, every thread busy) and the best library SGEMM at a given size (OpenBLAS,
// each build installed, with the kernel for this CPU: any OPENBLAS_CORETYPE override removed).
#pragma once

#include <string>
#include <vector>

namespace covar::cli {

// GFLOP/s of fused multiply-adds on registers: `threads` threads, each running
// independent accumulator chains of the widest vector this build targets (AVX-512, AVX2+FMA,
// else scalar), `runs` times; one entry per run.
std::vector<double> fma_peak_gflops(int threads, int runs);
// The vector width the FMA peak ran at: "AVX-512", "AVX2+FMA" or "scalar".
const char* fma_isa();

struct LibrarySgemm {
  std::string library;         // the .so that won, e.g. /usr/lib/x86_64-linux-gnu/openblas-pthread/libopenblas.so.0
  std::vector<double> gflops;  // n×n×n SGEMM runs of that library; empty when none could be loaded
  std::string note;            // why there is no figure, or what else was tried
};
// The fastest of the OpenBLAS builds found, each measured in a child process of its own (the
// library reads OPENBLAS_CORETYPE and its thread settings when it loads), with `threads`
// threads.
LibrarySgemm library_sgemm_peak(int n, int threads, int runs);
// The child's side (`covar bench --sgemm-probe N T RUNS`, hidden): prints "library PATH" and one
// GFLOP/s figure per run; returns the exit status.
int sgemm_probe(int n, int threads, int runs);

}  // namespace covar::cli
