// A precomputed-text-embedding file for the embedded simulator's instructions, for tests of the
// precomputed text path: one (3..6, width) tensor per training and held-out instruction, with
// values that differ between instructions.
#pragma once

#include <cmath>
#include <map>
#include <string>

#include "data/embeddings.h"
#include "data/sim.h"

namespace covar::testing {

inline void write_sim_text_embeddings(const std::string& path, int width) {
  std::map<std::string, data::FloatTensor> emb;
  int k = 0;
  for (const auto& t : data::all_tasks())
    for (const auto* list : {&t.train_instructions, &t.eval_instructions})
      for (const auto& s : *list) {
        data::FloatTensor f;
        const int n = 3 + k % 4;
        f.shape = {n, width};
        for (int i = 0; i < n * width; ++i) f.data.push_back(float(std::sin(0.37 * (k * 31 + i))));
        emb[s] = f;
        ++k;
      }
  data::write_safetensors(path, emb);
}

}  // namespace covar::testing
