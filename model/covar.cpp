#include "model/covar.h"

#include <array>
#include <cmath>
#include <numbers>

#include "core/error.h"
#include "core/rng.h"
#include "model/init.h"
#include "model/keypoints.h"

namespace covar {

// ---- config -----------------------------------------------------------------------------------

void ModelConfig::validate() const {
  auto need = [](bool ok, const char* key, const std::string& why) {
    if (!ok) fail("model config: key '{}': {}", key, why);
  };
  need(height % patch == 0 && width % patch == 0, "model.patch",
       fmt::format("{} does not divide the {}x{} grid", patch, height, width));
  need(hidden % heads == 0, "model.heads", fmt::format("{} does not divide hidden {}", heads, hidden));
  need((hidden / heads) % 2 == 0, "model.heads", "head width must be even (rotary pairs)");
  need(action_hidden % action_heads == 0, "model.action_heads",
       fmt::format("{} does not divide action_hidden {}", action_heads, action_hidden));
  need(hidden % action_heads == 0 || coupling != Coupling::kCross, "model.action_heads",
       "must divide hidden for coupling = cross");
  need(coupling != Coupling::kSelf || action_hidden == hidden, "model.coupling",
       "'self' shares one Q/K/V, so action_hidden must equal hidden");
  need(text.width % text.heads == 0, "model.text.heads", "must divide model.text.width");
  need(frames >= 2, "model.frames", "needs the condition frame and at least one generated frame");
  need(action_steps >= 2, "model.action_steps", "needs a0 and at least one generated step");
  if (with_action && action_head == ActionHead::kUnet) {
    const int halvings = int(unet.dims.size()) - 1;
    need(action_steps % (1 << halvings) == 0, "model.unet.dims",
         fmt::format("{} levels need action_steps divisible by {}", unet.dims.size(), 1 << halvings));
    for (int d : unet.dims)
      need(d % std::min(unet.groups, d) == 0, "model.unet.groups", "must divide every UNet width");
  }
}

void read_config(const ConfigNode& n, ModelConfig& c) {
  n.read_in_range("frames", c.frames, 2, 4096);
  n.read_in_range("channels", c.channels, 1, 64);
  n.read_in_range("height", c.height, 1, 8192);
  n.read_in_range("width", c.width, 1, 8192);
  n.read_in_range("patch", c.patch, 1, 64);
  n.read("latent_input", c.latent_input);
  n.read_in_range("hidden", c.hidden, 2, 16384);
  n.read_in_range("depth", c.depth, 1, 256);
  n.read_in_range("heads", c.heads, 1, 256);
  n.read_in_range("mlp_ratio", c.mlp_ratio, 0.25, 16.0);
  n.read("qk_norm", c.qk_norm);
  n.read_in_range("rope_theta", c.rope_theta, 1.0, 1e9);
  n.read("with_action", c.with_action);
  n.read_in_range("action_steps", c.action_steps, 2, 4096);
  n.read_in_range("action_dim", c.action_dim, 1, 256);
  n.read_in_range("action_hidden", c.action_hidden, 2, 16384);
  n.read_in_range("action_heads", c.action_heads, 1, 256);
  n.read_kind("coupling", c.coupling, kCouplingNames);
  n.read_kind("action_head", c.action_head, kActionHeadNames);
  n.read_in_range("resnet_blocks", c.resnet_blocks, 1, 64);
  n.read_in_range("keypoints", c.keypoints, 0, 1024);
  n.read_in_range("keypoint_hidden", c.keypoint_hidden, 1, 4096);
  n.read("keypoint_film", c.keypoint_film);
  n.read("pooled_text", c.pooled_text);
  n.read_kind("cross_attn_init", c.cross_attn_init, kCrossAttnInitNames);
  if (c.keypoint_film && c.keypoints == 0) n.fail("keypoint_film", "needs model.keypoints > 0");
  n.read_in_range("freq_dim", c.freq_dim, 2, 4096);
  const ConfigNode u = n.child("unet");
  u.read("dims", c.unet.dims);
  u.read_in_range("kernel", c.unet.kernel, 1, 15);
  u.read_in_range("groups", c.unet.groups, 1, 256);
  u.check_unknown();
  if (c.unet.dims.empty()) u.fail("dims", "needs at least one level");
  const ConfigNode t = n.child("text");
  t.read_kind("encoder", c.text.encoder, kTextSourceNames);
  t.read_in_range("tokens", c.text.tokens, 1, 4096);
  t.read_in_range("width", c.text.width, 2, 16384);
  t.read_in_range("depth", c.text.depth, 0, 64);
  t.read_in_range("heads", c.text.heads, 1, 256);
  t.read_in_range("vocab_size", c.text.vocab_size, 3, 1 << 20);
  t.read_in_range("mlp_ratio", c.text.mlp_ratio, 0.25, 16.0);
  t.read_in_range("embedding_std", c.text.embedding_std, 0.0, 100.0);
  t.read_in_range("input_width", c.text.input_width, 0, 1 << 16);
  t.check_unknown();
  n.check_unknown();
  c.validate();
}

std::string component_of(const std::string& name) {
  auto starts = [&](const char* p) { return name.rfind(p, 0) == 0; };
  if (starts("text.")) return "text";
  if (starts("video.")) return "video";
  if (starts("bridge.")) return "coupling";
  if (starts("head.")) return "head";
  if (starts("refine.")) return "refine";
  return "action";
}

// ---- implementation ---------------------------------------------------------------------------

namespace {

template <class Dst, class T>
void add_into(Dst&& dst, const T* src, int64_t n) {
  for (int64_t i = 0; i < n; ++i) dst[i] += src[i];
}

// Fixed 2D sin-cos position embedding (S, C) over the patch grid (not a parameter).
template <class T>
Buf<T> spatial_pos_embed(int gh, int gw, int C) {
  Buf<T> pe(int64_t(gh) * gw * C, T(0));
  const int quarter = C / 4;
  for (int y = 0; y < gh; ++y)
    for (int x = 0; x < gw; ++x) {
      T* row = pe.data() + (int64_t(y) * gw + x) * C;
      for (int k = 0; k < quarter; ++k) {
        const double f = std::pow(10000.0, -double(k) / quarter);
        row[k] = T(std::sin(y * f));
        row[quarter + k] = T(std::cos(y * f));
        row[2 * quarter + k] = T(std::sin(x * f));
        row[3 * quarter + k] = T(std::cos(x * f));
      }
    }
  return pe;
}

}  // namespace

template <class T>
struct CovarModel<T>::Impl {
  // One video block: spatial and temporal self-attention (sharing the msa modulation),
  // cross-attention to text, MLP.
  struct VideoBlock {
    ModTable<T> table;
    ModulatedNorm<T> n_spatial, n_temporal, n_mlp;
    SelfAttention<T> attn_spatial, attn_temporal;
    CrossAttention<T> cross_attn;
    Mlp<T> mlp;
    Buf<T> y_spatial, y_temporal, x_cross, y_cross, y_mlp;
  };
  struct ActionBlock {
    ModTable<T> table;
    ModulatedNorm<T> n_attn, n_mlp;
    SelfAttention<T> attn;  // coupling "none" only
    CrossAttention<T> cross_attn;
    Mlp<T> mlp;
    Buf<T> y_attn, x_cross, y_cross, y_mlp;
  };
  struct CouplingBlock {
    ModulatedNorm<T> n_video;                                // video-side input, modulated by the video block's msa
    JointAttention<T> joint;                                 // bridge
    SelfAttention<T> shared;                                 // self
    CrossAttention<T> video_from_action, action_from_video;  // cross
    int gate_video = -1;  // (C), zero at init: the pretrained video path is unchanged
    Buf<T> yv, ya, cat_in, cat_out;
  };

