// Writers of the formats covar reads (numpy's .npz and pickled .npy, CALVIN's directory layout),
// for the tests' fixtures and the fuzz corpora only: covar itself never writes these formats, so
// they live here, not in data/ (issue 20). Each writes what numpy / CALVIN write, so the readers
// in data/ are tested against the files users have.
#pragma once

#include <string>
#include <utility>
#include <vector>

#include "data/dataset.h"
#include "data/numpy_io.h"

namespace covar::data {

// deflate: ZIP_DEFLATED (np.savez_compressed) instead of ZIP_STORED (np.savez). Local headers
// carry zip64 size extras like numpy's (force_zip64).
Bytes make_zip(const std::vector<std::pair<std::string, Bytes>>& members, bool deflate);
void write_npz(const std::string& path, const std::vector<std::pair<std::string, NpyArray>>& arrays, bool deflate);

// Protocol 3, as numpy's np.save(allow_pickle) writes it.
Bytes pickle(const PyRef& obj);
// np.save(path, np.array(item, dtype=object), allow_pickle=True).
void write_npy_object(const std::string& path, const PyRef& item);

// A CALVIN split directory (data/calvin.h) for test fixtures: episode e's frames get ids first_id + (running index);
// each episode is one recording and (when annotate) one annotation window with its
// instruction and task. deflate chooses np.savez_compressed over np.savez.
void write_calvin_fixture(const std::string& dir, const std::vector<Episode>& episodes, int first_id, bool annotate,
                          bool deflate);

}  // namespace covar::data
