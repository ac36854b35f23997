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

#include "planes.h"

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

template <int64_t kChannels>
void forward_points(const std::vector<Plane>& planes, const float* uv, int64_t count, int64_t runtime_channels,
                    float* result) {
  const int64_t channels = kChannels > 0 ? kChannels : runtime_channels;
  const int64_t num_planes = static_cast<int64_t>(planes.size());
  at::parallel_for(0, count, 2048, [&](int64_t begin, int64_t end) {
    FlushDenormals flush;
    for (int64_t n = begin; n < end; ++n) {
      point_product<kChannels>(planes.data(), num_planes, uv, count, n, channels, result + n * channels);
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
  with_channels(channels, [&](auto k) { forward_points<decltype(k)::value>(planes, uv, count, channels, result); });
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
  with_channels(channels, [&](auto k) {
    backward_points<decltype(k)::value>(planes, plane_grads, uv, g, count, channels);
  });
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