  const ModelConfig& cfg;
  ParamArena<T>& arena;
  TextEncoder<T> text;
  // video
  Linear<T> x_embedder;
  Buf<T> pos_embed;
  TimestepEmbedder<T> t_embedder;
  Linear<T> t_block;
  std::vector<VideoBlock> vblocks;
  ModTable<T> v_final_table;
  ModulatedNorm<T> v_final_norm;
  Linear<T> v_final_linear;
  // action
  Linear<T> a_fc1, a_fc2, image_embedder;
  Keypoints<T> keypoints;   // cfg.keypoints > 0
  Linear<T> kp_proj;        // (2K) -> C_a, added to every action token of the sample
  Buf<T> kp_frame, kp_emb;  // (B, C, H, W) frame 0; (B, C_a)
  Buf<T> head_cond;         // (B, C_a) the UNet's FiLM condition with keypoints
  // keypoint_film or pooled_text: the instruction, the mean of the context's valid tokens
  Buf<T> pooled;                  // (B, Ct)
  std::vector<int> pooled_n;      // (B) how many valid tokens each mean is over (at least 1)
  Linear<T> pool_v, pool_a;       // pooled_text: Ct -> C, Ct -> C_a into the timestep embeddings
  Buf<T> pool_v_out, pool_a_out;  // (B, C), (B, C_a)
  int a_pos = -1;
  TimestepEmbedder<T> a_t_embedder;
  Linear<T> a_t_block;
  std::vector<ActionBlock> ablocks;
  std::vector<CouplingBlock> couplings;
  ModTable<T> a_final_table;
  ModulatedNorm<T> a_final_norm;
  UNet1d<T> unet;
  ResNetHead<T> resnet;

  // activations of the last forward
  int B = 0;
  std::vector<int32_t> v_mod_row, a_mod_row, zero_row, frame_pos;
  Buf<T> tokens_in, xv, t2, temb2, temb2_act, tmod2, tt_final, dtmod2, dtemb2, dtt_final;
  Buf<T> actions_in, a_pre, a_act, xa, atemb2, atemb2_act, atmod2, att_final, datmod2, datemb2, datt_final;
  Buf<T> ctx_a;  // coupling none: [text; image tokens] per sample
  std::vector<uint8_t> mask_a;
  Buf<T> image_tokens;       // (B, S, Ct)
  Buf<T> image_pos_embed;    // (S, Ct) coupling none: fixed 2D sin-cos over the patch grid
  Buf<T> head_in, head_out;  // (B, C_a, T) / (B, L, T) for the UNet; (B·T, ·) for ResNet

  // Scratch comes from the arena's workspace (model/workspace.h): each function below opens a
  // frame and takes what it needs; the frame gives it back when the function returns.
  Workspace& ws() { return arena.workspace(); }

  Impl(const ModelConfig& c, ParamArena<T>& a) : cfg(c), arena(a) {}

  int S() const { return cfg.tokens_per_frame(); }
  int64_t video_rows() const { return int64_t(B) * cfg.frames * S(); }
  int64_t action_rows() const { return int64_t(B) * cfg.action_steps; }
  TokenGroups spatial() const { return {int64_t(B) * cfg.frames, 1, S(), 0, 1, S()}; }
  TokenGroups temporal() const { return {B, S(), int64_t(cfg.frames) * S(), 1, S(), cfg.frames}; }

