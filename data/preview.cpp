#include "data/preview.h"

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include <algorithm>
#include <filesystem>

#include "core/error.h"
#include "core/file_io.h"
#include "data/video.h"

namespace covar::data {

std::vector<cv::Point2f> action_path(const float* actions, int rows, int l, const Dataset& ds, int height, int width) {
  std::vector<cv::Point2f> out;
  if (ds.sim_joints > 0) {
    const Sim sim(ds.sim_config());
    std::vector<double> q(sim.joints());
    for (int r = 0; r < rows; ++r) {
      Vec2 e{actions[r * l], actions[r * l + 1]};
      if (!sim.ee_actions()) {
        for (int j = 0; j < sim.joints(); ++j) q[j] = actions[r * l + j];
        e = sim.fk(q);
      }
      const Vec2 p = world_to_pixel(e, height, width);
      out.emplace_back(static_cast<float>(p.x), static_cast<float>(p.y));
    }
    return out;
  }
  const ActionStats& stats = ds.stats;
  if (l < 2 || stats.min.size() < 2) return out;
  auto unit = [&](int d, float v) {
    const double range = std::max(stats.max[d] - stats.min[d], 1e-9);
    return (v - stats.min[d]) / range;
  };
  for (int r = 0; r < rows; ++r)
    out.emplace_back(static_cast<float>(unit(0, actions[r * l]) * width),
                     static_cast<float>((1.0 - unit(1, actions[r * l + 1])) * height));
  return out;
}

void draw_path(cv::Mat& img, const std::vector<cv::Point2f>& path, const cv::Scalar& colour, int current) {
  const int thick = std::max(1, img.rows / 160);
  for (size_t i = 0; i + 1 < path.size(); ++i) cv::line(img, path[i], path[i + 1], colour, thick, cv::LINE_AA);
  for (const cv::Point2f& p : path) cv::circle(img, p, thick, colour, cv::FILLED, cv::LINE_AA);
  if (current >= 0 && current < static_cast<int>(path.size()))
    cv::circle(img, path[current], 3 * thick + 1, {255, 255, 255}, thick, cv::LINE_AA);
}

namespace {

cv::Mat frame_with_path(const Dataset& ds, const Episode& ep, int t, int tile) {
  const cv::Mat src(ep.height, ep.width, CV_8UC3, const_cast<uint8_t*>(ep.frame(t)));
  const int w = std::max(1, tile * ep.width / ep.height);
  cv::Mat big;
  cv::resize(src, big, cv::Size(w, tile), 0, 0, cv::INTER_NEAREST);
  const auto path = action_path(ep.actions.data(), ep.frames, ep.action_dim, ds, tile, w);
  draw_path(big, path, {255, 0, 255}, t);
  return big;
}

const Episode& episode_or_fail(const Dataset& ds, int k) {
  if (k < 0 || k >= static_cast<int>(ds.episodes.size()))
    fail("{}: --episode {} out of range (the dataset has {} episodes)", ds.path, k, ds.episodes.size());
  const Episode& ep = ds.episodes[k];
  if (ep.rgb.empty()) fail("{}: episode {} has no images loaded", ds.path, k);
  return ep;
}

}  // namespace

cv::Mat preview_sheet(const Dataset& ds, int k, int tiles, int tile) {
  const Episode& ep = episode_or_fail(ds, k);
  const int n = std::min(tiles, ep.frames);
  std::vector<cv::Mat> row;
  for (int i = 0; i < n; ++i) {
    const int t = n == 1 ? 0 : static_cast<int>(static_cast<int64_t>(i) * (ep.frames - 1) / (n - 1));
    row.push_back(frame_with_path(ds, ep, t, tile));
  }
  cv::Mat sheet;
  cv::hconcat(row, sheet);
  return sheet;
}

void write_png(const std::filesystem::path& path, const cv::Mat& bgr) {
  std::vector<uint8_t> png;
  if (!cv::imencode(".png", bgr, png)) fail("{}: cannot encode the PNG", path.string());
  write_file_atomic(path, std::string_view(reinterpret_cast<const char*>(png.data()), png.size()));
}

void write_preview(const Dataset& ds, int k, const std::string& out) {
  const std::string ext = std::filesystem::path(out).extension().string();
  if (ext == ".png") {
    cv::Mat bgr;
    cv::cvtColor(preview_sheet(ds, k), bgr, cv::COLOR_RGB2BGR);
    write_png(out, bgr);
    return;
  }
  if (ext != ".mp4") fail("{}: --out must end in .png or .mp4", out);
  const Episode& ep = episode_or_fail(ds, k);
  const int tile = 256;
  cv::Mat first = frame_with_path(ds, ep, 0, tile);
  cv::VideoWriter vw = open_mp4(out, 10.0, first.size());
  if (!vw.isOpened()) fail("{}: cannot open an mp4 writer (OpenCV built without FFmpeg?)", out);
  cv::Mat bgr;
  for (int t = 0; t < ep.frames; ++t) {
    cv::cvtColor(frame_with_path(ds, ep, t, tile), bgr, cv::COLOR_RGB2BGR);
    vw.write(bgr);
  }
  vw.release();
}

}  // namespace covar::data
