// The deformable attention core of the paper's Eq. 3 as a compiled CPU kernel: the "compiled" core
// of voxformer_edu/attention_core.py, loaded by voxformer_edu/ops/compiled.py (Eq. 3 and its
// conventions are written out in attention_core.deformable_attention_core_reference). One loop over
// the points of every (sample, head): each point reads the 2^dims cells around it, so nothing of
// size (points x channels) is ever stored.
//
//   value      (N, S, M, D)          L maps, each flattened (2D: row-major, 3D: x-major), concatenated
//   shapes     (L, dims) int64       (H, W) per 2D map, (X, Y, Z) per 3D volume
//   starts     (L,) int64            first row of each map in value
//   locations  (N, Lq, M, L, P, dims) normalised points: 2D (x along W, y along H), 3D (x, y, z)
//   weights    (N, Lq, M, L, P)      A
//   out        (N, Lq, M, D)
//
// Cell i of a map n wide is centred at (i + 0.5) / n (align_corners=False), the map is zero
// outside. Both passes work one (sample, head) block per thread on a contiguous copy of the
// head's rows (a corner read touches D consecutive numbers); the backward pass sums the gradient
// of value in that block's own table, in query order, so it is deterministic with no atomics at
// any thread count.

#include <torch/extension.h>

#include <ATen/Parallel.h>
#include <cmath>
#include <vector>

namespace {

template <typename scalar_t, int DIMS>
struct Point {
  // For one normalised point on one map: the cells and interpolation weights of its corners.
  int64_t cell[1 << DIMS];   // row of each corner in the map, -1 when off the map
  scalar_t w[1 << DIMS];     // interpolation weight of each corner
  scalar_t frac[DIMS];       // position between the lower and the upper corner along each axis
  bool any;                  // some corner is on the map

  Point(const scalar_t* loc, const int64_t* size, const int64_t* stride) {
    int64_t low[DIMS];
    any = true;
    for (int a = 0; a < DIMS; ++a) {
      scalar_t c = loc[a] * static_cast<scalar_t>(size[a]) - scalar_t(0.5);
      if (!(c >= scalar_t(-1)) || !(c < static_cast<scalar_t>(size[a]))) {  // also NaN: no corner on the map
        any = false;
        c = scalar_t(0);
      }
      scalar_t f = std::floor(c);
      low[a] = static_cast<int64_t>(f);
      frac[a] = c - f;
    }
    for (int k = 0; k < (1 << DIMS); ++k) {
      scalar_t weight = scalar_t(1);
      int64_t row = 0;
      bool on = any;
      for (int a = 0; a < DIMS; ++a) {
        const int bit = (k >> (DIMS - 1 - a)) & 1;  // the first axis is the most significant bit
        const int64_t i = low[a] + bit;
        on = on && i >= 0 && i < size[a];
        weight *= bit ? frac[a] : scalar_t(1) - frac[a];
        row += i * stride[a];
      }
      cell[k] = on ? row : -1;
      w[k] = weight;
    }
  }

