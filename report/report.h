// covar report: one self-contained HTML page per run, sweep or set of runs compared (issues 10
// and 19, docs/report.md).
// Charts are inline SVG generated here from the data, sample pictures and H.264 clips are base64
// data URIs, and the page has no scripts, fonts, stylesheets or images outside itself.
#pragma once

#include <filesystem>
#include <string>
#include <vector>

namespace covar {

// Writes the page of a run directory (DESIGN §7) to out atomically (temporary file, rename).
// Safe while the run is writing; the trainer calls it after every evaluation. Throws
// covar::Error (one line naming the file, and the line) on a missing directory, a missing
// metrics.jsonl or a malformed line; out is then left as it was.
void write_run_report(const std::filesystem::path& run_dir, const std::filesystem::path& out);

// A sweep directory (it has trials.jsonl, docs/sweeps.md): the ranked trials table, the
// objective against each swept parameter, and links to each trial's report.html, which this
// writes too (a trial whose directory cannot be rendered gets no link and says why).
void write_sweep_report(const std::filesystem::path& sweep_dir, const std::filesystem::path& out);

bool is_sweep_dir(const std::filesystem::path& dir);

// Several run directories side by side: their loss, learning-rate and success curves overlaid
// (one colour per run; the legend names each run and its values of the config keys in which the
// runs differ) and their final evaluations (eval/latest.json) in one table. Every run is read
// before anything is written: a missing directory or a malformed file throws covar::Error naming
// the file (and line), and out is left as it was.
void write_compare_report(const std::vector<std::filesystem::path>& run_dirs, const std::filesystem::path& out);

// Either of the above; out empty means DIR/report.html. Returns the path written.
std::filesystem::path write_report(const std::filesystem::path& dir, const std::filesystem::path& out = {});

// One directory: write_report above. Several: write_compare_report, and out is required.
std::filesystem::path write_report(const std::vector<std::filesystem::path>& dirs, const std::filesystem::path& out);

namespace report {
struct RunData;
// The page as a string (tests and write_run_report); links are relative to out_dir.
std::string render_run_page(const RunData& run, const std::filesystem::path& out_dir);
std::string base64(const std::string& bytes);
}  // namespace report

}  // namespace covar
