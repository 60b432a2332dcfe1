// The CoVAR model (paper §3): a video DiT in Open-Sora's STDiT style, a parallel action DiT, the
// coupling between them (Bridge Attention or an ablation), an action head (1D UNet or ResNet),
// and text conditioning. One class, templated on the scalar so the whole model can be checked
// by finite differences in double; training runs in float.
//
// Tokens: video (B, F, S, P) with S = (H/p)(W/p) patches per frame of P = channels·p·p values;
// actions (B, T, L). The first frame and the first action row are the clean conditions
// (observation v0, joint state a0): they are modulated with the timestep-0 embedding and the
// loss ignores them.
#pragma once

#include <array>
#include <memory>
#include <string>
#include <vector>

#include "core/config.h"
#include "model/attention.h"
#include "model/blocks.h"
#include "model/heads.h"
#include "model/text.h"

namespace covar {

// The coupling between the streams (paper §3.2 and its ablations, docs/training.md) and the
// action head; kinds read once (ConfigNode::read_kind), in the order of their names.
enum class Coupling { kBridge, kSelf, kCross, kNone };
inline constexpr std::array<const char*, 4> kCouplingNames{"bridge", "self", "cross", "none"};
enum class ActionHead { kUnet, kResnet };
inline constexpr std::array<const char*, 2> kActionHeadNames{"unet", "resnet"};
enum class CrossAttnInit { kZero, kXavier };
inline constexpr std::array<const char*, 2> kCrossAttnInitNames{"zero", "xavier"};

struct ModelConfig {
  // video stream
  int frames = 8;    // F
  int channels = 3;  // pixel channels, or latent channels with latent_input
  int height = 32;   // H (pixels or latent grid)
  int width = 32;    // W
  int patch = 4;     // p
  bool latent_input = false;
  int hidden = 128;  // C
  int depth = 4;     // block pairs
  int heads = 4;
  double mlp_ratio = 4.0;
  bool qk_norm = true;
  double rope_theta = 10000.0;
  // action stream
  bool with_action = true;  // false: the video DiT alone (video_pretrain)
  int action_steps = 16;    // T
  int action_dim = 7;       // L
  int action_hidden = 128;  // C_a
  int action_heads = 4;
  Coupling coupling = Coupling::kBridge;
  ActionHead action_head = ActionHead::kUnet;
  UNetConfig unet;
  int resnet_blocks = 2;
  // Spatial-softmax keypoints of the condition frame added to every action token (0 = none):
  // K expected (x, y) image positions from a 3×3 conv of keypoint_hidden maps (model/keypoints.h).
  int keypoints = 0;
  int keypoint_hidden = 32;
  // The keypoint features FiLM-modulated by the pooled instruction (model/keypoints.h): the maps
  // can follow the block the instruction names.
  bool keypoint_film = false;
  // The pooled instruction (mean of the context's valid tokens) projected into the timestep
  // embedding of both streams, as SD3 and Flux add their pooled text vector: every adaLN
  // modulation, the final layers and the UNet's FiLM then see the instruction, not only the
  // cross-attentions. The projections start at zero.
  bool pooled_text = false;
  // Initialisation of every cross-attention's output projection: "zero" (Open-Sora: the text
  // path opens as training finds it) or "xavier" (open from the start).
  CrossAttnInit cross_attn_init = CrossAttnInit::kZero;
  // conditioning
  TextConfig text;
  int freq_dim = 256;  // sinusoidal timestep features

  int tokens_per_frame() const { return (height / patch) * (width / patch); }
  int patch_dim() const { return channels * patch * patch; }
  int video_tokens() const { return frames * tokens_per_frame(); }
  void validate() const;  // throws covar::Error naming the key
};

void read_config(const ConfigNode& node, ModelConfig& cfg);

// One forward pass's inputs (B samples).
template <class T>
struct ModelInput {
  int batch = 0;
  const T* video = nullptr;             // (B, F, S, P): frame 0 clean, others noised
  const T* actions = nullptr;           // (B, T, L): row 0 clean (ignored when !with_action)
  const T* t = nullptr;                 // (B) rectified-flow time in [0, 1]
  const int32_t* text_ids = nullptr;    // (B, Lt)
  const uint8_t* text_mask = nullptr;   // (B, Lt)
  const uint8_t* text_drop = nullptr;   // (B): 1 = null text (CFG)
  const T* text_precomputed = nullptr;  // (B, Lt, Ct) with text.encoder = "precomputed"
  const T* t_action = nullptr;          // (B) the actions' own time; null = t
};

template <class T>
class CovarModel {
 public:
  // allocate = false registers the parameter table only (for counting a paper-size model).
  explicit CovarModel(const ModelConfig& cfg, bool allocate = true);
  ~CovarModel();
  CovarModel(const CovarModel&) = delete;
  CovarModel& operator=(const CovarModel&) = delete;

  const ModelConfig& config() const { return cfg_; }
  ParamArena<T>& arena() { return arena_; }
  const ParamArena<T>& arena() const { return arena_; }
  // Deterministic initialisation (Open-Sora's choices): a function of seed and each name.
  void init_parameters(uint64_t seed);

  // Velocity predictions, filled by forward: video (B, F, S, P), actions (B, T, L).
  void forward(const ModelInput<T>& in);
  const Buf<T>& video_pred() const { return video_pred_; }
  const Buf<T>& action_pred() const { return action_pred_; }
  // Accumulates parameter gradients from the predictions' gradients (dactions may be null).
  void backward(const T* dvideo, const T* dactions);

  struct Impl;

 private:
  ModelConfig cfg_;
  ParamArena<T> arena_;
  std::unique_ptr<Impl> impl_;
  Buf<T> video_pred_, action_pred_;
};

extern template class CovarModel<float>;
extern template class CovarModel<double>;

// The component a parameter belongs to, from its name: "text", "video", "action", "coupling",
// "head", "refine".
std::string component_of(const std::string& name);

}  // namespace covar