  // d w_k / d frac_a
  scalar_t slope(int k, int a) const {
    scalar_t d = ((k >> (DIMS - 1 - a)) & 1) ? scalar_t(1) : scalar_t(-1);
    for (int b = 0; b < DIMS; ++b) {
      if (b != a) d *= ((k >> (DIMS - 1 - b)) & 1) ? frac[b] : scalar_t(1) - frac[b];
    }
    return d;
  }
};

// Per map: its size along each location axis and the row stride of each.
template <int DIMS>
void map_geometry(const int64_t* shape, int64_t* size, int64_t* stride) {
  if (DIMS == 2) {  // shape (H, W); location (x, y): x along W (stride 1), y along H (stride W)
    size[0] = shape[1], size[1] = shape[0];
    stride[0] = 1, stride[1] = shape[1];
  } else {  // shape (X, Y, Z), x-major
    size[0] = shape[0], size[1] = shape[1], size[2] = shape[2];
    stride[0] = shape[1] * shape[2], stride[1] = shape[2], stride[2] = 1;
  }
}

// The rows of one (sample, head) block as a contiguous (S, D) table: a corner read then touches
// D consecutive numbers instead of D numbers every M * D.
template <typename scalar_t>
void head_table(const scalar_t* v, int64_t n, int64_t m, int64_t S, int64_t M, int64_t D, scalar_t* table) {
  const scalar_t* src = v + (n * S * M + m) * D;
  for (int64_t r = 0; r < S; ++r)
    for (int64_t d = 0; d < D; ++d) table[r * D + d] = src[r * M * D + d];
}

template <typename scalar_t, int DIMS>
void forward_kernel(const torch::Tensor& value, const torch::Tensor& shapes, const torch::Tensor& starts,
                    const torch::Tensor& locations, const torch::Tensor& weights, torch::Tensor& out) {
  const int64_t N = value.size(0), S = value.size(1), M = value.size(2), D = value.size(3);
  const int64_t Lq = locations.size(1), L = locations.size(3), P = locations.size(4);
  const scalar_t* v = value.data_ptr<scalar_t>();
  const scalar_t* loc = locations.data_ptr<scalar_t>();
  const scalar_t* att = weights.data_ptr<scalar_t>();
  const int64_t* shp = shapes.data_ptr<int64_t>();
  const int64_t* st = starts.data_ptr<int64_t>();
  scalar_t* o = out.data_ptr<scalar_t>();
  at::parallel_for(0, N * M, 1, [&](int64_t begin, int64_t end) {
    std::vector<scalar_t> table(S * D);
    for (int64_t nm = begin; nm < end; ++nm) {
      const int64_t n = nm / M, m = nm % M;
      head_table(v, n, m, S, M, D, table.data());
      for (int64_t q = 0; q < Lq; ++q) {
        const int64_t nq = n * Lq + q;
        scalar_t* acc = o + (nq * M + m) * D;
        for (int64_t l = 0; l < L; ++l) {
          int64_t size[DIMS], stride[DIMS];
          map_geometry<DIMS>(shp + l * DIMS, size, stride);
          const scalar_t* map = table.data() + st[l] * D;  // row r at map + r * D
          for (int64_t p = 0; p < P; ++p) {
            const int64_t point = (((nq * M + m) * L + l) * P + p);
            const Point<scalar_t, DIMS> pt(loc + point * DIMS, size, stride);
            if (!pt.any) continue;
            const scalar_t a = att[point];
            for (int k = 0; k < (1 << DIMS); ++k) {
              if (pt.cell[k] < 0) continue;
              const scalar_t w = a * pt.w[k];
              const scalar_t* row = map + pt.cell[k] * D;
              for (int64_t d = 0; d < D; ++d) acc[d] += w * row[d];
            }
          }
        }
      }
    }
  });
}

template <typename scalar_t, int DIMS>
void backward_kernel(const torch::Tensor& grad_out, const torch::Tensor& value, const torch::Tensor& shapes,
                     const torch::Tensor& starts, const torch::Tensor& locations, const torch::Tensor& weights,
                     torch::Tensor& grad_value, torch::Tensor& grad_locations, torch::Tensor& grad_weights) {
  const int64_t N = value.size(0), S = value.size(1), M = value.size(2), D = value.size(3);
  const int64_t Lq = locations.size(1), L = locations.size(3), P = locations.size(4);
  const scalar_t* v = value.data_ptr<scalar_t>();
  const scalar_t* g = grad_out.data_ptr<scalar_t>();
  const scalar_t* loc = locations.data_ptr<scalar_t>();
  const scalar_t* att = weights.data_ptr<scalar_t>();
  const int64_t* shp = shapes.data_ptr<int64_t>();
  const int64_t* st = starts.data_ptr<int64_t>();
  scalar_t* gv = grad_value.data_ptr<scalar_t>();
  scalar_t* gl = grad_locations.data_ptr<scalar_t>();
  scalar_t* ga = grad_weights.data_ptr<scalar_t>();
  // One (sample, head) block per task: it alone writes its columns of grad_value, in query order.
  at::parallel_for(0, N * M, 1, [&](int64_t begin, int64_t end) {
    std::vector<scalar_t> dots(1 << DIMS), table(S * D), grad_table(S * D);
    for (int64_t nm = begin; nm < end; ++nm) {
      const int64_t n = nm / M, m = nm % M;
      head_table(v, n, m, S, M, D, table.data());
      std::fill(grad_table.begin(), grad_table.end(), scalar_t(0));
      for (int64_t q = 0; q < Lq; ++q) {
        const int64_t nq = n * Lq + q;
        const scalar_t* gq = g + (nq * M + m) * D;
        for (int64_t l = 0; l < L; ++l) {
          int64_t size[DIMS], stride[DIMS];
          map_geometry<DIMS>(shp + l * DIMS, size, stride);
          const int64_t base = st[l] * D;
          for (int64_t p = 0; p < P; ++p) {
            const int64_t point = (((nq * M + m) * L + l) * P + p);
            const Point<scalar_t, DIMS> pt(loc + point * DIMS, size, stride);
            scalar_t* gloc = gl + point * DIMS;
            for (int a = 0; a < DIMS; ++a) gloc[a] = scalar_t(0);
            ga[point] = scalar_t(0);
            if (!pt.any) continue;
            const scalar_t A = att[point];
            scalar_t sample_dot = scalar_t(0);
            for (int k = 0; k < (1 << DIMS); ++k) {
              dots[k] = scalar_t(0);
              if (pt.cell[k] < 0) continue;
              const int64_t offset = base + pt.cell[k] * D;
              const scalar_t* row = table.data() + offset;
              scalar_t* grow = grad_table.data() + offset;
              const scalar_t w = A * pt.w[k];
              scalar_t dot = scalar_t(0);
              for (int64_t d = 0; d < D; ++d) {
                dot += gq[d] * row[d];
                grow[d] += w * gq[d];
              }
              dots[k] = dot;
              sample_dot += pt.w[k] * dot;
            }
            ga[point] = sample_dot;
            for (int a = 0; a < DIMS; ++a) {
              scalar_t s = scalar_t(0);
              for (int k = 0; k < (1 << DIMS); ++k) s += pt.slope(k, a) * dots[k];
              gloc[a] = A * s * static_cast<scalar_t>(size[a]);
            }
          }
        }
      }
      scalar_t* dst = gv + (n * S * M + m) * D;  // the block's gradient back into (N, S, M, D)
      for (int64_t r = 0; r < S; ++r)
        for (int64_t d = 0; d < D; ++d) dst[r * M * D + d] = grad_table[r * D + d];
    }
  });
}

void check(const torch::Tensor& value, const torch::Tensor& shapes, const torch::Tensor& starts,
           const torch::Tensor& locations, const torch::Tensor& weights) {
  TORCH_CHECK(value.device().is_cpu() && locations.device().is_cpu() && weights.device().is_cpu(),
              "the compiled deformable-attention core runs on the CPU");
  TORCH_CHECK(value.is_contiguous() && locations.is_contiguous() && weights.is_contiguous(),
              "the compiled core needs contiguous tensors");
  TORCH_CHECK(value.scalar_type() == locations.scalar_type() && value.scalar_type() == weights.scalar_type(),
              "value, locations and weights must share one dtype");
  TORCH_CHECK(shapes.scalar_type() == torch::kInt64 && starts.scalar_type() == torch::kInt64,
              "shapes and starts must be int64");
}

torch::Tensor forward(torch::Tensor value, torch::Tensor shapes, torch::Tensor starts, torch::Tensor locations,
                      torch::Tensor weights) {
  check(value, shapes, starts, locations, weights);
  const int64_t dims = locations.size(5);
  auto out = torch::zeros({value.size(0), locations.size(1), value.size(2), value.size(3)}, value.options());
  AT_DISPATCH_FLOATING_TYPES(value.scalar_type(), "deformable_core_forward", [&] {
    if (dims == 2) forward_kernel<scalar_t, 2>(value, shapes, starts, locations, weights, out);
    else forward_kernel<scalar_t, 3>(value, shapes, starts, locations, weights, out);
  });
  return out;
}

std::vector<torch::Tensor> backward(torch::Tensor grad_out, torch::Tensor value, torch::Tensor shapes,
                                    torch::Tensor starts, torch::Tensor locations, torch::Tensor weights) {
  check(value, shapes, starts, locations, weights);
  grad_out = grad_out.contiguous();
  const int64_t dims = locations.size(5);
  auto grad_value = torch::empty_like(value);  // every block writes all of its part
  auto grad_locations = torch::empty_like(locations);
  auto grad_weights = torch::empty_like(weights);
  AT_DISPATCH_FLOATING_TYPES(value.scalar_type(), "deformable_core_backward", [&] {
    if (dims == 2)
      backward_kernel<scalar_t, 2>(grad_out, value, shapes, starts, locations, weights, grad_value, grad_locations,
                                   grad_weights);
    else
      backward_kernel<scalar_t, 3>(grad_out, value, shapes, starts, locations, weights, grad_value, grad_locations,
                                   grad_weights);
  });
  return {grad_value, grad_locations, grad_weights};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "Eq. 3 forward (CPU)");
  m.def("backward", &backward, "Eq. 3 backward (CPU): grad of value, locations, weights");
}