  void build() {
    const int C = cfg.hidden, Ca = cfg.action_hidden, Ct = cfg.text.width, P = cfg.patch_dim();
    text.init(arena, "text", cfg.text);
    x_embedder.init(arena, "video.x_embedder.proj", P, C);
    pos_embed = spatial_pos_embed<T>(cfg.height / cfg.patch, cfg.width / cfg.patch, C);
    t_embedder.init(arena, "video.t_embedder", C, cfg.freq_dim);
    t_block.init(arena, "video.t_block.1", C, 6 * C);
    if (cfg.pooled_text) pool_v.init(arena, "video.text_pool", Ct, C);
    vblocks.resize(cfg.depth);
    for (int i = 0; i < cfg.depth; ++i) {
      auto& b = vblocks[i];
      const std::string p = "video.blocks." + std::to_string(i);
      b.table.init(arena, p + ".scale_shift_table", 6, C);
      b.n_spatial.init(arena, C);
      b.n_temporal.init(arena, C);
      b.n_mlp.init(arena, C);
      b.attn_spatial.init(arena, p + ".attn_spatial", C, cfg.heads, cfg.qk_norm);
      b.attn_temporal.init(arena, p + ".attn_temporal", C, cfg.heads, cfg.qk_norm);
      b.cross_attn.init(arena, p + ".cross_attn", C, Ct, cfg.heads);
      b.mlp.init(arena, p + ".mlp", C, int(C * cfg.mlp_ratio), C);
    }
    v_final_table.init(arena, "video.final_layer.scale_shift_table", 2, C);
    v_final_norm.init(arena, C);
    v_final_linear.init(arena, "video.final_layer.linear", C, P);
    if (!cfg.with_action) return;

    a_fc1.init(arena, "action.encoder.fc1", cfg.action_dim, Ca);
    a_fc2.init(arena, "action.encoder.fc2", Ca, Ca);
    a_pos = arena.add("action.pos_embed", {cfg.action_steps, Ca});
    if (cfg.keypoints > 0) {
      keypoints.init(arena, "action.keypoints", cfg.channels, cfg.height, cfg.width, cfg.keypoint_hidden, cfg.keypoints,
                     cfg.keypoint_film ? Ct : 0);
      kp_proj.init(arena, "action.keypoints.proj", keypoints.out_dim(), Ca);
    }
    a_t_embedder.init(arena, "action.t_embedder", Ca, cfg.freq_dim);
    a_t_block.init(arena, "action.t_block.1", Ca, 6 * Ca);
    if (cfg.pooled_text) pool_a.init(arena, "action.text_pool", Ct, Ca);
    if (cfg.coupling == Coupling::kNone) {
      image_embedder.init(arena, "action.image_embedder", P, Ct);
      // Without position information the cross-attention over the image tokens would be
      // permutation-invariant over patches and could not locate anything. The same fixed 2D
      // sin-cos grid the video stream adds to its patch tokens, at the context width: no new
      // parameter (the variant's tensors stay as they were), nothing to learn from few demos.
      image_pos_embed = spatial_pos_embed<T>(cfg.height / cfg.patch, cfg.width / cfg.patch, Ct);
    }
    ablocks.resize(cfg.depth);
    couplings.resize(cfg.coupling == Coupling::kNone ? 0 : cfg.depth);
    for (int i = 0; i < cfg.depth; ++i) {
      auto& b = ablocks[i];
      const std::string p = "action.blocks." + std::to_string(i);
      b.table.init(arena, p + ".scale_shift_table", 6, Ca);
      b.n_attn.init(arena, Ca);
      b.n_mlp.init(arena, Ca);
      if (cfg.coupling == Coupling::kNone) b.attn.init(arena, p + ".attn", Ca, cfg.action_heads, cfg.qk_norm);
      b.cross_attn.init(arena, p + ".cross_attn", Ca, Ct, cfg.action_heads);
      b.mlp.init(arena, p + ".mlp", Ca, int(Ca * cfg.mlp_ratio), Ca);
      if (cfg.coupling == Coupling::kNone) continue;
      auto& c = couplings[i];
      const std::string q = "bridge." + std::to_string(i);
      c.n_video.init(arena, C);
      if (cfg.coupling == Coupling::kBridge)
        c.joint.init(arena, q, "video", "action", C, Ca, cfg.heads, cfg.qk_norm);
      else if (cfg.coupling == Coupling::kSelf)
        c.shared.init(arena, q + ".attn", C, cfg.heads, cfg.qk_norm);
      else {
        c.video_from_action.init(arena, q + ".video_from_action", C, Ca, cfg.heads);
        c.action_from_video.init(arena, q + ".action_from_video", Ca, C, cfg.action_heads);
      }
      c.gate_video = arena.add(q + ".gate_video", {C});
    }
    a_final_table.init(arena, "action.final_layer.scale_shift_table", 2, Ca);
    a_final_norm.init(arena, Ca);
    if (cfg.action_head == ActionHead::kUnet)
      unet.init(arena, "head.unet", Ca, cfg.action_dim, Ca, cfg.unet);
    else
      resnet.init(arena, "head.resnet", Ca, cfg.action_dim, cfg.resnet_blocks);
  }

  // The timestep path: temb2 (2B, C) for [t; 0], tmod2 (2B, 6C) = Linear(SiLU(temb2)).
  // extra (B, C), when given, is added to both rows of each sample (the pooled instruction).
  void timestep_forward(TimestepEmbedder<T>& emb, Linear<T>& blk, const T* t, Buf<T>& temb, Buf<T>& temb_act,
                        Buf<T>& tmod, const T* extra = nullptr) {
    const int C = emb.fc2.out;
    Workspace::Frame f(ws());
    const std::span<T> tt = f.zero_buffer<T>(2 * B);
    std::copy(t, t + B, tt.begin());
    temb.resize(int64_t(2) * B * C);
    emb.forward(tt.data(), temb.data(), 2 * B);
    if (extra)
      for (int64_t r = 0; r < 2 * B; ++r)
        for (int k = 0; k < C; ++k) temb[r * C + k] += extra[(r % B) * C + k];
    temb_act.resize(temb.size());
    silu_forward(temb.data(), temb_act.data(), int64_t(temb.size()));
    tmod.resize(int64_t(2) * B * 6 * C);
    blk.forward(temb_act.data(), tmod.data(), 2 * B);
  }
  void timestep_backward(TimestepEmbedder<T>& emb, Linear<T>& blk, Buf<T>& temb, Buf<T>& temb_act, const Buf<T>& dtmod,
                         Buf<T>& dtemb) {
    Workspace::Frame f(ws());
    const std::span<T> dact = f.zero_buffer<T>(int64_t(temb.size()));
    blk.backward(temb_act.data(), dtmod.data(), dact.data(), 2 * B);
    silu_backward(temb.data(), dact.data(), dtemb.data(), int64_t(temb.size()));
    emb.backward(dtemb.data(), 2 * B);
  }
  // The backward of timestep_forward's `extra` through `proj` (pooled instruction -> C):
  // dtemb (2B, C) complete; both rows of each sample feed the one projection.
  void pooled_backward(const Linear<T>& proj, const Buf<T>& dtemb, std::span<T> dpooled) {
    const int C = proj.out;
    Workspace::Frame f(ws());
    const std::span<T> sum = f.buffer<T>(int64_t(B) * C);
    for (int64_t r = 0; r < B; ++r)
      for (int k = 0; k < C; ++k) sum[r * C + k] = dtemb[r * C + k] + dtemb[(r + B) * C + k];
    proj.backward(pooled.data(), sum.data(), dpooled.data(), B);
  }

