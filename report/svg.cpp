#include "report/svg.h"

#include <fmt/format.h>

#include <algorithm>
#include <charconv>
#include <cmath>
#include <limits>

namespace covar::report {

namespace {

constexpr double kW = 760, kH = 280;  // viewBox
constexpr double kLeft = 64, kRight = 30, kTop = 30, kBottom = 40;
constexpr size_t kMaxDrawn = 4000;  // points per drawn path (docs/report.md)

struct Axis {
  double lo = 0, hi = 1;
  bool log = false;
  double px_lo = 0, px_hi = 1;
  double map(double v) const {
    const double a = log ? std::log10(lo) : lo, b = log ? std::log10(hi) : hi;
    const double t = ((log ? std::log10(v) : v) - a) / (b - a);
    return px_lo + t * (px_hi - px_lo);
  }
};

double nice_step(double range) {
  const double raw = range / 5;
  const double mag = std::pow(10, std::floor(std::log10(raw)));
  const double f = raw / mag;
  return (f < 1.5 ? 1 : f < 3 ? 2 : f < 7 ? 5 : 10) * mag;
}

// A padded range around [lo, hi]; a flat series gets a visible band.
Axis make_axis(double lo, double hi, bool log, double px_lo, double px_hi, bool pad) {
  Axis a;
  a.log = log;
  a.px_lo = px_lo;
  a.px_hi = px_hi;
  if (!std::isfinite(lo) || !std::isfinite(hi)) lo = 0, hi = 1;
  if (log) {
    if (hi <= lo) hi = lo * 10;
    a.lo = lo / (pad ? 1.3 : 1);
    a.hi = hi * (pad ? 1.3 : 1);
    return a;
  }
  if (hi <= lo) {
    const double d = lo == 0 ? 1 : std::abs(lo) * 0.1;
    lo -= d, hi += d;
  }
  const double p = pad ? (hi - lo) * 0.05 : 0;
  a.lo = lo - p;
  a.hi = hi + p;
  return a;
}

std::vector<double> ticks(const Axis& a) {
  std::vector<double> t;
  if (a.log) {
    for (double e = std::floor(std::log10(a.lo)); e <= std::ceil(std::log10(a.hi)); ++e) {
      const double v = std::pow(10, e);
      if (v >= a.lo && v <= a.hi) t.push_back(v);
    }
    if (t.size() < 3) {  // less than two decades: 1-2-5 within each
      t.clear();
      for (double e = std::floor(std::log10(a.lo)); e <= std::ceil(std::log10(a.hi)); ++e)
        for (double m : {1.0, 2.0, 5.0}) {
          const double v = m * std::pow(10, e);
          if (v >= a.lo && v <= a.hi) t.push_back(v);
        }
    }
    if (t.size() < 2) t = {a.lo, a.hi};
    return t;
  }
  const double s = nice_step(a.hi - a.lo);
  for (double v = std::ceil(a.lo / s) * s; v <= a.hi + s * 1e-9; v += s) t.push_back(std::abs(v) < s * 1e-9 ? 0 : v);
  return t;
}

std::string tick_text(double v) {
  std::string s = fmt::format("{:.4g}", v);
  return s;
}

void frame(std::string& o, const Axis& x, const Axis& y, const std::string& x_label, const std::string& y_label,
           bool integer_x) {
  o += fmt::format(R"(<rect class="plot-area" x="{}" y="{}" width="{}" height="{}"/>)", kLeft, kTop,
                   kW - kLeft - kRight, kH - kTop - kBottom);
  for (double v : ticks(y)) {
    const double py = y.map(v);
    o += fmt::format(R"(<line class="grid" x1="{}" x2="{}" y1="{:.1f}" y2="{:.1f}"/>)", kLeft, kW - kRight, py, py);
    o += fmt::format(R"(<text class="tick" x="{}" y="{:.1f}" text-anchor="end">{}</text>)", kLeft - 4, py + 4,
                     tick_text(v));
  }
  for (double v : ticks(x)) {
    if (integer_x && v != std::floor(v)) continue;
    const double px = x.map(v);
    o += fmt::format(R"(<text class="tick" x="{:.1f}" y="{}" text-anchor="middle">{}</text>)", px, kH - kBottom + 16,
                     tick_text(v));
  }
  o += fmt::format(R"(<text class="axis-label" x="{}" y="{}" text-anchor="middle">{}</text>)",
                   (kLeft + kW - kRight) / 2, kH - 6, escape_html(x_label));
  o += fmt::format(
      R"x(<text class="axis-label" x="12" y="{}" text-anchor="middle" transform="rotate(-90 12 {})">{}</text>)x",
      (kTop + kH - kBottom) / 2, (kTop + kH - kBottom) / 2, escape_html(y_label));
}

// "M x y L x y ..." with a new M after every NaN; returns the number of drawn points.
size_t path_of(const std::vector<double>& xs, const std::vector<double>& ys, const Axis& x, const Axis& y,
               std::string& d) {
  size_t finite = 0;
  for (double v : ys) finite += std::isfinite(v) ? 1 : 0;
  const size_t stride = finite > kMaxDrawn ? (finite + kMaxDrawn - 1) / kMaxDrawn : 1;
  bool pen = false;
  size_t k = 0, drawn = 0;
  for (size_t i = 0; i < xs.size(); ++i) {
    if (!std::isfinite(ys[i]) || (y.log && ys[i] <= 0)) {
      pen = false;
      continue;
    }
    const bool last = i + 1 == xs.size() || !std::isfinite(ys[i + 1]);
    if (k++ % stride != 0 && !last && pen) continue;
    d += fmt::format("{}{:.1f} {:.1f} ", pen ? "L" : "M", x.map(xs[i]), y.map(ys[i]));
    pen = true;
    ++drawn;
  }
  if (!d.empty()) d.pop_back();
  return drawn;
}

}  // namespace

std::string escape_html(const std::string& s) {
  std::string o;
  o.reserve(s.size());
  for (char c : s) {
    switch (c) {
      case '&':
        o += "&amp;";
        break;
      case '<':
        o += "&lt;";
        break;
      case '>':
        o += "&gt;";
        break;
      case '"':
        o += "&quot;";
        break;
      case '\'':
        o += "&#39;";
        break;
      default:
        o += c;
    }
  }
  return o;
}

std::string num(double v) {
  if (std::isnan(v)) return "nan";
  if (std::isinf(v)) return v > 0 ? "inf" : "-inf";
  char buf[64];
  const auto r = std::to_chars(buf, buf + sizeof buf, v);
  return std::string(buf, r.ptr);
}

std::string num4(double v) {
  if (!std::isfinite(v)) return num(v);
  return fmt::format("{:.4g}", v);
}

std::vector<double> ema(const std::vector<double>& y, double weight) {
  std::vector<double> out(y.size(), std::numeric_limits<double>::quiet_NaN());
  double acc = 0, norm = 0;
  for (size_t i = 0; i < y.size(); ++i) {
    if (!std::isfinite(y[i])) {
      acc = norm = 0;
      continue;
    }
    acc = weight * acc + (1 - weight) * y[i];
    norm = weight * norm + (1 - weight);
    out[i] = acc / norm;
  }
  return out;
}

std::string render(const LineChart& c) {
  double x_lo = std::numeric_limits<double>::infinity(), x_hi = -x_lo, y_lo = x_lo, y_hi = -x_lo;
  for (const auto& s : c.series)
    for (size_t i = 0; i < s.x.size(); ++i) {
      if (!std::isfinite(s.y[i]) || (c.log_y && s.y[i] <= 0)) continue;
      x_lo = std::min(x_lo, s.x[i]), x_hi = std::max(x_hi, s.x[i]);
      y_lo = std::min(y_lo, s.y[i]), y_hi = std::max(y_hi, s.y[i]);
    }
  const bool empty = !std::isfinite(y_lo);
  if (!empty && std::isfinite(c.x_min) && std::isfinite(c.x_max))
    x_lo = std::min(x_lo, c.x_min), x_hi = std::max(x_hi, c.x_max);
  // The x range is the data's; markers outside it (another stage's boundary) are not drawn.
  if (empty)
    for (const auto& m : c.markers) x_lo = std::min(x_lo, m.x), x_hi = std::max(x_hi, m.x);
  const Axis x = make_axis(x_lo, x_hi, false, kLeft, kW - kRight, false);
  const bool fixed_y = std::isfinite(c.y_min) && std::isfinite(c.y_max) && c.y_min < c.y_max;
  const Axis y = fixed_y ? make_axis(c.y_min, c.y_max, false, kH - kBottom, kTop, true)
                         : make_axis(y_lo, y_hi, c.log_y && !empty, kH - kBottom, kTop, true);

  std::string o =
      fmt::format(R"(<figure class="chart" id="{}"><figcaption>{}</figcaption>)", c.id, escape_html(c.title));
  o += fmt::format(R"(<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {} {}" role="img" aria-label="{}">)", kW, kH,
                   escape_html(c.title));
  frame(o, x, y, "step", c.y_label, true);
  if (empty)
    o += fmt::format(R"(<text class="empty" x="{}" y="{}" text-anchor="middle">no data yet</text>)", kW / 2, kH / 2);
  for (const auto& m : c.markers) {
    if (m.x < x.lo || m.x > x.hi) continue;
    const double px = x.map(m.x);
    o += fmt::format(R"(<g class="{}" data-step="{}"><line x1="{:.1f}" x2="{:.1f}" y1="{}" y2="{}"/>)", m.cls, m.step,
                     px, px, kTop, kH - kBottom);
    o += fmt::format(R"(<text x="{:.1f}" y="{}">{}</text><title>{}</title></g>)", px + 3,
                     m.cls == "resume-marker" ? kH - kBottom - 6 : kTop + 12, escape_html(m.label),
                     escape_html(m.label));
  }
  for (const auto& s : c.series) {
    const std::string run_attr = s.run.empty() ? "" : fmt::format(" data-run=\"{}\"", escape_html(s.run));
    size_t n = 0;
    for (double v : s.y) n += std::isfinite(v) ? 1 : 0;
    if (n == 0) continue;
    std::string d;
    const size_t drawn = path_of(s.x, s.y, x, y, d);
    o += fmt::format(
        R"(<path class="curve raw" data-series="{}"{} data-points="{}" data-drawn="{}" data-last="{}" stroke="{}" d="{}"><title>{} (last {})</title></path>)",
        s.key, run_attr, n, drawn, escape_html(s.last_repr), s.color, d, escape_html(s.label),
        escape_html(s.last_repr));
    if (c.smoothed && n > 2) {
      std::string ds;
      const auto sm = ema(s.y, 0.8);
      const size_t drawn_s = path_of(s.x, sm, x, y, ds);
      o += fmt::format(
          R"(<path class="curve smooth" data-series="{}"{} data-points="{}" data-drawn="{}" stroke="{}" d="{}"/>)",
          s.key, run_attr, n, drawn_s, s.color, ds);
    }
    if (c.dots)
      for (size_t i = 0; i < s.x.size(); ++i)
        if (std::isfinite(s.y[i]) && !(y.log && s.y[i] <= 0))
          o += fmt::format(
              R"(<circle class="dot" data-series="{}"{} cx="{:.1f}" cy="{:.1f}" r="3" fill="{}"><title>{} at step {}: {}</title></circle>)",
              s.key, run_attr, x.map(s.x[i]), y.map(s.y[i]), s.color, escape_html(s.label), num(s.x[i]), num4(s.y[i]));
  }
  o += "</svg><div class=\"legend\">";
  for (const auto& s : c.series) {
    if (std::none_of(s.y.begin(), s.y.end(), [](double v) { return std::isfinite(v); })) continue;
    double last = std::numeric_limits<double>::quiet_NaN();  // the last finite value, for people
    for (double v : s.y)
      if (std::isfinite(v)) last = v;
    o += fmt::format(R"(<span class="key"{}><i style="background:{}"></i>{} <b title="{}">{}</b></span>)",
                     s.run.empty() ? "" : fmt::format(" data-run=\"{}\"", escape_html(s.run)), s.color,
                     escape_html(s.label), escape_html(s.last_repr), num4(last));
  }
  o += "</div></figure>\n";
  return o;
}

