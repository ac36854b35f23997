// The fused CPU kernel behind models/fused.py: bilinear features of K planes at N points, multiplied across
// the planes (K-Planes' Hadamard product), and its gradient with respect to the planes.
//
// Same numbers as models/planes.py's grid_sample path: grid_sample(mode="bilinear", padding_mode="border",
// align_corners=True) of each plane, then the product. One pass over the points instead of K grid_sample calls,
// K - 1 products and their autograd bookkeeping; the planes are read channels-last so that a corner's C features
// are one cache line, and the backward pass scatters into one gradient buffer per thread (no atomics), summed at
// the end.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#if defined(__SSE__)
#include <xmmintrin.h>
#endif

#include <algorithm>
#include <cmath>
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

template <int64_t kChannels>
void forward_points(const std::vector<Plane>& planes, const float* uv, int64_t count, int64_t runtime_channels,
                    float* result) {
  const int64_t channels = kChannels > 0 ? kChannels : runtime_channels;
  const int64_t num_planes = static_cast<int64_t>(planes.size());
  at::parallel_for(0, count, 2048, [&](int64_t begin, int64_t end) {
    FlushDenormals flush;
    float value[kMaxChannels];
    for (int64_t n = begin; n < end; ++n) {
      float* product = result + n * channels;
      for (int64_t p = 0; p < num_planes; ++p) {
        const float* at = uv + (p * count + n) * 2;
        const Corners c = corners(at[0], at[1], planes[p], channels);
        lookup<kChannels>(planes[p], c, channels, p == 0 ? product : value);
        if (p > 0) {
          for (int64_t k = 0; k < channels; ++k) product[k] *= value[k];
        }
      }
    }
  });
}

at::Tensor plane_product(at::TensorList levels, const at::Tensor& coords_in) {
  std::vector<Plane> planes;
  const auto copies = channels_last(levels, coords_in, planes);
  const at::Tensor coords = coords_in.contiguous();
  const int64_t channels = levels[0].size(1), count = coords.size(1);
  at::Tensor out = at::empty({count, channels}, coords.options());
  const float* uv = coords.data_ptr<float>();
  float* result = out.data_ptr<float>();
  if (channels == 8) forward_points<8>(planes, uv, count, channels, result);
  else if (channels == 16) forward_points<16>(planes, uv, count, channels, result);
  else forward_points<0>(planes, uv, count, channels, result);
  return out;
}

// The backward pass over the points, one chunk (and gradient buffer, plane_grads[t]) per thread.
template <int64_t kChannels>
void backward_points(const std::vector<Plane>& planes, const std::vector<std::vector<float*>>& plane_grads,
                     const float* uv, const float* g, int64_t count, int64_t runtime_channels) {
  const int64_t channels = kChannels > 0 ? kChannels : runtime_channels;
  const int64_t num_planes = static_cast<int64_t>(planes.size());
  const int64_t threads = static_cast<int64_t>(plane_grads.size());
  const int64_t chunk = (count + threads - 1) / threads;
  at::parallel_for(0, threads, 1, [&](int64_t first, int64_t last) {
    FlushDenormals flush;
    Corners c[kMaxPlanes];
    float value[kMaxPlanes][kMaxChannels], before[kMaxChannels], after[kMaxPlanes + 1][kMaxChannels];
    for (int64_t t = first; t < last; ++t) {
      const int64_t begin = t * chunk, end = std::min(count, begin + chunk);
      for (int64_t n = begin; n < end; ++n) {
        for (int64_t p = 0; p < num_planes; ++p) {
          const float* at = uv + (p * count + n) * 2;
          c[p] = corners(at[0], at[1], planes[p], channels);
          lookup<kChannels>(planes[p], c[p], channels, value[p]);
        }
        // d product / d value[p] = the product of the other planes' values: prefix x suffix, no division
        for (int64_t k = 0; k < channels; ++k) after[num_planes][k] = g[n * channels + k];
        for (int64_t p = num_planes - 1; p >= 0; --p) {
          for (int64_t k = 0; k < channels; ++k) after[p][k] = after[p + 1][k] * value[p][k];
        }
        for (int64_t k = 0; k < channels; ++k) before[k] = 1.f;
        for (int64_t p = 0; p < num_planes; ++p) {
          float* target = plane_grads[t][p];
          for (int corner = 0; corner < 4; ++corner) {
            const float w = c[p].weight[corner];
            float* cell = target + c[p].offset[corner];
            for (int64_t k = 0; k < channels; ++k) cell[k] += w * before[k] * after[p + 1][k];
          }
          for (int64_t k = 0; k < channels; ++k) before[k] *= value[p][k];
        }
      }
    }
  });
}

