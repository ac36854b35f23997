// The fast field's passes without gradients in one pass over the points (models/fused.py): plane features of
// every level (plane_product.cpp's lookups, the same numbers) straight into a small ReLU MLP, and the MLP alone.
//
// Why: a render's density pass looked the planes up level by level, joined the levels' features, and ran the
// MLP as a few large matmuls with a ReLU pass between them, writing and reading every intermediate tensor; and
// the matmuls of a 40 x 64 layer ran at half this CPU's matmul rate. Here each point's features and hidden
// units stay in registers and L1. An MLP's weights come transposed, [in, out], every width padded with zeros to
// a multiple of 8 (fused.py's mlp_layers): the padded units are exactly zero, so the outputs are the MLP's.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "planes.h"

#if defined(__FMA__)
#include <immintrin.h>
#endif

#include <cstdint>
#include <cstring>
#include <tuple>
#include <vector>

namespace {

constexpr int64_t kMaxWidth = 256;  // the widest layer (input or output) the kernel holds for one point

typedef float v8 __attribute__((vector_size(32)));  // eight floats: one AVX register, two SSE or NEON ones
typedef int32_t v8i __attribute__((vector_size(32)));

inline v8 load8(const float* p) {
  v8 v;
  std::memcpy(&v, p, sizeof v);  // unaligned load
  return v;
}

inline void store8(float* p, v8 v) { std::memcpy(p, &v, sizeof v); }

inline v8 splat(float x) { return v8{x, x, x, x, x, x, x, x}; }

inline v8 multiply_add(v8 a, v8 b, v8 c) {  // a * b + c
#if defined(__FMA__) && defined(__AVX__)
  return reinterpret_cast<v8>(_mm256_fmadd_ps(reinterpret_cast<__m256>(a), reinterpret_cast<__m256>(b),
                                              reinterpret_cast<__m256>(c)));
#else
  return a * b + c;
#endif
}

inline v8 relu(v8 x) {
  const v8i positive = x > v8{};
  return reinterpret_cast<v8>(reinterpret_cast<v8i>(x) & positive);
}

struct Layer {  // weight [in, out] (transposed), bias [out]; out a multiple of 8
  const float* weight;
  const float* bias;
  int64_t in, out;
  bool relu;
};

// Outputs [first, first + 8 * kBlocks) of `layer` at input x[in] into y.
template <int kBlocks>
inline void layer_block(const Layer& layer, const float* x, int64_t first, float* y) {
  v8 sum[kBlocks];
  for (int b = 0; b < kBlocks; ++b) sum[b] = load8(layer.bias + first + 8 * b);
  const float* w = layer.weight + first;
  for (int64_t k = 0; k < layer.in; ++k, w += layer.out) {
    const v8 xk = splat(x[k]);
    for (int b = 0; b < kBlocks; ++b) sum[b] = multiply_add(xk, load8(w + 8 * b), sum[b]);
  }
  for (int b = 0; b < kBlocks; ++b) store8(y + first + 8 * b, layer.relu ? relu(sum[b]) : sum[b]);
}

inline void layer_forward(const Layer& layer, const float* x, float* y) {
  int64_t first = 0;
  for (; first + 64 <= layer.out; first += 64) layer_block<8>(layer, x, first, y);
  switch ((layer.out - first) / 8) {
    case 7: layer_block<7>(layer, x, first, y); break;
    case 6: layer_block<6>(layer, x, first, y); break;
    case 5: layer_block<5>(layer, x, first, y); break;
    case 4: layer_block<4>(layer, x, first, y); break;
    case 3: layer_block<3>(layer, x, first, y); break;
    case 2: layer_block<2>(layer, x, first, y); break;
    case 1: layer_block<1>(layer, x, first, y); break;
    default: break;
  }
}

// The MLP at one point: x[layers[0].in] -> out[layers.back().out], through two scratch rows of kMaxWidth.
inline void mlp_point(const std::vector<Layer>& layers, const float* x, float* out, float* a, float* b) {
  const float* input = x;
  for (size_t l = 0; l < layers.size(); ++l) {
    float* output = l + 1 == layers.size() ? out : (l % 2 == 0 ? a : b);
    layer_forward(layers[l], input, output);
    input = output;
  }
}

std::vector<Layer> read_layers(at::TensorList weights, at::TensorList biases, int64_t in) {
  TORCH_CHECK(!weights.empty() && weights.size() == biases.size(), "mlp: as many biases as weights, at least one");
  std::vector<Layer> layers;
  for (size_t l = 0; l < weights.size(); ++l) {
    const at::Tensor& w = weights[l];
    const at::Tensor& b = biases[l];
    TORCH_CHECK(w.dim() == 2 && w.is_contiguous() && w.scalar_type() == at::kFloat && w.device().is_cpu() &&
                    w.size(0) == in && w.size(1) % 8 == 0 && w.size(0) <= kMaxWidth && w.size(1) <= kMaxWidth,
                "mlp: layer ", l, " weight must be a contiguous float32 CPU [", in, ", 8k] with 8k <= ", kMaxWidth);
    TORCH_CHECK(b.dim() == 1 && b.is_contiguous() && b.scalar_type() == at::kFloat && b.size(0) == w.size(1),
                "mlp: layer ", l, " bias must be a contiguous float32 [", w.size(1), "]");
    layers.push_back({w.data_ptr<float>(), b.data_ptr<float>(), w.size(0), w.size(1), l + 1 < weights.size()});
    in = w.size(1);
  }
  return layers;
}

// A ReLU MLP (ReLU after every layer but the last) at x [N, in]: [N, out].
at::Tensor mlp(const at::Tensor& x_in, at::TensorList weights, at::TensorList biases) {
  TORCH_CHECK(x_in.dim() == 2 && x_in.scalar_type() == at::kFloat && x_in.device().is_cpu(),
              "mlp: x must be a float32 CPU tensor [N, in]");
  const at::Tensor x = x_in.contiguous();
  const std::vector<Layer> layers = read_layers(weights, biases, x.size(1));
  const int64_t count = x.size(0), in = x.size(1), out_width = layers.back().out;
  at::Tensor out = at::empty({count, out_width}, x.options());
  const float* source = x.data_ptr<float>();
  float* target = out.data_ptr<float>();
  at::parallel_for(0, count, 256, [&](int64_t begin, int64_t end) {
    FlushDenormals flush;
    alignas(32) float a[kMaxWidth], b[kMaxWidth];
    for (int64_t n = begin; n < end; ++n) mlp_point(layers, source + n * in, target + n * out_width, a, b);
  });
  return out;
}

// Per level, the product of its planes' features (levels[sets_per_level...] in order, the coordinates coords
// [P, N, 2] the same for every level), the levels side by side (features [N, L * C]), times `scale` [L * C] if
// given, through the MLP: [N, out]; and the features themselves when `return_features` (else [0, L * C]).
std::tuple<at::Tensor, at::Tensor> plane_mlp(at::TensorList levels, at::IntArrayRef sets_per_level,
                                             const at::Tensor& coords_in, const c10::optional<at::Tensor>& scale_in,
                                             at::TensorList weights, at::TensorList biases, bool return_features) {
  TORCH_CHECK(!sets_per_level.empty(), "plane_mlp needs at least one level");
  const at::Tensor coords = coords_in.contiguous();
  std::vector<std::vector<Plane>> planes(sets_per_level.size());
  std::vector<at::Tensor> copies;
  int64_t first = 0;
  for (size_t l = 0; l < sets_per_level.size(); ++l) {
    const int64_t sets = sets_per_level[l];
    TORCH_CHECK(sets >= 1 && first + sets <= static_cast<int64_t>(levels.size()),
                "plane_mlp: sets_per_level does not match the levels given");
    for (auto& copy : channels_last(levels.slice(first, sets), coords, planes[l])) copies.push_back(copy);
    first += sets;
  }
  TORCH_CHECK(first == static_cast<int64_t>(levels.size()), "plane_mlp: sets_per_level does not match the levels");
  const int64_t channels = levels[0].size(1), num_levels = static_cast<int64_t>(planes.size());
  for (const auto& level : levels) {
    TORCH_CHECK(level.size(1) == channels, "plane_mlp: every level needs the same channel count");
  }
  const int64_t width = num_levels * channels, count = coords.size(1);
  TORCH_CHECK(width <= kMaxWidth, "plane_mlp: at most ", kMaxWidth, " features a point");
  const std::vector<Layer> layers = read_layers(weights, biases, width);
  const float* scale = nullptr;
  at::Tensor scale_tensor;
  if (scale_in.has_value() && scale_in->defined()) {
    scale_tensor = scale_in->contiguous();
    TORCH_CHECK(scale_tensor.dim() == 1 && scale_tensor.size(0) == width && scale_tensor.scalar_type() == at::kFloat,
                "plane_mlp: scale must be float32 [", width, "]");
    scale = scale_tensor.data_ptr<float>();
  }
  const int64_t out_width = layers.back().out;
  at::Tensor out = at::empty({count, out_width}, coords.options());
  at::Tensor features = at::empty({return_features ? count : 0, width}, coords.options());
  const float* uv = coords.data_ptr<float>();
  float* target = out.data_ptr<float>();
  float* kept = return_features ? features.data_ptr<float>() : nullptr;
  at::parallel_for(0, count, 256, [&](int64_t begin, int64_t end) {
    FlushDenormals flush;
    alignas(32) float f[kMaxWidth], a[kMaxWidth], b[kMaxWidth];
    for (int64_t n = begin; n < end; ++n) {
      for (int64_t l = 0; l < num_levels; ++l) {
        const Plane* level = planes[l].data();
        const int64_t count_planes = static_cast<int64_t>(planes[l].size());
        with_channels(channels, [&](auto k) {
          point_product<decltype(k)::value>(level, count_planes, uv, count, n, channels, f + l * channels);
        });
      }
      if (kept != nullptr) std::memcpy(kept + n * width, f, sizeof(float) * width);
      if (scale != nullptr) {
        for (int64_t k = 0; k < width; ++k) f[k] *= scale[k];
      }
      mlp_point(layers, f, target + n * out_width, a, b);
    }
  });
  return {out, features};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(vidnerf, m) {
  m.def("mlp(Tensor x, Tensor[] weights, Tensor[] biases) -> Tensor");
  m.def("plane_mlp(Tensor[] levels, int[] sets_per_level, Tensor coords, Tensor? scale, Tensor[] weights, "
        "Tensor[] biases, bool return_features) -> (Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(vidnerf, CPU, m) {
  m.impl("mlp", &mlp);
  m.impl("plane_mlp", &plane_mlp);
}
