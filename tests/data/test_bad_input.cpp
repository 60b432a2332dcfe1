// The bad-input table (issue 4 acceptance): every malformed input stops with ONE line that names
// the file and the key; through the binary, a non-zero exit.
#include <gtest/gtest.h>
#include <hdf5.h>
#include <sys/wait.h>

#include <filesystem>
#include <fstream>
#include <functional>

#include "core/error.h"
#include "data/calvin.h"
#include "data/dataset.h"
#include "data/generate.h"
#include "data/libero.h"
#include "data/numpy_io.h"
#include "fixtures.h"
#include "testing/fixture_writers.h"

namespace covar::data {
namespace {

namespace fs = std::filesystem;
using testing_util::TempDir;

struct H5Spec {
  bool actions = true, actions_int = false, rgb_rank3 = false, extra_frame = false, demos = true, problem_info = true;
};

// A LIBERO-layout file with one demo of 5 frames (8×8), malformed as asked.
void write_h5(const std::string& path, const H5Spec& s) {
  silence_hdf5_errors();
  hid_t f = H5Fcreate(path.c_str(), H5F_ACC_TRUNC, H5P_DEFAULT, H5P_DEFAULT);
  hid_t data = H5Gcreate2(f, "data", H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
  if (s.problem_info) testing_util::write_problem_info(data);
  if (s.demos) {
    hid_t g = H5Gcreate2(data, "demo_0", H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
    hid_t obs = H5Gcreate2(g, "obs", H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
    if (s.actions) {
      hsize_t d[2] = {5, 4};
      hid_t sp = H5Screate_simple(2, d, nullptr);
      std::vector<double> a(20, 0.5);
      std::vector<int32_t> ai(20, 1);
      hid_t ds = H5Dcreate2(g, "actions", s.actions_int ? H5T_STD_I32LE : H5T_IEEE_F64LE, sp, H5P_DEFAULT, H5P_DEFAULT,
                            H5P_DEFAULT);
      if (s.actions_int)
        H5Dwrite(ds, H5T_NATIVE_INT32, H5S_ALL, H5S_ALL, H5P_DEFAULT, ai.data());
      else
        H5Dwrite(ds, H5T_NATIVE_DOUBLE, H5S_ALL, H5S_ALL, H5P_DEFAULT, a.data());
      H5Dclose(ds);
      H5Sclose(sp);
    }
    hsize_t d[4] = {s.extra_frame ? 6u : 5u, 8, 8, 3};
    hid_t sp = H5Screate_simple(s.rgb_rank3 ? 3 : 4, d, nullptr);
    std::vector<uint8_t> img(6 * 8 * 8 * 3, 100);
    hid_t ds = H5Dcreate2(obs, "agentview_rgb", H5T_STD_U8LE, sp, H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
    H5Dwrite(ds, H5T_NATIVE_UINT8, H5S_ALL, H5S_ALL, H5P_DEFAULT, img.data());
    H5Dclose(ds);
    H5Sclose(sp);
    H5Gclose(obs);
    H5Gclose(g);
  }
  H5Gclose(data);
  H5Fclose(f);
}

void write_text(const std::string& path, const std::string& text) {
  std::ofstream(path) << text;
}

// A one-task simulator dataset in d/g whose manifest.json `edit` then changes; returns d/g.
std::string generated_with_manifest(const TempDir& d, const std::function<void(nlohmann::json&)>& edit) {
  GenerateOptions o = testing_util::small_options(d / "g");
  o.tasks = {"open_drawer"};
  o.episodes = 1;
  generate_dataset(o);
  std::ifstream in(d / "g/manifest.json");
  nlohmann::json m = nlohmann::json::parse(in);
  edit(m);
  write_text(d / "g/manifest.json", m.dump());
  return d / "g";
}

struct Case {
  std::string name;
  std::function<std::string(const TempDir&)> make;  // builds the input, returns the path to open
  std::vector<std::string> expect;                  // substrings of the one-line message
};

std::vector<Case> cases() {
  auto calvin = [](const TempDir& d, const std::string& name) {
    const Episode ep = testing_util::tiny_calvin_episode();
    write_calvin_fixture(d / name, {ep}, 10, true, true);
    return d / name;
  };
  return {
      {"missing file", [](const TempDir& d) { return d / "nope.hdf5"; }, {"nope.hdf5", "no such file"}},
      {"missing key",
       [](const TempDir& d) {
         H5Spec s;
         s.actions = false;
         write_h5(d / "f.hdf5", s);
         return d / "f.hdf5";
       },
       {"f.hdf5", "key 'data/demo_0/actions'", "missing"}},
      {"wrong dtype",
       [](const TempDir& d) {
         H5Spec s;
         s.actions_int = true;
         write_h5(d / "f.hdf5", s);
         return d / "f.hdf5";
       },
       {"f.hdf5", "key 'data/demo_0/actions'", "expected a float dataset, got integer32"}},
      {"wrong shape",
       [](const TempDir& d) {
         H5Spec s;
         s.rgb_rank3 = true;
         write_h5(d / "f.hdf5", s);
         return d / "f.hdf5";
       },
       {"f.hdf5", "key 'data/demo_0/obs/agentview_rgb'", "expected shape (N, H, W, 3), got (5, 8, 8)"}},
      {"truncated HDF5",
       [](const TempDir& d) {
         GenerateOptions o = testing_util::small_options(d / "g");
         o.tasks = {"turn_on_light"};
         o.episodes = 1;
         generate_dataset(o);
         const std::string f = d / "g/turn_on_light_demo.hdf5";
         fs::resize_file(f, fs::file_size(f) / 3);
         return f;
       },
       {"turn_on_light_demo.hdf5", "key '"}},
      {"empty dataset",
       [](const TempDir& d) {
         H5Spec s;
         s.demos = false;
         write_h5(d / "f.hdf5", s);
         return d / "f.hdf5";
       },
       {"f.hdf5", "key 'data'", "empty dataset"}},
      {"frame/action count mismatch",
       [](const TempDir& d) {
         H5Spec s;
         s.extra_frame = true;
         write_h5(d / "f.hdf5", s);
         return d / "f.hdf5";
       },
       {"f.hdf5", "key 'data/demo_0/obs/agentview_rgb'", "frame/action count mismatch: 6 frames, 5 actions"}},
      {"missing problem_info",
       [](const TempDir& d) {
         H5Spec s;
         s.problem_info = false;
         write_h5(d / "f.hdf5", s);
         return d / "f.hdf5";
       },
       {"f.hdf5", "key 'data.attrs[problem_info]'", "missing attribute"}},
      {"unknown task",
       [](const TempDir& d) {
         return generated_with_manifest(d, [](nlohmann::json& m) { m["tasks"][0]["name"] = "open_drawr"; });
       },
       {"manifest.json", "key 'tasks[0].name'", "unknown task 'open_drawr'"}},
      {"bad manifest (sim.scenes)",
       [](const TempDir& d) {
         return generated_with_manifest(d, [](nlohmann::json& m) { m["sim"]["scenes"] = "mixed"; });
       },
       {"manifest.json", "key 'sim.scenes'", "\"shared\" or \"per_task\""}},
      {"bad manifest (not JSON)",
       [](const TempDir& d) {
         fs::create_directories(d / "m");
         write_text(d / "m/manifest.json", "{\"format_version\": 1, \"tasks\": [");
         return d / "m";
       },
       {"manifest.json", "key '/'", "not valid JSON"}},
      {"bad manifest (version)",
       [](const TempDir& d) {
         fs::create_directories(d / "m");
         write_text(d / "m/manifest.json", R"({"format_version": 7, "tasks": []})");
         return d / "m";
       },
       {"manifest.json", "key 'format_version'", "version 7 is not supported"}},
      {"bad pickle",
       [&](const TempDir& d) {
         const std::string dir = calvin(d, "c");
         NpyArray a;
         a.descr = "|O";
         a.data = {0x80, 0x03, '}', 0xff, '.'};
         write_file(dir + "/lang_annotations/auto_lang_ann.npy", make_npy(a));
         return dir;
       },
       {"auto_lang_ann.npy", "bad pickle", "unsupported pickle opcode 0xff"}},
      {"pickle missing key",
       [&](const TempDir& d) {
         const std::string dir = calvin(d, "c");
         write_npy_object(
             dir + "/lang_annotations/auto_lang_ann.npy",
             py_dict({{py_str("language"), py_dict({{py_str("ann"), py_list({})}})}, {py_str("info"), py_dict({})}}));
         return dir;
       },
       {"auto_lang_ann.npy", "key 'language.task'", "missing"}},
      {"npz missing key",
       [&](const TempDir& d) {
         const std::string dir = calvin(d, "c");
         write_npz(dir + "/episode_0000011.npz",
                   {{"actions", parse_npy(make_npy([] {
                                            NpyArray a;
                                            a.descr = "<f8";
                                            a.shape = {7};
                                            a.data.assign(56, 0);
                                            return a;
                                          }()),
                                          "x")}},
                   false);
         return dir;
       },
       {"episode_0000011.npz", "key 'rgb_static'", "missing"}},
      {"npz wrong dtype",
       [&](const TempDir& d) {
         const std::string dir = calvin(d, "c");
         auto m = read_npz(dir + "/episode_0000012.npz");
         m["rgb_static"].descr = "<f4";
         m["rgb_static"].data.resize(4 * 4 * 3 * 4);
         std::vector<std::pair<std::string, NpyArray>> v(m.begin(), m.end());
         write_npz(dir + "/episode_0000012.npz", v, true);
         return dir;
       },
       {"episode_0000012.npz", "key 'rgb_static'", "expected uint8, got dtype '<f4'"}},
      {"npz truncated",
       [&](const TempDir& d) {
         const std::string dir = calvin(d, "c");
         fs::resize_file(dir + "/episode_0000010.npz", 100);
         return dir;
       },
       {"episode_0000010.npz", "key '/'", "not a zip archive"}},
      {"calvin frame file missing",
       [&](const TempDir& d) {
         const std::string dir = calvin(d, "c");
         fs::remove(dir + "/episode_0000011.npz");
         return dir;
       },
       {"episode_0000011.npz", "no such file"}},
      {"ep_start_end_ids wrong shape",
       [&](const TempDir& d) {
         const std::string dir = calvin(d, "c");
         NpyArray a;
         a.descr = "<i8";
         a.shape = {3};
         a.data.assign(24, 0);
         write_file(dir + "/ep_start_end_ids.npy", make_npy(a));
         return dir;
       },
       {"ep_start_end_ids.npy", "key 'ep_start_end_ids'", "expected shape (K, 2), got (3,)"}},
  };
}

TEST(BadInput, EveryCaseIsOneLineNamingFileAndKey) {
  const auto table = cases();
  ASSERT_GE(table.size(), 10u);
  int index = 0;
  for (const Case& c : table) {
    TempDir dir("bad_" + std::to_string(index++));
    const std::string path = c.make(dir);
    try {
      open_dataset(path);
      ADD_FAILURE() << c.name << ": no error";
    } catch (const Error& e) {
      const std::string msg = e.what();
      std::printf("  %-30s %s\n", c.name.c_str(), msg.c_str());
      EXPECT_EQ(msg.find('\n'), std::string::npos) << c.name << ": " << msg;
      for (const std::string& s : c.expect) EXPECT_NE(msg.find(s), std::string::npos) << c.name << ": " << msg;
    }
  }
}

#ifdef COVAR_BINARY
// Runs `covar data inspect PATH`, returns (exit code, stderr).
std::pair<int, std::string> run_inspect(const std::string& path, const TempDir& dir) {
  const std::string err = dir / "stderr.txt";
  const std::string cmd = std::string(COVAR_BINARY) + " data inspect '" + path + "' >/dev/null 2>'" + err + "'";
  const int status = std::system(cmd.c_str());
  std::ifstream in(err);
  std::string text((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  return {WIFEXITED(status) ? WEXITSTATUS(status) : -1, text};
}

TEST(BadInput, BinaryExitsNonZeroWithOneLine) {
  if (!fs::exists(COVAR_BINARY)) GTEST_SKIP() << "covar binary not built";
  const auto table = cases();
  for (size_t k : {size_t{2}, size_t{4}, size_t{9}, size_t{11}}) {  // dtype, truncated, manifest, pickle
    TempDir dir("bin_" + std::to_string(k));
    const auto [code, err] = run_inspect(table[k].make(dir), dir);
    EXPECT_NE(code, 0) << table[k].name;
    EXPECT_EQ(std::count(err.begin(), err.end(), '\n'), 1) << table[k].name << ": " << err;
    for (const std::string& s : table[k].expect) EXPECT_NE(err.find(s), std::string::npos) << err;
  }
  TempDir ok("bin_ok");
  GenerateOptions o = testing_util::small_options(ok / "g");
  o.tasks = {"open_drawer"};
  o.episodes = 1;
  generate_dataset(o);
  EXPECT_EQ(run_inspect(ok / "g", ok).first, 0);
}
#endif

}  // namespace
}  // namespace covar::data
