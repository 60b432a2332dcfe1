// The LIBERO reader's own checks (data/libero.cpp) on well-formed HDF5 files of any layout: the
// input chooses groups, attributes, dataset types and dims (chunked and unwritten, so a dims
// claim costs nothing), the file is made in memory with HDF5's core driver and then read. The
// `libero` target mutates file bytes and mostly exercises HDF5's own parser; this one reaches
// covar's checks on every path (HDF5 1.10 hangs on some corrupt files: docs/fuzzing.md).
#include <fuzzer/FuzzedDataProvider.h>
#include <hdf5.h>

#include "data/libero.h"
#include "fuzz.h"
#include "hdf5_free_lists.h"

namespace {

hsize_t pick_dim(FuzzedDataProvider& in) {
  switch (in.ConsumeIntegralInRange(0, 3)) {
    case 0:
      return in.ConsumeIntegralInRange<hsize_t>(0, 4);
    case 1:
      return in.ConsumeIntegralInRange<hsize_t>(0, 64);
    case 2:
      return in.PickValueInArray<hsize_t>(
          {16383, 16384, 16385, hsize_t{1} << 24, hsize_t{1} << 31, (hsize_t{1} << 32) + 16});
    default:
      return in.ConsumeIntegral<uint32_t>();
  }
}

hid_t pick_type(FuzzedDataProvider& in) {
  return in.PickValueInArray<hid_t>({H5T_STD_U8LE, H5T_STD_I8LE, H5T_STD_U16LE, H5T_STD_I32LE, H5T_IEEE_F32LE,
                                     H5T_IEEE_F64LE, H5T_IEEE_F64BE, H5T_STD_I64BE});
}

void put_string_attr(FuzzedDataProvider& in, hid_t obj, const char* name, const std::string& v) {
  hid_t t = H5Tcopy(H5T_C_S1);
  const bool vlen = in.ConsumeBool();
  H5Tset_size(t, vlen ? H5T_VARIABLE : std::max<size_t>(v.size(), 1));
  hsize_t one = in.ConsumeIntegralInRange<hsize_t>(1, 2);
  hid_t sp = in.ConsumeBool() ? H5Screate(H5S_SCALAR) : H5Screate_simple(1, &one, nullptr);
  hid_t a = H5Acreate2(obj, name, t, sp, H5P_DEFAULT, H5P_DEFAULT);
  if (a >= 0) {
    const char* p = v.c_str();
    std::vector<const char*> ps(one, p);
    std::string fixed(std::max<size_t>(v.size(), 1) * one, '\0');
    for (hsize_t k = 0; k < one; ++k) fixed.replace(k * std::max<size_t>(v.size(), 1), v.size(), v);
    H5Awrite(a, t, vlen ? static_cast<const void*>(ps.data()) : fixed.data());
    H5Aclose(a);
  }
  H5Sclose(sp), H5Tclose(t);
}

// A dataset of the input's rank, dims and type: written when small, chunked and unwritten when not.
void put_dataset(FuzzedDataProvider& in, hid_t parent, const char* name) {
  const int rank = in.ConsumeIntegralInRange(0, 5);
  std::vector<hsize_t> dims(rank);
  uint64_t n = 1;
  for (auto& d : dims) {
    d = pick_dim(in);
    n = d && n > (uint64_t{1} << 40) / d ? (uint64_t{1} << 40) : n * d;
  }
  const hid_t type = pick_type(in);
  hid_t sp = rank ? H5Screate_simple(rank, dims.data(), nullptr) : H5Screate(H5S_SCALAR);
  hid_t dcpl = H5Pcreate(H5P_DATASET_CREATE);
  const bool small = n <= 4096;
  if (!small || in.ConsumeBool()) {
    std::vector<hsize_t> chunk(rank, 1);
    for (int i = 0; i < rank; ++i) chunk[i] = std::max<hsize_t>(1, std::min<hsize_t>(dims[i], 16));
    if (rank) H5Pset_chunk(dcpl, rank, chunk.data());
  }
  hid_t ds = H5Dcreate2(parent, name, type, sp, H5P_DEFAULT, dcpl, H5P_DEFAULT);
  if (ds >= 0 && small && n) {
    std::vector<uint8_t> bytes(n * 8);
    for (auto& b : bytes) b = in.ConsumeIntegral<uint8_t>();
    H5Dwrite(ds, H5T_NATIVE_UINT8, H5S_ALL, H5S_ALL, H5P_DEFAULT, bytes.data());
  }
  if (ds >= 0) H5Dclose(ds);
  H5Pclose(dcpl), H5Sclose(sp);
}

std::vector<uint8_t> make_image(FuzzedDataProvider& in) {
  hid_t fapl = H5Pcreate(H5P_FILE_ACCESS);
  H5Pset_fapl_core(fapl, 1 << 16, false);
  hid_t f = H5Fcreate("fuzz_layout.hdf5", H5F_ACC_TRUNC, H5P_DEFAULT, fapl);
  H5Pclose(fapl);
  std::vector<uint8_t> image;
  if (f < 0) return image;
  if (in.ConsumeIntegralInRange(0, 15) != 0) {
    hid_t data = H5Gcreate2(f, "data", H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
    if (in.ConsumeIntegralInRange(0, 7) != 0)
      put_string_attr(
          in, data, "problem_info",
          in.ConsumeBool() ? R"({"language_instruction": "open the drawer"})" : in.ConsumeRandomLengthString(64));
    if (in.ConsumeBool())
      put_string_attr(in, data, "env_args",
                      in.ConsumeBool() ? R"({"env_kwargs": {"joints": 3, "task_group": "drawer"}})"
                                       : in.ConsumeRandomLengthString(64));
    const int demos = in.ConsumeIntegralInRange(0, 3);
    for (int k = 0; k < demos; ++k) {
      const std::string name = in.ConsumeBool() ? "demo_" + std::to_string(k) : in.ConsumeRandomLengthString(12);
      hid_t g = H5Gcreate2(data, name.c_str(), H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
      if (g < 0) continue;
      if (in.ConsumeBool()) put_string_attr(in, g, "language_instruction", in.ConsumeRandomLengthString(16));
      if (in.ConsumeIntegralInRange(0, 7) != 0) put_dataset(in, g, "actions");
      if (in.ConsumeBool()) put_dataset(in, g, "states");
      if (in.ConsumeIntegralInRange(0, 7) != 0) {
        hid_t obs = H5Gcreate2(g, "obs", H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
        if (in.ConsumeIntegralInRange(0, 7) != 0) put_dataset(in, obs, "agentview_rgb");
        H5Gclose(obs);
      }
      H5Gclose(g);
    }
    H5Gclose(data);
  }
  H5Fflush(f, H5F_SCOPE_GLOBAL);
  const ssize_t size = H5Fget_file_image(f, nullptr, 0);
  if (size > 0) {
    image.resize(static_cast<size_t>(size));
    H5Fget_file_image(f, image.data(), image.size());
  }
  H5Fclose(f);
  return image;
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace covar;
  data::silence_hdf5_errors();
  fuzz::keep_hdf5_free_lists();
  FuzzedDataProvider in(data, size);
  const bool images = in.ConsumeBool();
  const std::vector<uint8_t> image = make_image(in);
  if (image.empty()) return 0;
  fuzz::expect_covar_error_or_success([&] { data::read_libero_image(image, "fuzz_layout_demo.hdf5", images); });
  if (H5Fget_obj_count(H5F_OBJ_ALL, H5F_OBJ_ALL) != 0) __builtin_trap();  // a handle left open
  return 0;
}
