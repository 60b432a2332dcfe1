// CALVIN-style episodes (docs/datasets.md), one split directory:
//   episode_XXXXXXX.npz        one per frame: rgb_static (H, W, 3) uint8, actions (L) float,
//                              rel_actions (L), robot_obs (15) float
//   ep_start_end_ids.npy       (K, 2) int: inclusive [start, end] frame ids of each recording
//   lang_annotations/auto_lang_ann.npy   pickled dict {'language': {'ann': [str], 'task': [str],
//                              'emb': ndarray}, 'info': {'indx': [(start, end)], ...}}
// With annotations, each annotated window is one Episode (instruction = ann, task = task);
// without, each ep_start_end_ids range is one unannotated Episode.
#pragma once

#include <string>
#include <vector>

#include "data/dataset.h"

namespace covar::data {

std::vector<Episode> read_calvin_dir(const std::string& dir, const std::string& action_key, bool load_images);

}  // namespace covar::data
