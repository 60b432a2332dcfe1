#include "model/heads.h"

#include <algorithm>

#include "core/error.h"

namespace covar {

template <class T>
void Conv1dBlock<T>::init(ParamArena<T>& a, const std::string& name, int cin, int cout, int k, int groups) {
  conv.init(a, name + ".conv", cin, cout, k, 1, k / 2);
  norm.init(a, name + ".norm", std::min(groups, cout), cout);
}

template <class T>
void Conv1dBlock<T>::forward(const T* x_in, int B, int len) {
  const int64_t n_in = int64_t(B) * conv.cin * len, n = int64_t(B) * conv.cout * len;
  x.assign(x_in, x_in + n_in);
  c.resize(n);
  g.resize(n);
  y.resize(n);
  mean.resize(B * norm.groups);
  rstd.resize(B * norm.groups);
  conv.forward(x.data(), c.data(), B, len, cols);
  norm.forward(c.data(), g.data(), mean.data(), rstd.data(), B, len);
  mish_forward(g.data(), y.data(), n);
}

template <class T>
void Conv1dBlock<T>::backward(const T* dy, T* dx, int B, int len) {
  const int64_t n = int64_t(B) * conv.cout * len;
  Workspace::Frame f(conv.arena->workspace());
  T* dg = f.zeros<T>(n);
  T* dc = f.zeros<T>(n);
  mish_backward(g.data(), dy, dg, n);
  norm.backward(c.data(), mean.data(), rstd.data(), dg, dc, B, len);
  conv.backward(x.data(), dc, dx, B, len, cols);
}

template <class T>
void ResBlock1d<T>::init(ParamArena<T>& a, const std::string& name, int ci, int co, int cond_dim, int kernel,
                         int groups) {
  cin = ci;
  cout = co;
  block1.init(a, name + ".block1", ci, co, kernel, groups);
  block2.init(a, name + ".block2", co, co, kernel, groups);
  cond.init(a, name + ".cond", cond_dim, 2 * co);
  if (ci != co) {
    residual = std::make_unique<Conv1d<T>>();
    residual->init(a, name + ".residual", ci, co, 1);
  }
}

template <class T>
void ResBlock1d<T>::forward(const T* x_in, const T* cond_in, int B, int len) {
  const int64_t n = int64_t(B) * cout * len;
  x.assign(x_in, x_in + int64_t(B) * cin * len);
  cond_x.assign(cond_in, cond_in + int64_t(B) * cond.in);
  cond_act.resize(int64_t(B) * cond.in);
  mish_forward(cond_x.data(), cond_act.data(), int64_t(B) * cond.in);
  film.resize(int64_t(B) * 2 * cout);
  cond.forward(cond_act.data(), film.data(), B);
  block1.forward(x.data(), B, len);
  h.resize(n);
  for (int b = 0; b < B; ++b)
    for (int c = 0; c < cout; ++c) {
      const T scale = film[int64_t(b) * 2 * cout + c], bias = film[int64_t(b) * 2 * cout + cout + c];
      for (int t = 0; t < len; ++t) {
        const int64_t i = (int64_t(b) * cout + c) * len + t;
        h[i] = scale * block1.y[i] + bias;
      }
    }
  block2.forward(h.data(), B, len);
  y = block2.y;
  if (residual) {
    res.resize(n);
    residual->forward(x.data(), res.data(), B, len, cols);
    for (int64_t i = 0; i < n; ++i) y[i] += res[i];
  } else {
    for (int64_t i = 0; i < n; ++i) y[i] += x[i];
  }
}

template <class T>
void ResBlock1d<T>::backward(const T* dy, T* dx, T* dcond, int B, int len) {
  const int64_t n = int64_t(B) * cout * len;
  if (residual)
    residual->backward(x.data(), dy, dx, B, len, cols);
  else
    for (int64_t i = 0; i < n; ++i) dx[i] += dy[i];
  Workspace::Frame f(cond.arena->workspace());
  T* dh = f.zeros<T>(n);
  T* dy1 = f.zeros<T>(n);
  T* dfilm = f.zeros<T>(int64_t(B) * 2 * cout);
  block2.backward(dy, dh, B, len);
  for (int b = 0; b < B; ++b)
    for (int c = 0; c < cout; ++c) {
      const T scale = film[int64_t(b) * 2 * cout + c];
      T ds = 0, db = 0;
      for (int t = 0; t < len; ++t) {
        const int64_t i = (int64_t(b) * cout + c) * len + t;
        ds += dh[i] * block1.y[i];
        db += dh[i];
        dy1[i] = dh[i] * scale;
      }
      dfilm[int64_t(b) * 2 * cout + c] += ds;
      dfilm[int64_t(b) * 2 * cout + cout + c] += db;
    }
  block1.backward(dy1, dx, B, len);
  T* dact = f.zeros<T>(int64_t(B) * cond.in);
  cond.backward(cond_act.data(), dfilm, dact, B);
  mish_backward(cond_x.data(), dact, dcond, int64_t(B) * cond.in);
}

// ---- UNet1d -----------------------------------------------------------------------------------

template <class T>
void UNet1d<T>::init(ParamArena<T>& a, const std::string& name, int ci, int co, int cond_dim, const UNetConfig& c) {
  cfg = c;
  cin = ci;
  cout = co;
  const int levels = int(cfg.dims.size());
  COVAR_ASSERT(levels >= 1);
  down.resize(2 * levels);
  downsample.resize(levels - 1);
  int prev = ci;
  for (int i = 0; i < levels; ++i) {
    const std::string p = name + ".down." + std::to_string(i);
    down[2 * i].init(a, p + ".0", prev, cfg.dims[i], cond_dim, cfg.kernel, cfg.groups);
    down[2 * i + 1].init(a, p + ".1", cfg.dims[i], cfg.dims[i], cond_dim, cfg.kernel, cfg.groups);
    if (i + 1 < levels) downsample[i].init(a, p + ".downsample", cfg.dims[i], cfg.dims[i], 3, 2, 1);
    prev = cfg.dims[i];
  }
  mid.resize(2);
  mid[0].init(a, name + ".mid.0", prev, prev, cond_dim, cfg.kernel, cfg.groups);
  mid[1].init(a, name + ".mid.1", prev, prev, cond_dim, cfg.kernel, cfg.groups);
  up.resize(2 * (levels - 1));
  upsample.resize(levels - 1);
  for (int j = 0; j + 1 < levels; ++j) {
    const int dim_in = cfg.dims[levels - 2 - j], dim_out = cfg.dims[levels - 1 - j];
    const std::string p = name + ".up." + std::to_string(j);
    up[2 * j].init(a, p + ".0", 2 * dim_out, dim_in, cond_dim, cfg.kernel, cfg.groups);
    up[2 * j + 1].init(a, p + ".1", dim_in, dim_in, cond_dim, cfg.kernel, cfg.groups);
    upsample[j].init(a, p + ".upsample", dim_in, dim_in, 4, 2, 1);
  }
  final_block.init(a, name + ".final_block", cfg.dims[0], cfg.dims[0], cfg.kernel, cfg.groups);
  final_conv.init(a, name + ".final_conv", cfg.dims[0], co, 1);
}

// Layout: every tensor is (B, channels, len); the length halves after each downsample.
template <class T>
void UNet1d<T>::forward(const T* x, const T* cond, int B, int len) {
  const int levels = int(cfg.dims.size());
  COVAR_ASSERT(len % (1 << (levels - 1)) == 0, "UNet: {} action steps do not halve {} times", len, levels - 1);
  skip.resize(levels);
  down_out.resize(levels);
  cat.resize(levels);
  up_out.resize(levels);
  x0.assign(x, x + int64_t(B) * cin * len);
  const T* cur = x0.data();
  int L = len;
  for (int i = 0; i < levels; ++i) {
    down[2 * i].forward(cur, cond, B, L);
    down[2 * i + 1].forward(down[2 * i].y.data(), cond, B, L);
    skip[i] = down[2 * i + 1].y;
    cur = skip[i].data();
    if (i + 1 < levels) {
      const int Lo = downsample[i].out_len(L);
      down_out[i].resize(int64_t(B) * cfg.dims[i] * Lo);
      downsample[i].forward(cur, down_out[i].data(), B, L, cols);
      cur = down_out[i].data();
      L = Lo;
    }
  }
  mid[0].forward(cur, cond, B, L);
  mid[1].forward(mid[0].y.data(), cond, B, L);
  cur = mid[1].y.data();
  for (int j = 0; j + 1 < levels; ++j) {
    const int dim_out = cfg.dims[levels - 1 - j], dim_in = cfg.dims[levels - 2 - j];
    const Buf<T>& s = skip[levels - 1 - j];
    // cat (B, 2·dim_out, L) = [x; skip] per sample
    cat[j].resize(int64_t(B) * 2 * dim_out * L);
    for (int b = 0; b < B; ++b) {
      const int64_t blk = int64_t(dim_out) * L;
      std::copy(cur + b * blk, cur + (b + 1) * blk, cat[j].begin() + 2 * b * blk);
      std::copy(s.begin() + b * blk, s.begin() + (b + 1) * blk, cat[j].begin() + (2 * b + 1) * blk);
    }
    up[2 * j].forward(cat[j].data(), cond, B, L);
    up[2 * j + 1].forward(up[2 * j].y.data(), cond, B, L);
    const int Lo = upsample[j].out_len(L);
    up_out[j].resize(int64_t(B) * dim_in * Lo);
    upsample[j].forward(up[2 * j + 1].y.data(), up_out[j].data(), B, L, cols);
    cur = up_out[j].data();
    L = Lo;
  }
  final_block.forward(cur, B, L);
  y.resize(int64_t(B) * cout * L);
  final_conv.forward(final_block.y.data(), y.data(), B, L, cols);
}

template <class T>
void UNet1d<T>::backward(const T* dy, T* dx, T* dcond, int B, int len) {
  const int levels = int(cfg.dims.size());
  // Every gradient buffer is taken from the workspace in the order the levels need it; the
  // frame gives them all back when backward returns.
  Workspace::Frame f(final_conv.arena->workspace());
  int* lens = f.take<int>(levels);
  lens[0] = len;
  for (int i = 1; i < levels; ++i) lens[i] = downsample[i - 1].out_len(lens[i - 1]);
  const int64_t top = int64_t(B) * cfg.dims[0] * len;
  T* g = f.zeros<T>(top);
  final_conv.backward(final_block.y.data(), dy, g, B, len, cols);
  T* gin = f.zeros<T>(top);
  int64_t gin_n = top;
  final_block.backward(g, gin, B, len);
  T** dskip = f.take<T*>(levels);
  for (int i = 0; i < levels; ++i) dskip[i] = f.zeros<T>(int64_t(B) * cfg.dims[i] * lens[i]);
  // up path, reversed
  for (int j = levels - 2; j >= 0; --j) {
    const int dim_out = cfg.dims[levels - 1 - j], dim_in = cfg.dims[levels - 2 - j];
    const int L = lens[levels - 1 - j];
    T* d1 = f.zeros<T>(int64_t(B) * dim_in * L);
    upsample[j].backward(up[2 * j + 1].y.data(), gin, d1, B, L, cols);
    T* d0 = f.zeros<T>(int64_t(B) * dim_in * L);
    up[2 * j + 1].backward(d1, d0, dcond, B, L);
    T* dcat = f.zeros<T>(int64_t(B) * 2 * dim_out * L);
    up[2 * j].backward(d0, dcat, dcond, B, L);
    gin_n = int64_t(B) * dim_out * L;
    gin = f.zeros<T>(gin_n);
    T* ds = dskip[levels - 1 - j];
    const int64_t blk = int64_t(dim_out) * L;
    for (int b = 0; b < B; ++b)
      for (int64_t i = 0; i < blk; ++i) {
        gin[b * blk + i] += dcat[2 * b * blk + i];
        ds[b * blk + i] += dcat[(2 * b + 1) * blk + i];
      }
  }
  // mid
  {
    const int L = lens[levels - 1], d = cfg.dims[levels - 1];
    T* d0 = f.zeros<T>(int64_t(B) * d * L);
    T* dm = f.zeros<T>(int64_t(B) * d * L);
    mid[1].backward(gin, d0, dcond, B, L);
    mid[0].backward(d0, dm, dcond, B, L);
    gin = dm;
    gin_n = int64_t(B) * d * L;
  }
  // down path, reversed
  for (int i = levels - 1; i >= 0; --i) {
    const int L = lens[i], d = cfg.dims[i];
    const int64_t nlevel = int64_t(B) * d * L;
    T* dlevel = f.zeros<T>(nlevel);
    if (i + 1 < levels)
      downsample[i].backward(skip[i].data(), gin, dlevel, B, L, cols);
    else {
      COVAR_ASSERT(gin_n == nlevel, "UNet backward: level sizes disagree");
      std::copy(gin, gin + gin_n, dlevel);
    }
    for (int64_t k = 0; k < nlevel; ++k) dlevel[k] += dskip[i][k];
    T* d0 = f.zeros<T>(nlevel);
    down[2 * i + 1].backward(dlevel, d0, dcond, B, L);
    const int cprev = i == 0 ? cin : cfg.dims[i - 1];
    gin_n = int64_t(B) * cprev * L;
    gin = f.zeros<T>(gin_n);
    down[2 * i].backward(d0, gin, dcond, B, L);
  }
  if (dx)
    for (int64_t k = 0; k < gin_n; ++k) dx[k] += gin[k];
}

// ---- ResNet head ------------------------------------------------------------------------------

template <class T>
void ResNetHead<T>::init(ParamArena<T>& a, const std::string& name, int dim, int out_dim, int num_blocks) {
  blocks.resize(num_blocks);
  for (int i = 0; i < num_blocks; ++i) {
    const std::string p = name + ".blocks." + std::to_string(i);
    blocks[i].norm.init(a, p + ".norm", dim, true);
    blocks[i].fc1.init(a, p + ".fc1", dim, dim);
    blocks[i].fc2.init(a, p + ".fc2", dim, dim);
  }
  out.init(a, name + ".out", dim, out_dim);
}

template <class T>
void ResNetHead<T>::forward(const T* x, T* y, int64_t rows) {
  const int C = out.in;
  h.assign(x, x + rows * C);
  Workspace::Frame f(out.arena->workspace());
  T* d = f.take<T>(rows * C);
  for (auto& b : blocks) {
    b.x = h;
    b.mean.resize(rows);
    b.rstd.resize(rows);
    b.n.resize(rows * C);
    b.pre.resize(rows * C);
    b.act.resize(rows * C);
    b.norm.forward(b.x.data(), b.n.data(), b.mean.data(), b.rstd.data(), rows);
    b.fc1.forward(b.n.data(), b.pre.data(), rows);
    silu_forward(b.pre.data(), b.act.data(), rows * C);
    b.fc2.forward(b.act.data(), d, rows);
    for (int64_t i = 0; i < rows * C; ++i) h[i] += d[i];
  }
  out.forward(h.data(), y, rows);
}

template <class T>
void ResNetHead<T>::backward(const T* dy, T* dx, int64_t rows) {
  const int C = out.in;
  Workspace::Frame f(out.arena->workspace());
  T* g = f.zeros<T>(rows * C);
  out.backward(h.data(), dy, g, rows);
  T* dact = f.take<T>(rows * C);
  T* dpre = f.take<T>(rows * C);
  T* dn = f.take<T>(rows * C);
  for (int i = int(blocks.size()) - 1; i >= 0; --i) {
    auto& b = blocks[i];
    std::fill_n(dact, rows * C, T(0)), std::fill_n(dpre, rows * C, T(0)), std::fill_n(dn, rows * C, T(0));
    b.fc2.backward(b.act.data(), g, dact, rows);
    silu_backward(b.pre.data(), dact, dpre, rows * C);
    b.fc1.backward(b.n.data(), dpre, dn, rows);
    b.norm.backward(b.x.data(), b.mean.data(), b.rstd.data(), dn, g, rows);
  }
  for (int64_t i = 0; i < rows * C; ++i) dx[i] += g[i];
}

#define COVAR_INSTANTIATE(T)      \
  template struct Conv1dBlock<T>; \
  template struct ResBlock1d<T>;  \
  template struct UNet1d<T>;      \
  template struct ResNetHead<T>;
COVAR_INSTANTIATE(float)
COVAR_INSTANTIATE(double)
#undef COVAR_INSTANTIATE

}  // namespace covar