  // ---- video block pieces ----
  void video_self_forward(VideoBlock& b, const int32_t* mod_row) {
    const int64_t R = video_rows(), ld = b.table.ld();
    b.n_spatial.forward(xv.data(), R, b.table.part(0), b.table.part(1), ld, mod_row);
    b.y_spatial.resize(R * cfg.hidden);
    b.attn_spatial.forward(b.n_spatial.h.data(), b.y_spatial.data(), R, spatial(), nullptr);
    gated_residual_forward(b.y_spatial.data(), b.table.part(2), ld, mod_row, xv.data(), R, cfg.hidden);
    b.n_temporal.forward(xv.data(), R, b.table.part(0), b.table.part(1), ld, mod_row);
    b.y_temporal.resize(R * cfg.hidden);
    b.attn_temporal.forward(b.n_temporal.h.data(), b.y_temporal.data(), R, temporal(), frame_pos.data());
    gated_residual_forward(b.y_temporal.data(), b.table.part(2), ld, mod_row, xv.data(), R, cfg.hidden);
  }
  void video_self_backward(VideoBlock& b, std::span<T> dx, const int32_t* mod_row) {
    const int64_t R = video_rows(), ld = b.table.ld(), C = cfg.hidden;
    Workspace::Frame f(ws());
    const std::span<T> dy = f.zero_buffer<T>(R * C);
    const std::span<T> dh = f.zero_buffer<T>(R * C);
    gated_residual_backward(b.y_temporal.data(), b.table.part(2), ld, mod_row, dx.data(), dy.data(), b.table.dpart(2),
                            R, C, ws());
    b.attn_temporal.backward(b.n_temporal.h.data(), dy.data(), dh.data(), R, temporal(), frame_pos.data());
    b.n_temporal.backward(dh.data(), dx.data(), b.table.part(1), b.table.dpart(0), b.table.dpart(1), ld, mod_row, R,
                          ws());
    std::fill(dy.begin(), dy.end(), T(0));
    std::fill(dh.begin(), dh.end(), T(0));
    gated_residual_backward(b.y_spatial.data(), b.table.part(2), ld, mod_row, dx.data(), dy.data(), b.table.dpart(2), R,
                            C, ws());
    b.attn_spatial.backward(b.n_spatial.h.data(), dy.data(), dh.data(), R, spatial(), nullptr);
    b.n_spatial.backward(dh.data(), dx.data(), b.table.part(1), b.table.dpart(0), b.table.dpart(1), ld, mod_row, R,
                         ws());
  }
  // ---- the second half of a block, the same in both streams: cross-attention to a context,
  // then the MLP, on the stream x (R, C). The context is the text, or for the action stream
  // without coupling the text and the first frame's tokens (ctx_a).
  struct Context {
    const T* tokens;
    const uint8_t* mask;
    int per_sample;  // context tokens per sample
  };
  Context video_context() const { return {text.out.data(), text.mask.data(), cfg.text.tokens}; }
  Context action_context() const {
    if (cfg.coupling == Coupling::kNone) return {ctx_a.data(), mask_a.data(), cfg.text.tokens + S()};
    return video_context();
  }
  template <class Block>
  void rest_forward(Block& b, Buf<T>& x, int per_sample, const Context& ctx, const int32_t* mod_row) {
    const int64_t R = int64_t(B) * per_sample, ld = b.table.ld(), C = b.table.dim;
    const T* xc = keep_for_backward(arena, x.data(), R * C, b.x_cross);  // x changes next
    b.y_cross.resize(R * C);
    b.cross_attn.forward(xc, R, ctx.tokens, int64_t(B) * ctx.per_sample, TokenGroups::contiguous(B, per_sample),
                         TokenGroups::contiguous(B, ctx.per_sample), ctx.mask, b.y_cross.data());
    add_into(x, b.y_cross.data(), R * C);
    b.n_mlp.forward(x.data(), R, b.table.part(3), b.table.part(4), ld, mod_row);
    b.y_mlp.resize(R * C);
    b.mlp.forward(b.n_mlp.h.data(), b.y_mlp.data(), R);
    gated_residual_forward(b.y_mlp.data(), b.table.part(5), ld, mod_row, x.data(), R, C);
  }
  template <class Block>
  void rest_backward(Block& b, std::span<T> dx, std::span<T> dctx, int per_sample, const Context& ctx,
                     const int32_t* mod_row) {
    const int64_t R = int64_t(B) * per_sample, ld = b.table.ld(), C = b.table.dim;
    Workspace::Frame f(ws());
    const std::span<T> dy = f.zero_buffer<T>(R * C);
    const std::span<T> dh = f.zero_buffer<T>(R * C);
    gated_residual_backward(b.y_mlp.data(), b.table.part(5), ld, mod_row, dx.data(), dy.data(), b.table.dpart(5), R, C,
                            ws());
    b.mlp.backward(b.n_mlp.h.data(), dy.data(), dh.data(), R);
    b.n_mlp.backward(dh.data(), dx.data(), b.table.part(4), b.table.dpart(3), b.table.dpart(4), ld, mod_row, R, ws());
    const std::span<T> dcross = f.buffer<T>(int64_t(dx.size()));
    std::copy(dx.begin(), dx.end(), dcross.begin());
    b.cross_attn.backward(b.x_cross.data(), R, ctx.tokens, int64_t(B) * ctx.per_sample,
                          TokenGroups::contiguous(B, per_sample), TokenGroups::contiguous(B, ctx.per_sample),
                          dcross.data(), dx.data(), dctx.data());
  }

  // ---- coupling: video block i ↔ action block i ----
  void couple_forward(int i) {
    auto& vb = vblocks[i];
    auto& ab = ablocks[i];
    const int64_t Rv = video_rows(), Ra = action_rows(), C = cfg.hidden, Ca = cfg.action_hidden;
    ab.n_attn.forward(xa.data(), Ra, ab.table.part(0), ab.table.part(1), ab.table.ld(), a_mod_row.data());
    ab.y_attn.resize(Ra * Ca);
    if (cfg.coupling == Coupling::kNone) {
      ab.attn.forward(ab.n_attn.h.data(), ab.y_attn.data(), Ra, TokenGroups::contiguous(B, cfg.action_steps), nullptr);
    } else {
      auto& c = couplings[i];
      c.n_video.forward(xv.data(), Rv, vb.table.part(0), vb.table.part(1), vb.table.ld(), v_mod_row.data());
      c.yv.resize(Rv * C);
      const int nv = cfg.video_tokens(), na = cfg.action_steps;
      if (cfg.coupling == Coupling::kBridge) {
        c.joint.forward(c.n_video.h.data(), ab.n_attn.h.data(), B, nv, na, c.yv.data(), ab.y_attn.data());
      } else if (cfg.coupling == Coupling::kSelf) {
        const int64_t n = nv + na;
        c.cat_in.resize(int64_t(B) * n * C);
        c.cat_out.resize(int64_t(B) * n * C);
        for (int b = 0; b < B; ++b) {
          std::copy_n(c.n_video.h.data() + int64_t(b) * nv * C, int64_t(nv) * C, c.cat_in.data() + int64_t(b) * n * C);
          std::copy_n(ab.n_attn.h.data() + int64_t(b) * na * C, int64_t(na) * C,
                      c.cat_in.data() + (int64_t(b) * n + nv) * C);
        }
        c.shared.forward(c.cat_in.data(), c.cat_out.data(), int64_t(B) * n, TokenGroups::contiguous(B, n), nullptr);
        for (int b = 0; b < B; ++b) {
          std::copy_n(c.cat_out.data() + int64_t(b) * n * C, int64_t(nv) * C, c.yv.data() + int64_t(b) * nv * C);
          std::copy_n(c.cat_out.data() + (int64_t(b) * n + nv) * C, int64_t(na) * C,
                      ab.y_attn.data() + int64_t(b) * na * C);
        }
      } else {
        c.video_from_action.forward(c.n_video.h.data(), Rv, ab.n_attn.h.data(), Ra, TokenGroups::contiguous(B, nv),
                                    TokenGroups::contiguous(B, na), nullptr, c.yv.data());
        c.action_from_video.forward(ab.n_attn.h.data(), Ra, c.n_video.h.data(), Rv, TokenGroups::contiguous(B, na),
                                    TokenGroups::contiguous(B, nv), nullptr, ab.y_attn.data());
      }
      gated_residual_forward(c.yv.data(), arena.param(c.gate_video), 0, zero_row.data(), xv.data(), Rv, C);
    }
    gated_residual_forward(ab.y_attn.data(), ab.table.part(2), ab.table.ld(), a_mod_row.data(), xa.data(), Ra, Ca);
  }

