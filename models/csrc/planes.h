// What the plane kernels share (plane_product.cpp, field_mlp.cpp): a plane's channels-last view, the bilinear
// corners of a point on it (grid_sample's bilinear, border, align_corners=True), one lookup, and the denormal
// guard. Helpers only, in an unnamed namespace: each source that includes it has its own copy.
#pragma once

#include <ATen/ATen.h>

#if defined(__SSE__)
#include <xmmintrin.h>
#endif

#include <algorithm>
#include <cmath>
#include <type_traits>
#include <vector>

namespace {

constexpr int64_t kMaxChannels = 64;
constexpr int64_t kMaxPlanes = 8;

struct Plane {  // one plane, channels-last [H, W, C]
  float* data;
  int64_t height, width;
};

struct Corners {  // offsets (in floats) of the four bilinear corners and their weights
  int64_t offset[4];
  float weight[4];
};

// Denormal floats flushed to zero while a thread runs the kernel (restored after): products of six small plane
// values reach them in a trained field, and each costs about a hundred times a normal multiply on x86.
class FlushDenormals {
 public:
#if defined(__SSE__)
  FlushDenormals() : saved_(_mm_getcsr()) { _mm_setcsr(saved_ | 0x8040); }  // FTZ | DAZ
  ~FlushDenormals() { _mm_setcsr(saved_); }

 private:
  unsigned int saved_;
#endif
};

inline float pixel(float coord, int64_t size) {  // align_corners=True, border: [-1, 1] -> [0, size - 1]
  float x = (coord + 1.f) * 0.5f * static_cast<float>(size - 1);
  if (!(x == x)) x = 0.f;  // NaN: the first cell, as a defined answer
  return std::min(std::max(x, 0.f), static_cast<float>(size - 1));
}

inline Corners corners(float u, float v, const Plane& plane, int64_t channels) {
  const float x = pixel(u, plane.width), y = pixel(v, plane.height);
  const int64_t x0 = static_cast<int64_t>(x), y0 = static_cast<int64_t>(y);
  const int64_t x1 = std::min(x0 + 1, plane.width - 1), y1 = std::min(y0 + 1, plane.height - 1);
  const float wx = x - static_cast<float>(x0), wy = y - static_cast<float>(y0);
  Corners c;
  c.offset[0] = (y0 * plane.width + x0) * channels;
  c.offset[1] = (y0 * plane.width + x1) * channels;
  c.offset[2] = (y1 * plane.width + x0) * channels;
  c.offset[3] = (y1 * plane.width + x1) * channels;
  c.weight[0] = (1.f - wx) * (1.f - wy);
  c.weight[1] = wx * (1.f - wy);
  c.weight[2] = (1.f - wx) * wy;
  c.weight[3] = wx * wy;
  return c;
}

// kChannels > 0: the channel count at compile time (unrolled, vectorised loops); 0: `channels` at run time.
template <int64_t kChannels>
inline void lookup(const Plane& plane, const Corners& c, int64_t runtime_channels, float* out) {
  const int64_t channels = kChannels > 0 ? kChannels : runtime_channels;
  const float* d = plane.data;
  for (int64_t k = 0; k < channels; ++k) {
    out[k] = c.weight[0] * d[c.offset[0] + k] + c.weight[1] * d[c.offset[1] + k] +
             c.weight[2] * d[c.offset[2] + k] + c.weight[3] * d[c.offset[3] + k];
  }
}

// Checks the inputs; returns the channels-last copies of the levels and fills `planes` (one entry per plane).
std::vector<at::Tensor> channels_last(at::TensorList levels, const at::Tensor& coords, std::vector<Plane>& planes) {
  TORCH_CHECK(!levels.empty(), "plane_product needs at least one level");
  TORCH_CHECK(coords.dim() == 3 && coords.size(2) == 2 && coords.scalar_type() == at::kFloat && coords.device().is_cpu(),
              "plane_product: coords must be a float32 CPU tensor [K, N, 2]");
  const int64_t channels = levels[0].size(1);
  TORCH_CHECK(channels <= kMaxChannels, "plane_product: at most ", kMaxChannels, " channels");
  std::vector<at::Tensor> copies;
  for (const auto& level : levels) {
    TORCH_CHECK(level.dim() == 4 && level.size(1) == channels && level.scalar_type() == at::kFloat &&
                    level.device().is_cpu(),
                "plane_product: every level must be a float32 CPU tensor [P, C, H, W] with the same C");
    at::Tensor copy = level.permute({0, 2, 3, 1}).contiguous();
    for (int64_t p = 0; p < level.size(0); ++p) {
      planes.push_back({copy.data_ptr<float>() + p * level.size(2) * level.size(3) * channels, level.size(2),
                        level.size(3)});
    }
    copies.push_back(copy);
  }
  TORCH_CHECK(static_cast<int64_t>(planes.size()) == coords.size(0) && coords.size(0) <= kMaxPlanes,
              "plane_product: coords has ", coords.size(0), " planes, the levels ", planes.size(), " (at most ",
              kMaxPlanes, ")");
  return copies;
}

// The product over `num_planes` planes of their bilinear features at point n (plane p's coordinates at
// uv[(p * count + n) * 2], u then v) into product[channels].
template <int64_t kChannels>
inline void point_product(const Plane* planes, int64_t num_planes, const float* uv, int64_t count, int64_t n,
                          int64_t runtime_channels, float* product) {
  const int64_t channels = kChannels > 0 ? kChannels : runtime_channels;
  float value[kMaxChannels];
  for (int64_t p = 0; p < num_planes; ++p) {
    const float* at = uv + (p * count + n) * 2;
    const Corners c = corners(at[0], at[1], planes[p], channels);
    lookup<kChannels>(planes[p], c, channels, p == 0 ? product : value);
    if (p > 0) {
      for (int64_t k = 0; k < channels; ++k) product[k] *= value[k];
    }
  }
}

// Calls f with the channel count as a compile-time constant (std::integral_constant) where the kernels have
// unrolled loops for it (8, 16, 32, 48), else with 0 (the run-time loops): the one list of specialised counts.
template <typename F>
inline void with_channels(int64_t channels, F&& f) {
  switch (channels) {
    case 8: f(std::integral_constant<int64_t, 8>{}); break;
    case 16: f(std::integral_constant<int64_t, 16>{}); break;
    case 32: f(std::integral_constant<int64_t, 32>{}); break;
    case 48: f(std::integral_constant<int64_t, 48>{}); break;
    default: f(std::integral_constant<int64_t, 0>{});
  }
}

}  // namespace
