#include "model/keypoints.h"

#include <algorithm>
#include <cmath>

namespace covar {

namespace {
// Pixel centres in [-1, 1].
template <class T>
T coord(int i, int n) {
  return T(2.0 * (i + 0.5) / n - 1.0);
}
}  // namespace

template <class T>
void Keypoints<T>::init(ParamArena<T>& a, const std::string& name, int c, int h, int w, int hid, int kk, int tw) {
  channels = c, height = h, width = w, hidden = hid, k = kk, text_width = tw;
  conv.init(a, name + ".conv", c * 9, hid);
  features.init(a, name + ".features", hid, kk);
  if (tw > 0) film.init(a, name + ".film", tw, 2 * hid);
  log_scale = a.add(name + ".log_scale", {kk});
}

template <class T>
void Keypoints<T>::forward(const T* frame, int B, const T* text) {
  const int C = channels, H = height, W = width, K = k;
  const int64_t N = int64_t(H) * W, R = int64_t(B) * N, ncol = int64_t(C) * 9;
  cols.assign(size_t(R * ncol), T(0));
  for (int b = 0; b < B; ++b)
    for (int y = 0; y < H; ++y)
      for (int x = 0; x < W; ++x) {
        T* row = cols.data() + ((int64_t(b) * H + y) * W + x) * ncol;
        for (int c = 0; c < C; ++c) {
          const T* plane = frame + (int64_t(b) * C + c) * N;
          for (int dy = -1; dy <= 1; ++dy)
            for (int dx = -1; dx <= 1; ++dx) {
              const int yy = y + dy, xx = x + dx;
              if (yy >= 0 && yy < H && xx >= 0 && xx < W)
                row[c * 9 + (dy + 1) * 3 + (dx + 1)] = plane[int64_t(yy) * W + xx];
            }
        }
      }
  pre.resize(size_t(R * hidden));
  act.resize(pre.size());
  conv.forward(cols.data(), pre.data(), R);
  gelu_tanh_forward(pre.data(), act.data(), R * hidden);
  if (text_width > 0) {
    text_in.assign(text, text + int64_t(B) * text_width);
    gb.resize(size_t(B) * 2 * hidden);
    film.forward(text_in.data(), gb.data(), B);
    gelu = act;
    for (int64_t r = 0; r < R; ++r) {
      const T* g = gb.data() + (r / N) * 2 * hidden;
      T* x = act.data() + r * hidden;
      for (int h = 0; h < hidden; ++h) x[h] = x[h] * (T(1) + g[h]) + g[hidden + h];
    }
  }
  raw.resize(size_t(R * K));
  features.forward(act.data(), raw.data(), R);
  prob.resize(raw.size());
  out.assign(size_t(B) * 2 * K, T(0));
  const T* ls = features.arena->param(log_scale);
  for (int b = 0; b < B; ++b)
    for (int j = 0; j < K; ++j) {
      const T s = std::exp(ls[j]);
      const T* z = raw.data() + int64_t(b) * N * K + j;
      T* p = prob.data() + int64_t(b) * N * K + j;
      T mx = z[0] * s;
      for (int64_t i = 1; i < N; ++i) mx = std::max(mx, z[i * K] * s);
      T sum = 0;
      for (int64_t i = 0; i < N; ++i) sum += (p[i * K] = std::exp(z[i * K] * s - mx));
      T kx = 0, ky = 0;
      for (int64_t i = 0; i < N; ++i) {
        p[i * K] /= sum;
        kx += p[i * K] * coord<T>(int(i % W), W);
        ky += p[i * K] * coord<T>(int(i / W), H);
      }
      out[size_t(b) * 2 * K + 2 * j] = kx;
      out[size_t(b) * 2 * K + 2 * j + 1] = ky;
    }
}

template <class T>
void Keypoints<T>::backward(const T* dout, int B) {
  const int H = height, W = width, K = k;
  const int64_t N = int64_t(H) * W, R = int64_t(B) * N;
  const T* ls = features.arena->param(log_scale);
  T* dls = features.arena->grad(log_scale);
  draw.assign(size_t(R * K), T(0));
  for (int b = 0; b < B; ++b)
    for (int j = 0; j < K; ++j) {
      const T s = std::exp(ls[j]);
      const T kx = out[size_t(b) * 2 * K + 2 * j], ky = out[size_t(b) * 2 * K + 2 * j + 1];
      const T gx = dout[size_t(b) * 2 * K + 2 * j], gy = dout[size_t(b) * 2 * K + 2 * j + 1];
      const int64_t o = int64_t(b) * N * K + j;
      for (int64_t i = 0; i < N; ++i) {
        // d out / d logit_i = p_i (coord_i − mean coord), per axis
        const T p = prob[size_t(o + i * K)];
        const T dz = p * ((coord<T>(int(i % W), W) - kx) * gx + (coord<T>(int(i / W), H) - ky) * gy);
        draw[size_t(o + i * K)] = dz * s;
        dls[j] += dz * raw[size_t(o + i * K)] * s;
      }
    }
  dact.assign(size_t(R * hidden), T(0));
  features.backward(act.data(), draw.data(), dact.data(), R);
  if (text_width > 0) {
    dgb.assign(size_t(B) * 2 * hidden, T(0));
    for (int64_t r = 0; r < R; ++r) {
      const T* g = gb.data() + (r / N) * 2 * hidden;
      T* dg = dgb.data() + (r / N) * 2 * hidden;
      const T* x = gelu.data() + r * hidden;
      T* dx = dact.data() + r * hidden;
      for (int h = 0; h < hidden; ++h) {
        dg[h] += dx[h] * x[h];
        dg[hidden + h] += dx[h];
        dx[h] *= T(1) + g[h];
      }
    }
    dtext.assign(size_t(B) * text_width, T(0));
    film.backward(text_in.data(), dgb.data(), dtext.data(), B);
  }
  dpre.assign(dact.size(), T(0));
  gelu_tanh_backward(pre.data(), dact.data(), dpre.data(), R * hidden);
  conv.backward(cols.data(), dpre.data(), nullptr, R);
}

template struct Keypoints<float>;
template struct Keypoints<double>;

}  // namespace covar