  void couple_backward(int i, std::span<T> dxv, std::span<T> dxa) {
    auto& vb = vblocks[i];
    auto& ab = ablocks[i];
    const int64_t Rv = video_rows(), Ra = action_rows(), C = cfg.hidden, Ca = cfg.action_hidden;
    Workspace::Frame f(ws());
    const std::span<T> dya = f.zero_buffer<T>(Ra * Ca);
    const std::span<T> dha = f.zero_buffer<T>(Ra * Ca);
    gated_residual_backward(ab.y_attn.data(), ab.table.part(2), ab.table.ld(), a_mod_row.data(), dxa.data(), dya.data(),
                            ab.table.dpart(2), Ra, Ca, ws());
    if (cfg.coupling == Coupling::kNone) {
      ab.attn.backward(ab.n_attn.h.data(), dya.data(), dha.data(), Ra, TokenGroups::contiguous(B, cfg.action_steps),
                       nullptr);
    } else {
      auto& c = couplings[i];
      const std::span<T> dyv = f.zero_buffer<T>(Rv * C);
      const std::span<T> dhv = f.zero_buffer<T>(Rv * C);
      gated_residual_backward(c.yv.data(), arena.param(c.gate_video), 0, zero_row.data(), dxv.data(), dyv.data(),
                              arena.grad(c.gate_video), Rv, C, ws());
      const int nv = cfg.video_tokens(), na = cfg.action_steps;
      if (cfg.coupling == Coupling::kBridge) {
        c.joint.backward(c.n_video.h.data(), ab.n_attn.h.data(), B, nv, na, dyv.data(), dya.data(), dhv.data(),
                         dha.data());
      } else if (cfg.coupling == Coupling::kSelf) {
        const int64_t n = nv + na;
        const std::span<T> dout = f.buffer<T>(int64_t(B) * n * C);
        const std::span<T> din = f.zero_buffer<T>(int64_t(B) * n * C);
        for (int b = 0; b < B; ++b) {
          std::copy_n(dyv.data() + int64_t(b) * nv * C, int64_t(nv) * C, dout.data() + int64_t(b) * n * C);
          std::copy_n(dya.data() + int64_t(b) * na * C, int64_t(na) * C, dout.data() + (int64_t(b) * n + nv) * C);
        }
        c.shared.backward(c.cat_in.data(), dout.data(), din.data(), int64_t(B) * n, TokenGroups::contiguous(B, n),
                          nullptr);
        for (int b = 0; b < B; ++b) {
          for (int64_t k = 0; k < int64_t(nv) * C; ++k) dhv[int64_t(b) * nv * C + k] += din[int64_t(b) * n * C + k];
          for (int64_t k = 0; k < int64_t(na) * C; ++k)
            dha[int64_t(b) * na * C + k] += din[(int64_t(b) * n + nv) * C + k];
        }
      } else {
        c.video_from_action.backward(c.n_video.h.data(), Rv, ab.n_attn.h.data(), Ra, TokenGroups::contiguous(B, nv),
                                     TokenGroups::contiguous(B, na), dyv.data(), dhv.data(), dha.data());
        c.action_from_video.backward(ab.n_attn.h.data(), Ra, c.n_video.h.data(), Rv, TokenGroups::contiguous(B, na),
                                     TokenGroups::contiguous(B, nv), dya.data(), dha.data(), dhv.data());
      }
      c.n_video.backward(dhv.data(), dxv.data(), vb.table.part(1), vb.table.dpart(0), vb.table.dpart(1), vb.table.ld(),
                         v_mod_row.data(), Rv, ws());
    }
    ab.n_attn.backward(dha.data(), dxa.data(), ab.table.part(1), ab.table.dpart(0), ab.table.dpart(1), ab.table.ld(),
                       a_mod_row.data(), Ra, ws());
  }

