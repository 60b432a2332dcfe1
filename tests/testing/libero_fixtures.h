// Hand-made LIBERO HDF5 files for the tests and the fuzz corpora (covar only reads this format;
// data/libero.h writes the well-formed ones): the `problem_info` attribute, and a demo whose
// image dataset claims any dimensions without storing them.
#pragma once

#include <hdf5.h>

#include <string>
#include <vector>

namespace covar::data {

// LIBERO's `problem_info` attribute (a JSON string) on an HDF5 group.
inline void write_problem_info(hid_t group,
                               const std::string& json = R"({"language_instruction": "open the drawer"})") {
  hid_t t = H5Tcopy(H5T_C_S1);
  H5Tset_size(t, json.size());
  hid_t sp = H5Screate(H5S_SCALAR);
  hid_t a = H5Acreate2(group, "problem_info", t, sp, H5P_DEFAULT, H5P_DEFAULT);
  H5Awrite(a, t, json.c_str());
  H5Aclose(a);
  H5Sclose(sp);
  H5Tclose(t);
}

// A LIBERO file with one demo of dims[0] frames whose agentview_rgb has the given dims. The image
// dataset is chunked and never written, so the file stays small whatever dims claim. False when
// HDF5 would not create the crafted dataset.
inline bool write_libero_with_image_dims(const std::string& path, const std::vector<hsize_t>& dims) {
  hid_t f = H5Fcreate(path.c_str(), H5F_ACC_TRUNC, H5P_DEFAULT, H5P_DEFAULT);
  hid_t data = H5Gcreate2(f, "data", H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
  write_problem_info(data);
  hid_t g = H5Gcreate2(data, "demo_0", H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
  hid_t obs = H5Gcreate2(g, "obs", H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
  {
    hsize_t d[2] = {dims[0], 4};
    hid_t sp = H5Screate_simple(2, d, nullptr);
    std::vector<double> a(dims[0] * 4, 0.5);
    hid_t ds = H5Dcreate2(g, "actions", H5T_IEEE_F64LE, sp, H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
    H5Dwrite(ds, H5T_NATIVE_DOUBLE, H5S_ALL, H5S_ALL, H5P_DEFAULT, a.data());
    H5Dclose(ds);
    H5Sclose(sp);
  }
  bool made = false;
  {
    hid_t sp = H5Screate_simple(static_cast<int>(dims.size()), dims.data(), nullptr);
    hid_t dcpl = H5Pcreate(H5P_DATASET_CREATE);
    const hsize_t chunk[4] = {1, 16, 16, 3};
    H5Pset_chunk(dcpl, 4, chunk);
    hid_t ds = H5Dcreate2(obs, "agentview_rgb", H5T_STD_U8LE, sp, H5P_DEFAULT, dcpl, H5P_DEFAULT);
    made = ds >= 0;
    H5Dclose(ds);
    H5Pclose(dcpl);
    H5Sclose(sp);
  }
  H5Gclose(obs);
  H5Gclose(g);
  H5Gclose(data);
  H5Fclose(f);
  return made;
}

}  // namespace covar::data