// Gradient of plane_product with respect to each level ([P, C, H, W], as the levels); coords get none.
std::vector<at::Tensor> plane_product_backward(const at::Tensor& grad_in, at::TensorList levels,
                                               const at::Tensor& coords_in) {
  std::vector<Plane> planes;
  const auto copies = channels_last(levels, coords_in, planes);
  const at::Tensor coords = coords_in.contiguous(), grad = grad_in.contiguous();
  const int64_t channels = levels[0].size(1), count = coords.size(1);
  TORCH_CHECK(grad.sizes() == at::IntArrayRef({count, channels}) && grad.scalar_type() == at::kFloat,
              "plane_product_backward: grad must be float32 [N, C]");
  const int64_t threads = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), (count + 2047) / 2048));
  // One channels-last gradient buffer per thread and level: [threads, P, H, W, C].
  std::vector<at::Tensor> buffers;
  std::vector<std::vector<float*>> plane_grads(threads);  // [thread][plane]
  for (const auto& level : levels) {
    at::Tensor buffer = at::zeros({threads, level.size(0), level.size(2), level.size(3), channels}, grad.options());
    const int64_t plane_size = level.size(2) * level.size(3) * channels;
    for (int64_t t = 0; t < threads; ++t) {
      for (int64_t p = 0; p < level.size(0); ++p) {
        plane_grads[t].push_back(buffer.data_ptr<float>() + (t * level.size(0) + p) * plane_size);
      }
    }
    buffers.push_back(buffer);
  }
  const float* uv = coords.data_ptr<float>();
  const float* g = grad.data_ptr<float>();
  if (channels == 8) backward_points<8>(planes, plane_grads, uv, g, count, channels);
  else if (channels == 16) backward_points<16>(planes, plane_grads, uv, g, count, channels);
  else backward_points<0>(planes, plane_grads, uv, g, count, channels);
  std::vector<at::Tensor> grads;
  // [P, H, W, C] memory seen as [P, C, H, W]: channel-last, the planes' own layout (models.planes.plane_parameter)
  for (const auto& buffer : buffers) grads.push_back(buffer.sum(0).permute({0, 3, 1, 2}));
  return grads;
}

// Flush-to-zero and denormals-are-zero on every thread of torch's pool (and the calling one, its first); returns
// how many threads ran it. torch.set_flush_denormal sets the calling thread only, so a pool started before it
// keeps paying for denormals (a trained fastdyn's Adam step: 11 ms against 2.5).
int64_t flush_denormals(bool on) {
  const int64_t threads = at::get_num_threads();
  std::vector<int64_t> ran(threads, 0);
  at::parallel_for(0, threads, 1, [&](int64_t first, int64_t last) {
#if defined(__SSE__)
    const unsigned int csr = _mm_getcsr();
    _mm_setcsr(on ? (csr | 0x8040) : (csr & ~0x8040u));
#endif
    (void)first, (void)last;
    const int64_t thread = at::get_thread_num();
    if (thread >= 0 && thread < threads) ran[thread] = 1;
  });
  int64_t total = 0;
  for (int64_t r : ran) total += r;
  return total;
}

}  // namespace

TORCH_LIBRARY(vidnerf, m) {
  m.def("flush_denormals(bool on) -> int", &flush_denormals);  // no tensors: one kernel for every backend
  m.def("plane_product(Tensor[] levels, Tensor coords) -> Tensor");
  m.def("plane_product_backward(Tensor grad, Tensor[] levels, Tensor coords) -> Tensor[]");
}

TORCH_LIBRARY_IMPL(vidnerf, CPU, m) {
  m.impl("plane_product", &plane_product);
  m.impl("plane_product_backward", &plane_product_backward);
}
