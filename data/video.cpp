#include "data/video.h"

#include <fmt/ranges.h>
#include <spdlog/spdlog.h>
#include <opencv2/core/utils/logger.hpp>

#include "core/error.h"

namespace covar::data {

cv::VideoWriter open_mp4(const std::filesystem::path& path, double fps, cv::Size size,
                         const std::vector<std::string>& fourccs, std::string* used) {
  COVAR_ASSERT(!fourccs.empty());
  // OpenCV's own messages about an encoder it cannot find are several lines of backend detail;
  // the one line below says what matters.
  const auto level = cv::utils::logging::setLogLevel(cv::utils::logging::LOG_LEVEL_SILENT);
  cv::VideoWriter vw;
  size_t i = 0;
  for (; i < fourccs.size(); ++i) {
    const std::string& f = fourccs[i];
    COVAR_ASSERT(f.size() == 4);
    if (vw.open(path.string(), cv::CAP_FFMPEG, cv::VideoWriter::fourcc(f[0], f[1], f[2], f[3]), fps, size)) break;
  }
  cv::utils::logging::setLogLevel(level);
  if (used) *used = i < fourccs.size() ? fourccs[i] : "";
  if (i == fourccs.size())
    spdlog::warn(
        "{}: not written: this OpenCV build's FFmpeg backend opens none of the codecs {} (is OpenCV built with "
        "FFmpeg?)",
        path.string(), fmt::join(fourccs, ", "));
  else if (i > 0)
    spdlog::warn(
        "{}: written as '{}': this OpenCV build's FFmpeg backend cannot encode '{}'{} (browsers play only "
        "H.264, so the run report links this clip instead of showing it)",
        path.string(), fourccs[i], fourccs[0], fourccs[0] == "avc1" ? " (H.264; libavcodec without libx264?)" : "");
  return vw;
}

}  // namespace covar::data
