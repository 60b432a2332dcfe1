// MP4 files a browser plays: H.264 through OpenCV's FFmpeg backend (Debian's libavcodec has
// libx264). Sample clips (trainer/evaluate.cpp) and `covar data preview --out FILE.mp4` use it;
// the run report embeds the H.264 ones as <video> (docs/report.md).
#pragma once

#include <opencv2/videoio.hpp>

#include <filesystem>
#include <string>
#include <vector>

namespace covar::data {

// The codecs tried, in order: H.264 ('avc1'), then MPEG-4 part 2 ('mp4v', which browsers do not
// play but every FFmpeg build writes).
inline const std::vector<std::string> kMp4Codecs = {"avc1", "mp4v"};

// Opens path for writing frames (BGR, size) at fps with the first fourcc in `fourccs` that this
// OpenCV build can open. Falling back past the first logs one warning (spdlog) saying which codec
// is used instead and why; none working logs one warning and returns a writer that is not open.
// `used` (optional) receives the fourcc opened, empty when none.
cv::VideoWriter open_mp4(const std::filesystem::path& path, double fps, cv::Size size,
                         const std::vector<std::string>& fourccs = kMp4Codecs, std::string* used = nullptr);

}  // namespace covar::data
