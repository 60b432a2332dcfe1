// Previews (`covar data preview`) and trajectory overlays: the end-effector path from forward
// kinematics of the action rows, projected on the image. Also usable for generated-vs-ground-
// truth overlays of sampled clips.
#pragma once

#include <opencv2/core.hpp>

#include <filesystem>
#include <string>
#include <vector>

#include "data/dataset.h"
#include "data/sim.h"

namespace covar::data {

// End-effector path in image coordinates (pixels, for an image of height×width) of actions
// (rows, L). Simulator data (ds.sim_joints > 0): the (x, y) columns of end-effector actions, or
// forward kinematics of joint ones. Other data: action dims 0 and 1 mapped by the dataset's
// min/max onto the image.
std::vector<cv::Point2f> action_path(const float* actions, int rows, int action_dim, const Dataset& ds, int height,
                                     int width);

// Draws a polyline with a dot at each point; the current frame's point ringed.
void draw_path(cv::Mat& rgb, const std::vector<cv::Point2f>& path, const cv::Scalar& colour, int current = -1);

// A contact sheet of up to `tiles` frames of episode k (RGB), each scaled to `tile` pixels high,
// with the whole episode's action path drawn.
// Encodes a BGR image as PNG and writes it with write_file_atomic (core/file_io.h).
void write_png(const std::filesystem::path& path, const cv::Mat& bgr);

cv::Mat preview_sheet(const Dataset& ds, int k, int tiles = 8, int tile = 160);

// Writes FILE.png (the sheet) or FILE.mp4 (every frame with the path, H.264: data/video.h).
void write_preview(const Dataset& ds, int k, const std::string& out);

}  // namespace covar::data
