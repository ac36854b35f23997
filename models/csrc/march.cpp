// The CPU march behind models/rendering.py's OccupancyRenderer: rays step through an occupancy grid in equal
// steps and the occupied samples come back packed, a bounded number per ray at a time.
//
// Same samples as the renderer's tensor march, to the bit: the step's ray parameter, the point and its cell are
// computed with the same float32 operations in the same order (t = t_enter + (step + offset) * dt, point =
// origin + t * direction, cell = floor((point - lo) / (hi - lo) * resolution)). The library is compiled with
// -ffp-contract=off, so no multiply-add is fused into one rounding. What it saves is the bookkeeping: the tensor
// march spends most of its time building, indexing and compacting [rays, steps] tensors, about half of a
// 400x400 render; here each ray is one loop.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <optional>
#include <tuple>

namespace {

// The cell along one axis of a point whose coordinate there is `normalized` = (x - lo) / (hi - lo): as the tensor
// code's (normalized * resolution).long() (a truncation), clamped into [0, resolution - 1].
inline int64_t cell_along(float normalized, float cells, int64_t resolution) {
  const float at_cells = normalized * cells;
  const int64_t i = static_cast<int64_t>(at_cells);
  return i < 0 ? 0 : (i > resolution - 1 ? resolution - 1 : i);
}

// For each ray rays[a], march from step first_step[a] while step < total_steps and t < t_exit, and keep at most
// budget samples whose point is inside the box and in an occupied cell of the ray's time bin. With skip_factor
// > 0, a block of skip_block steps (starting at a multiple of it) whose middle lies in an empty block of the
// coarse grid (skip_factor^3 cells and their neighbours, OccupancyGrid.coarse_occupied) is passed over whole, as
// the tensor march does: none of its steps can be in an occupied cell. With a density grid (`density`, the grid's
// [time_bins, R, R, R] per-cell densities; undefined for none), a ray's round also ends `slack` kept samples after
// the one where its optical depth so far (depth[a]) and that predicted from the cells' densities of its kept
// samples (density * step_size each) reach stop_depth: a round's samples stay a prefix of the same steps, and a
// prediction that came too soon only costs the ray another round (it is not done). Returns the
// packed samples (rows: the ray of each [M], t [M], points [M, 3]; ray by ray, in order along each) and for
// every marching ray the step to go on from and whether it is done (out of steps, or past t_exit).
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> march_occupied(
    const at::Tensor& origins_in, const at::Tensor& directions_in, const at::Tensor& t_enter_in,
    const at::Tensor& t_exit_in, const at::Tensor& dt_in, const at::Tensor& offset_in, const at::Tensor& rays_in,
    const at::Tensor& first_step_in, const at::Tensor& bins_in, const at::Tensor& occupied_in,
    const at::Tensor& aabb_in, int64_t total_steps, int64_t budget, const at::Tensor& coarse_in, int64_t skip_factor,
    int64_t skip_block, const std::optional<at::Tensor>& density_in, const std::optional<at::Tensor>& depth_in,
    double stop_depth, double step_size, int64_t slack) {
  TORCH_CHECK(origins_in.scalar_type() == at::kFloat && directions_in.scalar_type() == at::kFloat,
              "march_occupied: rays must be float32");
  TORCH_CHECK(occupied_in.dim() == 4 && occupied_in.scalar_type() == at::kBool,
              "march_occupied: occupied must be a bool [time_bins, R, R, R] grid");
  TORCH_CHECK(budget > 0, "march_occupied: budget must be positive");
  TORCH_CHECK(skip_factor == 0 || (skip_block > 0 && coarse_in.dim() == 4 && coarse_in.scalar_type() == at::kBool),
              "march_occupied: skipping needs a bool [time_bins, B, B, B] coarse grid and a positive block");
  const at::Tensor origins = origins_in.contiguous(), directions = directions_in.contiguous();
  const at::Tensor t_enter = t_enter_in.contiguous(), t_exit = t_exit_in.contiguous();
  const at::Tensor dt = dt_in.contiguous(), offset = offset_in.contiguous();
  const at::Tensor rays = rays_in.to(at::kLong).contiguous(), first_step = first_step_in.to(at::kLong).contiguous();
  const at::Tensor bins = bins_in.to(at::kLong).contiguous(), occupied = occupied_in.contiguous();
  const at::Tensor aabb = aabb_in.to(at::kFloat).contiguous();
  const int64_t marching = rays.size(0), resolution = occupied.size(1);
  TORCH_CHECK(occupied.size(2) == resolution && occupied.size(3) == resolution,
              "march_occupied: the grid must be cubic");
  TORCH_CHECK(first_step.size(0) == marching && bins.size(0) == marching,
              "march_occupied: rays, first_step and bins must have one entry per marching ray");

  const bool predict = density_in.has_value() && density_in->defined();
  TORCH_CHECK(!predict || (density_in->sizes() == occupied.sizes() && density_in->scalar_type() == at::kFloat &&
                           depth_in.has_value() && depth_in->size(0) == marching && slack >= 0),
              "march_occupied: predicting needs float32 densities shaped as the grid, a depth per marching ray and "
              "a slack >= 0");
  const at::Tensor densities = predict ? density_in->contiguous() : at::Tensor();
  const at::Tensor depths = predict ? depth_in->to(at::kFloat).contiguous() : at::Tensor();
  const float* cell_density = predict ? densities.data_ptr<float>() : nullptr;
  const float* depth = predict ? depths.data_ptr<float>() : nullptr;
  const float stop = static_cast<float>(stop_depth), step_length = static_cast<float>(step_size);

  const float* o = origins.data_ptr<float>();
  const float* d = directions.data_ptr<float>();
  const float* enter = t_enter.data_ptr<float>();
  const float* exit = t_exit.data_ptr<float>();
  const float* step_dt = dt.data_ptr<float>();
  const float* off = offset.data_ptr<float>();
  const int64_t* ray = rays.data_ptr<int64_t>();
  const int64_t* first = first_step.data_ptr<int64_t>();
  const int64_t* bin = bins.data_ptr<int64_t>();
  const bool* grid = occupied.data_ptr<bool>();
  const float* box = aabb.data_ptr<float>();
  float lo[3], extent[3];
  for (int k = 0; k < 3; ++k) {
    lo[k] = box[k];
    extent[k] = box[3 + k] - box[k];  // as the tensor code's (aabb[1] - aabb[0]), in float32
  }
  const float cells = static_cast<float>(resolution);
  const at::Tensor coarse_grid = skip_factor > 0 ? coarse_in.contiguous() : coarse_in;
  const bool* coarse = skip_factor > 0 ? coarse_grid.data_ptr<bool>() : nullptr;
  const int64_t coarse_size = skip_factor > 0 ? coarse_grid.size(1) : 0;
  const int64_t coarse_per_bin = coarse_size * coarse_size * coarse_size;
  const float half_block = static_cast<float>(skip_block) / 2.0f;
  const int64_t per_bin = resolution * resolution * resolution;

  // one pass into [marching, budget] slots, then packed
  at::Tensor slot_t = at::empty({marching, budget}, origins.options());
  at::Tensor slot_p = at::empty({marching, budget, 3}, origins.options());
  at::Tensor counts = at::empty({marching}, rays.options());
  at::Tensor next = at::empty({marching}, rays.options());
  at::Tensor done = at::empty({marching}, occupied.options());
  float* st = slot_t.data_ptr<float>();
  float* sp = slot_p.data_ptr<float>();
  int64_t* count = counts.data_ptr<int64_t>();
  int64_t* next_step = next.data_ptr<int64_t>();
  bool* finished = done.data_ptr<bool>();

  at::parallel_for(0, marching, 256, [&](int64_t begin, int64_t end) {
    for (int64_t a = begin; a < end; ++a) {
      const int64_t r = ray[a];
      const float* ro = o + r * 3;
      const float* rd = d + r * 3;
      const float te = enter[r], tx = exit[r], h = step_dt[r], u = off[r];
      const bool* cells_of_bin = grid + bin[a] * per_bin;
      const bool* blocks_of_bin = skip_factor > 0 ? coarse + bin[a] * coarse_per_bin : nullptr;
      const float* density_of_bin = predict ? cell_density + bin[a] * per_bin : nullptr;
      float predicted = predict ? depth[a] : 0.0f;  // optical depth so far, then predicted along the round
      int64_t step = first[a], kept = 0, limit = budget;
      bool out = false, ending = false;
      while (kept < limit) {
        if (step >= total_steps) {
          out = true;
          break;
        }
        if (blocks_of_bin != nullptr && step % skip_block == 0) {  // a block's first step: is anything near?
          const float middle = te + (static_cast<float>(step) + half_block) * h;
          int64_t block_index[3];
          for (int k = 0; k < 3; ++k) {
            const float normalized = (ro[k] + middle * rd[k] - lo[k]) / extent[k];
            block_index[k] = cell_along(normalized, cells, resolution) / skip_factor;
          }
          if (!blocks_of_bin[(block_index[0] * coarse_size + block_index[1]) * coarse_size + block_index[2]]) {
            step += skip_block;  // nothing occupied within skip_factor cells of any of its steps
            continue;
          }
        }
        const float shift = static_cast<float>(step) + u;
        const float scaled = shift * h;
        const float t = te + scaled;
        if (!(t < tx)) {
          out = true;
          break;
        }
        float p[3];
        bool inside = true;
        int64_t index[3];
        for (int k = 0; k < 3; ++k) {
          const float along = t * rd[k];
          p[k] = ro[k] + along;
          const float normalized = (p[k] - lo[k]) / extent[k];
          inside = inside && normalized >= 0.0f && normalized < 1.0f;
          index[k] = cell_along(normalized, cells, resolution);
        }
        const int64_t cell = (index[0] * resolution + index[1]) * resolution + index[2];
        if (inside && cells_of_bin[cell]) {
          st[a * budget + kept] = t;
          float* slot = sp + (a * budget + kept) * 3;
          slot[0] = p[0], slot[1] = p[1], slot[2] = p[2];
          ++kept;
          if (predict && !ending) {
            const float sigma = density_of_bin[cell];  // < 0 for a cell never probed: nothing predicted
            predicted += (sigma > 0.0f ? sigma : 0.0f) * step_length;
            ending = predicted >= stop;
            if (ending) limit = kept + slack < budget ? kept + slack : budget;
          }
        }
        ++step;
      }
      count[a] = kept;
      next_step[a] = step;
      finished[a] = out || step >= total_steps;
    }
  });

  int64_t total = 0;
  std::vector<int64_t> start(marching);
  for (int64_t a = 0; a < marching; ++a) {
    start[a] = total;
    total += count[a];
  }
  at::Tensor rows = at::empty({total}, rays.options());
  at::Tensor t_out = at::empty({total}, origins.options());
  at::Tensor points = at::empty({total, 3}, origins.options());
  int64_t* row = rows.data_ptr<int64_t>();
  float* tp = t_out.data_ptr<float>();
  float* pp = points.data_ptr<float>();
  at::parallel_for(0, marching, 1024, [&](int64_t begin, int64_t end) {
    for (int64_t a = begin; a < end; ++a) {
      for (int64_t k = 0; k < count[a]; ++k) {
        const int64_t m = start[a] + k;
        row[m] = ray[a];
        tp[m] = st[a * budget + k];
        for (int c = 0; c < 3; ++c) pp[m * 3 + c] = sp[(a * budget + k) * 3 + c];
      }
    }
  });
  return {rows, t_out, points, next, done};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(vidnerf, m) {
  m.def("march_occupied(Tensor origins, Tensor directions, Tensor t_enter, Tensor t_exit, Tensor dt, "
        "Tensor offset, Tensor rays, Tensor first_step, Tensor bins, Tensor occupied, Tensor aabb, "
        "int total_steps, int budget, Tensor coarse, int skip_factor, int skip_block, Tensor? density, "
        "Tensor? depth, float stop_depth, float step_size, int slack) "
        "-> (Tensor, Tensor, Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(vidnerf, CPU, m) {
  m.impl("march_occupied", &march_occupied);
}
