// A tiny model for whole-model checks: every path of the real model at a size where double-
// precision finite differences over every parameter tensor take a second.
#pragma once

#include "model/covar.h"

namespace covar::testing {

inline ModelConfig tiny_model(const std::string& coupling, const std::string& head) {
  ModelConfig c;
  c.frames = 3;
  c.channels = 3;
  c.height = 4;
  c.width = 4;
  c.patch = 2;
  c.hidden = 16;
  c.depth = 2;
  c.heads = 2;
  c.mlp_ratio = 2.0;
  c.action_steps = 4;
  c.action_dim = 3;
  c.action_hidden = coupling == "self" ? 16 : 12;
  c.action_heads = 2;
  c.coupling = kind_of<Coupling>(coupling, kCouplingNames);
  c.action_head = kind_of<ActionHead>(head, kActionHeadNames);
  c.unet.dims = {8, 12};
  c.unet.kernel = 3;
  c.unet.groups = 4;
  c.resnet_blocks = 1;
  c.text.tokens = 4;
  c.text.width = 8;
  c.text.depth = 1;
  c.text.heads = 2;
  c.text.vocab_size = 10;
  c.freq_dim = 8;
  return c;
}

}  // namespace covar::testing
