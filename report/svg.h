// Inline SVG charts generated from the data (docs/report.md says why SVG): line charts against
// the step with stage and resume markers, and scatter plots for sweeps. Output is a string of
// markup with stable ids and classes that tests and CSS rely on.
#pragma once

#include <limits>
#include <string>
#include <vector>

namespace covar::report {

// One series of a line chart. A NaN y breaks the line (the key is absent at that step).
struct Series {
  std::string key;    // data-series, e.g. "loss_video"
  std::string label;  // legend text
  std::string color;
  std::vector<double> x, y;
  std::string last_repr;  // the last value exactly as metrics.jsonl spells it (data-last)
  std::string run;        // data-run on the curve and its legend entry when set (the comparison page)
};

struct Marker {
  double x = 0;
  long long step = 0;  // data-step
  std::string label;
  std::string cls;  // "stage-boundary" or "resume-marker"
};

struct LineChart {
  std::string id;  // e.g. "chart-loss"
  std::string title;
  std::string y_label;
  std::vector<Series> series;
  std::vector<Marker> markers;
  bool log_y = false;
  bool smoothed = true;  // also draw an EMA series (class "curve smooth"), shown by the toggle
  // A fixed y range when both are finite (rates: [0, 1]); otherwise the data's.
  double y_min = std::numeric_limits<double>::quiet_NaN(), y_max = std::numeric_limits<double>::quiet_NaN();
  // The x range covers at least [x_min, x_max] when finite (a chart of evaluations spans the run).
  double x_min = std::numeric_limits<double>::quiet_NaN(), x_max = std::numeric_limits<double>::quiet_NaN();
  bool dots = false;  // a dot (circle.dot) at every point: series with few points (evaluations)
};

struct ScatterPoint {
  double x = 0, y = 0;
  std::string label;  // tooltip
  std::string link;   // optional href (a trial's report)
};

struct ScatterChart {
  std::string id;
  std::string title, x_label, y_label;
  std::vector<ScatterPoint> points;
  std::vector<std::string> categories;  // non-empty: x is an index into these
  bool log_x = false;
};

std::string render(const LineChart& chart);
std::string render(const ScatterChart& chart);

// Exponential moving average with bias correction (as TensorBoard smooths); NaNs restart it.
std::vector<double> ema(const std::vector<double>& y, double weight);

std::string escape_html(const std::string& s);

// Shortest round-trip text for a double ("0.001", "1.5e-05"); "nan"/"inf" as such.
std::string num(double v);
// For tables: 4 significant digits.
std::string num4(double v);

}  // namespace covar::report