  // ---- forward, in the order CovarModel::forward runs it ----
  // The instruction: the text encoder, and (keypoint_film or pooled_text) its mean over the
  // valid tokens.
  void embed_text(const ModelInput<T>& in) {
    const int Lt = cfg.text.tokens;
    text.forward(in.text_ids, in.text_mask, in.text_drop, B, in.text_precomputed);
    if (cfg.keypoint_film || cfg.pooled_text) {
      const int Ct = cfg.text.width;
      pooled.assign(size_t(B) * Ct, T(0));
      pooled_n.assign(B, 0);
      for (int b = 0; b < B; ++b) {
        for (int t = 0; t < Lt; ++t) {
          if (!text.mask[size_t(b) * Lt + t]) continue;
          ++pooled_n[b];
          for (int k = 0; k < Ct; ++k) pooled[size_t(b) * Ct + k] += text.out[(size_t(b) * Lt + t) * Ct + k];
        }
        pooled_n[b] = std::max(pooled_n[b], 1);
        for (int k = 0; k < Ct; ++k) pooled[size_t(b) * Ct + k] /= T(pooled_n[b]);
      }
    }
  }
  // Video tokens: patches embedded plus positions, the timestep path and the blocks' tables.
  void embed_video(const ModelInput<T>& in) {
    const int S = this->S(), P = cfg.patch_dim(), C = cfg.hidden;
    const int64_t Rv = video_rows();
    const T* extra_v = nullptr;
    if (cfg.pooled_text) {
      pool_v_out.resize(size_t(B) * C);
      pool_v.forward(pooled.data(), pool_v_out.data(), B);
      extra_v = pool_v_out.data();
    }

    // video embedding
    tokens_in.assign(in.video, in.video + Rv * P);
    xv.resize(Rv * C);
    x_embedder.forward(tokens_in.data(), xv.data(), Rv);
    for (int64_t r = 0; r < Rv; ++r)
      for (int k = 0; k < C; ++k) xv[r * C + k] += pos_embed[(r % S) * C + k];
    timestep_forward(t_embedder, t_block, in.t, temb2, temb2_act, tmod2, extra_v);
    for (auto& b : vblocks) b.table.forward(tmod2.data(), 2 * B);
  }
  // Action tokens: the action MLP plus positions (and keypoints), their timestep path and
  // tables, and for coupling none the first frame's tokens as extra context.
  void embed_actions(const ModelInput<T>& in) {
    const int F = cfg.frames, S = this->S(), P = cfg.patch_dim(), Lt = cfg.text.tokens;
    const int T_ = cfg.action_steps, L = cfg.action_dim, Ca = cfg.action_hidden;
    const int64_t Ra = action_rows();
    a_mod_row.resize(Ra);
    for (int64_t r = 0; r < Ra; ++r) a_mod_row[r] = (r % T_) == 0 ? B + int(r / T_) : int(r / T_);
    actions_in.assign(in.actions, in.actions + Ra * L);
    a_pre.resize(Ra * Ca);
    a_act.resize(Ra * Ca);
    xa.resize(Ra * Ca);
    a_fc1.forward(actions_in.data(), a_pre.data(), Ra);
    silu_forward(a_pre.data(), a_act.data(), Ra * Ca);
    a_fc2.forward(a_act.data(), xa.data(), Ra);
    const T* pos = arena.param(a_pos);
    for (int64_t r = 0; r < Ra; ++r)
      for (int k = 0; k < Ca; ++k) xa[r * Ca + k] += pos[(r % T_) * Ca + k];
    if (cfg.keypoints > 0) {
      const PatchGrid one{1, 1, cfg.channels, cfg.height, cfg.width, cfg.patch};
      const int64_t frame = int64_t(cfg.channels) * cfg.height * cfg.width;
      kp_frame.resize(size_t(B * frame));
      for (int b = 0; b < B; ++b)
        unpatchify(one, tokens_in.data() + int64_t(b) * F * S * P, kp_frame.data() + b * frame);
      keypoints.forward(kp_frame.data(), B, cfg.keypoint_film ? pooled.data() : nullptr);
      kp_emb.resize(size_t(B) * Ca);
      kp_proj.forward(keypoints.out.data(), kp_emb.data(), B);
      for (int64_t r = 0; r < Ra; ++r)
        for (int k = 0; k < Ca; ++k) xa[r * Ca + k] += kp_emb[(r / T_) * Ca + k];
    }
    const T* extra_a = nullptr;
    if (cfg.pooled_text) {
      pool_a_out.resize(size_t(B) * Ca);
      pool_a.forward(pooled.data(), pool_a_out.data(), B);
      extra_a = pool_a_out.data();
    }
    timestep_forward(a_t_embedder, a_t_block, in.t_action ? in.t_action : in.t, atemb2, atemb2_act, atmod2, extra_a);
    for (auto& b : ablocks) b.table.forward(atmod2.data(), 2 * B);
    if (cfg.coupling == Coupling::kNone) {
      // The action stream alone sees the initial image as extra context tokens.
      const int Ct = cfg.text.width;
      Workspace::Frame f(ws());
      const std::span<T> first = f.buffer<T>(int64_t(B) * S * P);
      for (int b = 0; b < B; ++b)
        std::copy_n(tokens_in.data() + int64_t(b) * F * S * P, int64_t(S) * P, first.data() + int64_t(b) * S * P);
      image_tokens.resize(int64_t(B) * S * Ct);
      image_embedder.forward(first.data(), image_tokens.data(), int64_t(B) * S);
      for (int64_t r = 0; r < int64_t(B) * S; ++r)  // a constant: nothing to add in backward
        for (int k = 0; k < Ct; ++k) image_tokens[r * Ct + k] += image_pos_embed[(r % S) * Ct + k];
      const int64_t n = Lt + S;
      ctx_a.resize(int64_t(B) * n * Ct);
      mask_a.assign(int64_t(B) * n, 1);
      for (int b = 0; b < B; ++b) {
        std::copy_n(text.out.data() + int64_t(b) * Lt * Ct, int64_t(Lt) * Ct, ctx_a.data() + int64_t(b) * n * Ct);
        std::copy_n(image_tokens.data() + int64_t(b) * S * Ct, int64_t(S) * Ct,
                    ctx_a.data() + (int64_t(b) * n + Lt) * Ct);
        std::copy_n(text.mask.data() + int64_t(b) * Lt, Lt, mask_a.data() + int64_t(b) * n);
      }
    }
  }
  // The action final layer and head: pred (B, T, L).
  void action_head_forward(Buf<T>& pred) {
    const int T_ = cfg.action_steps, L = cfg.action_dim, Ca = cfg.action_hidden;
    const int64_t Ra = action_rows();
    duplicate(atemb2, 2 * B, Ca, att_final);
    a_final_table.forward(att_final.data(), 2 * B);
    a_final_norm.forward(xa.data(), Ra, a_final_table.part(0), a_final_table.part(1), a_final_table.ld(),
                         a_mod_row.data());
    pred.resize(Ra * L);
    const T* h = a_final_norm.h.data();
    if (cfg.action_head == ActionHead::kUnet) {
      // (B, T, C_a) -> (B, C_a, T); FiLM from the sample's timestep embedding (rows 0..B-1).
      head_in.resize(Ra * Ca);
      for (int b = 0; b < B; ++b)
        for (int t = 0; t < T_; ++t)
          for (int k = 0; k < Ca; ++k) head_in[(int64_t(b) * Ca + k) * T_ + t] = h[(int64_t(b) * T_ + t) * Ca + k];
      const T* cond = atemb2.data();
      if (cfg.keypoints > 0) {  // Diffusion Policy's global condition: timestep and observation
        head_cond.assign(atemb2.begin(), atemb2.begin() + int64_t(B) * Ca);
        add_into(head_cond, kp_emb.data(), int64_t(B) * Ca);
        cond = head_cond.data();
      }
      unet.forward(head_in.data(), cond, B, T_);
      for (int b = 0; b < B; ++b)
        for (int t = 0; t < T_; ++t)
          for (int l = 0; l < L; ++l) pred[(int64_t(b) * T_ + t) * L + l] = unet.y[(int64_t(b) * L + l) * T_ + t];
    } else {
      resnet.forward(h, pred.data(), Ra);
    }
  }