std::string render(const ScatterChart& c) {
  double x_lo = std::numeric_limits<double>::infinity(), x_hi = -x_lo, y_lo = x_lo, y_hi = -x_lo;
  for (const auto& p : c.points) {
    if (!std::isfinite(p.y)) continue;
    x_lo = std::min(x_lo, p.x), x_hi = std::max(x_hi, p.x);
    y_lo = std::min(y_lo, p.y), y_hi = std::max(y_hi, p.y);
  }
  const bool cat = !c.categories.empty();
  if (cat) x_lo = -0.5, x_hi = double(c.categories.size()) - 0.5;
  const bool log_x = c.log_x && !cat && x_lo > 0;
  const Axis x = make_axis(x_lo, x_hi, log_x, kLeft, kW - kRight, !cat);
  const Axis y = make_axis(y_lo, y_hi, false, kH - kBottom, kTop, true);
  std::string o =
      fmt::format(R"(<figure class="chart scatter" id="{}"><figcaption>{}</figcaption>)", c.id, escape_html(c.title));
  o += fmt::format(R"(<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {} {}" role="img" aria-label="{}">)", kW, kH,
                   escape_html(c.title));
  if (cat) {
    const Axis yy = y;
    o += fmt::format(R"(<rect class="plot-area" x="{}" y="{}" width="{}" height="{}"/>)", kLeft, kTop,
                     kW - kLeft - kRight, kH - kTop - kBottom);
    for (double v : ticks(yy))
      o += fmt::format(R"(<text class="tick" x="{}" y="{:.1f}" text-anchor="end">{}</text>)", kLeft - 4, yy.map(v) + 4,
                       tick_text(v));
    for (size_t i = 0; i < c.categories.size(); ++i)
      o += fmt::format(R"(<text class="tick" x="{:.1f}" y="{}" text-anchor="middle">{}</text>)", x.map(double(i)),
                       kH - kBottom + 16, escape_html(c.categories[i]));
    o += fmt::format(R"(<text class="axis-label" x="{}" y="{}" text-anchor="middle">{}</text>)",
                     (kLeft + kW - kRight) / 2, kH - 6, escape_html(c.x_label));
  } else {
    frame(o, x, y, c.x_label, c.y_label, false);
  }
  size_t n = 0;
  for (const auto& p : c.points) {
    if (!std::isfinite(p.y) || (log_x && p.x <= 0)) continue;
    ++n;
    const std::string dot =
        fmt::format(R"(<circle class="point" cx="{:.1f}" cy="{:.1f}" r="5"><title>{}</title></circle>)", x.map(p.x),
                    y.map(p.y), escape_html(p.label));
    o += p.link.empty() ? dot : fmt::format(R"(<a href="{}">{}</a>)", escape_html(p.link), dot);
  }
  o += fmt::format(R"(</svg><div class="legend" data-points="{}">{} against {}{}</div></figure>)", n,
                   escape_html(c.y_label), escape_html(c.x_label), log_x ? " (log scale)" : "");
  o += "\n";
  return o;
}

}  // namespace covar::report