  // ---- backward, the pieces CovarModel::backward calls ----
  // The action head and final layer: dxa (Ra, C_a) += their input gradient. Returns the UNet's
  // FiLM condition gradient (B, C_a) when it ran, else empty; memory from the caller's frame f.
  std::span<T> action_head_backward(const T* dactions, std::span<T> dxa, Workspace::Frame& f) {
    const int T_ = cfg.action_steps, L = cfg.action_dim, Ca = cfg.action_hidden;
    const int64_t Ra = action_rows();
    std::span<T> dcond;
    const std::span<T> dh = f.zero_buffer<T>(Ra * Ca);
    if (dactions) {
      if (cfg.action_head == ActionHead::kUnet) {
        const std::span<T> dy = f.buffer<T>(Ra * L);
        const std::span<T> dhead = f.zero_buffer<T>(Ra * Ca);
        for (int b = 0; b < B; ++b)
          for (int t = 0; t < T_; ++t)
            for (int l = 0; l < L; ++l) dy[(int64_t(b) * L + l) * T_ + t] = dactions[(int64_t(b) * T_ + t) * L + l];
        // FiLM conditions on rows 0..B-1 of the timestep embedding
        dcond = f.zero_buffer<T>(int64_t(B) * Ca);
        unet.backward(dy.data(), dhead.data(), dcond.data(), B, T_);
        add_into(datemb2, dcond.data(), int64_t(B) * Ca);
        for (int b = 0; b < B; ++b)
          for (int t = 0; t < T_; ++t)
            for (int k = 0; k < Ca; ++k) dh[(int64_t(b) * T_ + t) * Ca + k] += dhead[(int64_t(b) * Ca + k) * T_ + t];
      } else {
        resnet.backward(dactions, dh.data(), Ra);
      }
    }
    a_final_norm.backward(dh.data(), dxa.data(), a_final_table.part(1), a_final_table.dpart(0), a_final_table.dpart(1),
                          a_final_table.ld(), a_mod_row.data(), Ra, ws());
    datt_final.assign(att_final.size(), T(0));
    a_final_table.backward(datt_final.data(), 2 * B);
    fold(datt_final, 2 * B, Ca, datemb2);
    return dcond;
  }
  // The action embedding (positions, keypoints, the action MLP, the first frame's tokens for
  // coupling none) and the action timestep path, from dxa; into dctx and dpooled.
  void embed_actions_backward(std::span<T> dxa, std::span<T> dctx, std::span<T> dctx_a, std::span<T> dpooled,
                              std::span<const T> dcond, Workspace::Frame& f) {
    const int F = cfg.frames, S = this->S(), P = cfg.patch_dim(), Lt = cfg.text.tokens, Ct = cfg.text.width;
    const int T_ = cfg.action_steps, Ca = cfg.action_hidden;
    const int64_t Ra = action_rows();
    for (auto& b : ablocks) b.table.backward(datmod2.data(), 2 * B);
    timestep_backward(a_t_embedder, a_t_block, atemb2, atemb2_act, datmod2, datemb2);
    if (cfg.pooled_text) pooled_backward(pool_a, datemb2, dpooled);
    T* dpos = arena.grad(a_pos);
    for (int64_t r = 0; r < Ra; ++r)
      for (int k = 0; k < Ca; ++k) dpos[(r % T_) * Ca + k] += dxa[r * Ca + k];
    if (cfg.keypoints > 0) {
      const std::span<T> demb = f.zero_buffer<T>(int64_t(B) * Ca);
      if (!dcond.empty()) add_into(demb, dcond.data(), int64_t(B) * Ca);
      for (int64_t r = 0; r < Ra; ++r)
        for (int k = 0; k < Ca; ++k) demb[(r / T_) * Ca + k] += dxa[r * Ca + k];
      const std::span<T> dkp = f.zero_buffer<T>(int64_t(B) * keypoints.out_dim());
      kp_proj.backward(keypoints.out.data(), demb.data(), dkp.data(), B);
      keypoints.backward(dkp.data(), B);
      if (cfg.keypoint_film) add_into(dpooled, keypoints.dtext.data(), int64_t(B) * Ct);
    }
    const std::span<T> dact = f.zero_buffer<T>(Ra * Ca);
    const std::span<T> dpre = f.zero_buffer<T>(Ra * Ca);
    a_fc2.backward(a_act.data(), dxa.data(), dact.data(), Ra);
    silu_backward(a_pre.data(), dact.data(), dpre.data(), Ra * Ca);
    a_fc1.backward(actions_in.data(), dpre.data(), nullptr, Ra);
    if (cfg.coupling == Coupling::kNone) {
      const int64_t n = Lt + S;
      const std::span<T> dimg = f.buffer<T>(int64_t(B) * S * Ct);
      const std::span<T> first = f.buffer<T>(int64_t(B) * S * P);
      for (int b = 0; b < B; ++b) {
        for (int64_t k = 0; k < int64_t(Lt) * Ct; ++k)
          dctx[int64_t(b) * Lt * Ct + k] += dctx_a[int64_t(b) * n * Ct + k];
        std::copy_n(dctx_a.data() + (int64_t(b) * n + Lt) * Ct, int64_t(S) * Ct, dimg.data() + int64_t(b) * S * Ct);
        std::copy_n(tokens_in.data() + int64_t(b) * F * S * P, int64_t(S) * P, first.data() + int64_t(b) * S * P);
      }
      image_embedder.backward(first.data(), dimg.data(), nullptr, int64_t(B) * S);
    }
  }

  // Final adaLN: shift/scale = table (2, C) + temb (Open-Sora's T2IFinalLayer adds the timestep
  // embedding itself, not the block modulation). tt (2B, 2C) = [temb | temb].
  static void duplicate(const Buf<T>& temb, int64_t rows2, int C, Buf<T>& tt) {
    tt.resize(rows2 * 2 * C);
    for (int64_t r = 0; r < rows2; ++r) {
      std::copy_n(temb.data() + r * C, C, tt.data() + r * 2 * C);
      std::copy_n(temb.data() + r * C, C, tt.data() + r * 2 * C + C);
    }
  }
  static void fold(const Buf<T>& dtt, int64_t rows2, int C, Buf<T>& dtemb) {
    for (int64_t r = 0; r < rows2; ++r)
      for (int c = 0; c < C; ++c) dtemb[r * C + c] += dtt[r * 2 * C + c] + dtt[r * 2 * C + C + c];
  }
};

template <class T>
CovarModel<T>::CovarModel(const ModelConfig& cfg, bool allocate) : cfg_(cfg) {
  cfg_.validate();
  impl_ = std::make_unique<Impl>(cfg_, arena_);
  impl_->build();
  if (allocate) arena_.allocate();
}

template <class T>
CovarModel<T>::~CovarModel() = default;

namespace {
bool ends_with(const std::string& s, const char* suffix) {
  const size_t n = std::char_traits<char>::length(suffix);
  return s.size() >= n && s.compare(s.size() - n, n, suffix) == 0;
}
}  // namespace

template <class T>
void CovarModel<T>::init_parameters(uint64_t seed) {
  for (int id = 0; id < int(arena_.entries().size()); ++id) {
    const auto& e = arena_.entry(id);
    T* p = arena_.param(id);
    const CounterRng rng(seed, RngStream::kInit, 0, 0, fnv1a64(e.name));
    const std::string& n = e.name;
    InitRule rule = init_xavier();
    const bool zero_cross = cfg_.cross_attn_init == CrossAttnInit::kZero && ends_with(n, "cross_attn.proj.weight");
    if (ends_with(n, ".bias") || ends_with(n, "gate_video") || zero_cross ||
        ends_with(n, "final_layer.linear.weight") || ends_with(n, "keypoints.film.weight") ||
        ends_with(n, "text_pool.weight")) {
      // Open-Sora zero-inits cross-attn outputs and the final layer; a FiLM starts as the identity.
      rule = init_constant(0.0);
    } else if (n.find("norm") != std::string::npos && ends_with(n, ".weight")) {
      rule = init_constant(1.0);
    } else if (ends_with(n, "keypoints.log_scale")) {
      // A sharp softmax from the start: each random feature map already picks out the pixels
      // it responds to most (saturated block colours), so its keypoint moves with them.
      rule = init_constant(std::log(10.0));
    } else if (ends_with(n, "scale_shift_table")) {
      rule = init_normal(1.0 / std::sqrt(double(e.shape.back())));
    } else if (n == "text.token_embedding.weight") {
      rule = init_normal(cfg_.text.embedding_std);
    } else if (n.find("embedding") != std::string::npos || n.find("pos_embed") != std::string::npos ||
               n.find("t_embedder") != std::string::npos || n.find("t_block") != std::string::npos) {
      rule = init_normal(0.02);
    }
    init_tensor(p, e, rng, rule);
  }
}

template <class T>
void CovarModel<T>::forward(const ModelInput<T>& in) {
  Impl& m = *impl_;
  const ModelConfig& c = cfg_;
  m.B = in.batch;
  const int B = in.batch, F = c.frames, S = c.tokens_per_frame(), P = c.patch_dim();
  const int C = c.hidden;
  const int64_t Rv = m.video_rows();

  // modulation rows: condition tokens (frame 0, action row 0) use the timestep-0 rows B..2B-1
  m.v_mod_row.resize(Rv);
  m.frame_pos.resize(Rv);
  m.zero_row.assign(std::max<int64_t>(Rv, m.action_rows()), 0);
  for (int64_t r = 0; r < Rv; ++r) {
    const int b = int(r / (int64_t(F) * S)), f = int((r / S) % F);
    m.v_mod_row[r] = f == 0 ? B + b : b;
    m.frame_pos[r] = f;
  }

  m.embed_text(in);
  m.embed_video(in);
  if (c.with_action) m.embed_actions(in);

  for (int i = 0; i < c.depth; ++i) {
    m.video_self_forward(m.vblocks[i], m.v_mod_row.data());
    if (c.with_action) m.couple_forward(i);
    m.rest_forward(m.vblocks[i], m.xv, c.video_tokens(), m.video_context(), m.v_mod_row.data());
    if (c.with_action) m.rest_forward(m.ablocks[i], m.xa, c.action_steps, m.action_context(), m.a_mod_row.data());
  }

  // video final layer
  Impl::duplicate(m.temb2, 2 * B, C, m.tt_final);
  m.v_final_table.forward(m.tt_final.data(), 2 * B);
  m.v_final_norm.forward(m.xv.data(), Rv, m.v_final_table.part(0), m.v_final_table.part(1), m.v_final_table.ld(),
                         m.v_mod_row.data());
  video_pred_.resize(Rv * P);
  m.v_final_linear.forward(m.v_final_norm.h.data(), video_pred_.data(), Rv);

  if (c.with_action)
    m.action_head_forward(action_pred_);
  else
    action_pred_.clear();
}

template <class T>
void CovarModel<T>::backward(const T* dvideo, const T* dactions) {
  Impl& m = *impl_;
  const ModelConfig& c = cfg_;
  const int B = m.B, C = c.hidden, Lt = c.text.tokens, Ct = c.text.width;
  const int64_t Rv = m.video_rows();

  m.dtmod2.assign(m.tmod2.size(), T(0));
  m.dtemb2.assign(m.temb2.size(), T(0));
  // Every gradient buffer of this pass, from the workspace; given back when backward returns.
  Workspace::Frame f(m.ws());
  const std::span<T> dctx = f.zero_buffer<T>(int64_t(B) * Lt * Ct);
  const std::span<T> dpooled = f.zero_buffer<T>((c.keypoint_film || c.pooled_text) ? int64_t(B) * Ct : 0);

  // video final layer
  const std::span<T> dxv = f.zero_buffer<T>(Rv * C);
  {
    const std::span<T> dh = f.zero_buffer<T>(Rv * C);
    m.v_final_linear.backward(m.v_final_norm.h.data(), dvideo, dh.data(), Rv);
    m.v_final_norm.backward(dh.data(), dxv.data(), m.v_final_table.part(1), m.v_final_table.dpart(0),
                            m.v_final_table.dpart(1), m.v_final_table.ld(), m.v_mod_row.data(), Rv, m.ws());
    m.dtt_final.assign(m.tt_final.size(), T(0));
    m.v_final_table.backward(m.dtt_final.data(), 2 * B);
    Impl::fold(m.dtt_final, 2 * B, C, m.dtemb2);
  }

  std::span<T> dxa, dctx_a;
  std::span<T> dcond;  // the UNet's FiLM condition gradient (B, C_a), when it ran
  if (c.with_action) {
    const int64_t Ra = m.action_rows(), Ca = c.action_hidden;
    m.datmod2.assign(m.atmod2.size(), T(0));
    m.datemb2.assign(m.atemb2.size(), T(0));
    dxa = f.zero_buffer<T>(Ra * Ca);
    dcond = m.action_head_backward(dactions, dxa, f);
    if (c.coupling == Coupling::kNone) dctx_a = f.zero_buffer<T>(int64_t(m.ctx_a.size()));
  }

  for (int i = c.depth - 1; i >= 0; --i) {
    if (c.with_action)
      m.rest_backward(m.ablocks[i], dxa, c.coupling == Coupling::kNone ? dctx_a : dctx, c.action_steps,
                      m.action_context(), m.a_mod_row.data());
    m.rest_backward(m.vblocks[i], dxv, dctx, c.video_tokens(), m.video_context(), m.v_mod_row.data());
    if (c.with_action) m.couple_backward(i, dxv, dxa);
    m.video_self_backward(m.vblocks[i], dxv, m.v_mod_row.data());
  }

  if (c.with_action) m.embed_actions_backward(dxa, dctx, dctx_a, dpooled, dcond, f);

  for (auto& b : m.vblocks) b.table.backward(m.dtmod2.data(), 2 * B);
  m.timestep_backward(m.t_embedder, m.t_block, m.temb2, m.temb2_act, m.dtmod2, m.dtemb2);
  if (c.pooled_text) m.pooled_backward(m.pool_v, m.dtemb2, dpooled);
  if (c.keypoint_film || c.pooled_text) {  // the mean's backward, into the context's valid tokens
    for (int b = 0; b < B; ++b)
      for (int t = 0; t < Lt; ++t) {
        if (!m.text.mask[size_t(b) * Lt + t]) continue;
        for (int k = 0; k < Ct; ++k)
          dctx[(int64_t(b) * Lt + t) * Ct + k] += dpooled[size_t(b) * Ct + k] / T(m.pooled_n[b]);
      }
  }
  m.x_embedder.backward(m.tokens_in.data(), dxv.data(), nullptr, Rv);
  m.text.backward(dctx.data(), B);
}

template class CovarModel<float>;
template class CovarModel<double>;

}  // namespace covar
