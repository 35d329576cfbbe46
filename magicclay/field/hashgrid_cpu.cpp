// Hash-grid encoding on the CPU: forward, backward and double backward of
// magicclay/field/hashgrid.py in one pass over (level, point) each, with a cell's 8 corners
// kept in registers. The pure-torch path materialises a dozen (levels, points) temporaries
// per corner; here nothing but the outputs is allocated.
//
// The arithmetic follows the torch path (same clamps, cells, corner order and weights; the
// point gradients group the trilinear sums by axis differences), so both paths agree to
// rounding and the torch path stays the oracle in tests (float64 gradchecks cover both).

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>

namespace {

// instant-NGP spatial hash primes (x uses 1), as HASH_PRIMES in hashgrid.py.
constexpr int64_t kPrimeY = 2654435761LL;
constexpr int64_t kPrimeZ = 805459861LL;
constexpr int kCorners = 8;
constexpr int kDefaultFeatures = 2;  // HashGridConfig.features_per_level

template <typename T>
struct Cell {
  int64_t rows[kCorners];
  T factor[3][2];  // (1 - frac, frac) per axis
  T scale[3];      // d(frac)/d(unit point): the resolution, 0 where clamping holds the point

  T weight(int c) const { return factor[0][c & 1] * factor[1][(c >> 1) & 1] * factor[2][(c >> 2) & 1]; }

  void weight_gradient(int c, T out[3]) const {
    const T fx = factor[0][c & 1], fy = factor[1][(c >> 1) & 1], fz = factor[2][(c >> 2) & 1];
    const T sx = (c & 1) ? T(1) : T(-1), sy = ((c >> 1) & 1) ? T(1) : T(-1), sz = ((c >> 2) & 1) ? T(1) : T(-1);
    out[0] = sx * fy * fz;
    out[1] = sy * fx * fz;
    out[2] = sz * fx * fy;
  }

  // Σ_c a_c ∂w_c/∂frac for per-corner values a: the trilinear differences along each axis,
  // a third of the flops of summing the corners' weight gradients.
  void gradient_of(const T a[kCorners], T out[3]) const {
    const T *fx = factor[0], *fy = factor[1], *fz = factor[2];
    out[0] = fy[0] * fz[0] * (a[1] - a[0]) + fy[1] * fz[0] * (a[3] - a[2]) + fy[0] * fz[1] * (a[5] - a[4]) +
             fy[1] * fz[1] * (a[7] - a[6]);
    out[1] = fx[0] * fz[0] * (a[2] - a[0]) + fx[1] * fz[0] * (a[3] - a[1]) + fx[0] * fz[1] * (a[6] - a[4]) +
             fx[1] * fz[1] * (a[7] - a[5]);
    out[2] = fx[0] * fy[0] * (a[4] - a[0]) + fx[1] * fy[0] * (a[5] - a[1]) + fx[0] * fy[1] * (a[6] - a[2]) +
             fx[1] * fy[1] * (a[7] - a[3]);
  }

  // (Σ_c a_c ∇²w_c) v w.r.t. frac: trilinear weights have a zero diagonal, so only the mixed
  // second differences appear.
  void hessian_of_times(const T a[kCorners], const T v[3], T out[3]) const {
    const T *fx = factor[0], *fy = factor[1], *fz = factor[2];
    const T hxy = fz[0] * (a[0] - a[1] - a[2] + a[3]) + fz[1] * (a[4] - a[5] - a[6] + a[7]);
    const T hxz = fy[0] * (a[0] - a[1] - a[4] + a[5]) + fy[1] * (a[2] - a[3] - a[6] + a[7]);
    const T hyz = fx[0] * (a[0] - a[2] - a[4] + a[6]) + fx[1] * (a[1] - a[3] - a[5] + a[7]);
    out[0] = hxy * v[1] + hxz * v[2];
    out[1] = hxy * v[0] + hyz * v[2];
    out[2] = hxz * v[0] + hyz * v[1];
  }
};

struct Layout {
  const int64_t* resolution;
  const int64_t* offset;
  int64_t levels;
  int64_t dense_levels;
  int64_t hash_mask;
};

template <typename T>
__attribute__((always_inline)) inline void make_cell(const T* point, const Layout& layout, int64_t level, Cell<T>& cell) {
  const int64_t r = layout.resolution[level];
  const T rf = static_cast<T>(r);
  int64_t lower[3];
  for (int a = 0; a < 3; ++a) {
    const T u = point[a];
    // Written so that NaN lands on 0: a NaN index would read outside the table.
    const T clamped = u > T(0) ? (u < T(1) ? u : T(1)) : T(0);
    const T position = clamped * rf;
    // position >= 0, so truncation is the floor (and avoids a libm call per axis).
    const int64_t floor = static_cast<int64_t>(position);
    lower[a] = floor < r - 1 ? floor : r - 1;
    const T frac = position - static_cast<T>(lower[a]);
    cell.factor[a][0] = T(1) - frac;
    cell.factor[a][1] = frac;
    cell.scale[a] = (u >= T(0) && u <= T(1)) ? rf : T(0);
  }
  const int64_t offset = layout.offset[level];
  if (level < layout.dense_levels) {
    const int64_t sy = r + 1, sz = (r + 1) * (r + 1);
    const int64_t base = offset + lower[0] + lower[1] * sy + lower[2] * sz;
    #pragma GCC unroll 8
    for (int c = 0; c < kCorners; ++c) {
      cell.rows[c] = base + (c & 1) + ((c >> 1) & 1) * sy + ((c >> 2) & 1) * sz;
    }
  } else {
    const int64_t hx[2] = {lower[0], lower[0] + 1};
    const int64_t hy[2] = {lower[1] * kPrimeY, (lower[1] + 1) * kPrimeY};
    const int64_t hz[2] = {lower[2] * kPrimeZ, (lower[2] + 1) * kPrimeZ};
    #pragma GCC unroll 8
    for (int c = 0; c < kCorners; ++c) {
      cell.rows[c] = ((hx[c & 1] ^ hy[(c >> 1) & 1] ^ hz[(c >> 2) & 1]) & layout.hash_mask) + offset;
    }
  }
}

// The cells of the points a sweep visits, each made kAhead points early with its corner rows
// prefetched (from the table it reads, and the gradient table it adds to): a hashed level's
// corners are random rows of a table far larger than L1, and made one at a time each point
// waits on its own eight loads. Measured at 9k points on one thread: the forward and Jacobian
// forward together in half the time, with the same bits (the arithmetic is unchanged).
constexpr int64_t kAhead = 8;  // a power of two

template <typename T>
class CellRing {
 public:
  CellRing(const T* points, const Layout& layout, int64_t level, int64_t begin, int64_t end, int64_t f,
           const T* read_rows, T* written_rows)
      : points_(points), layout_(layout), level_(level), end_(end), f_(f), read_(read_rows), written_(written_rows) {
    for (int64_t i = begin; i < end && i < begin + kAhead; ++i) fill(i);
  }

  // The cell of point i; call in order over [begin, end).
  Cell<T> take(int64_t i) {
    const Cell<T> cell = slots_[i & (kAhead - 1)];
    if (i + kAhead < end_) fill(i + kAhead);
    return cell;
  }

 private:
  void fill(int64_t i) {
    Cell<T>& cell = slots_[i & (kAhead - 1)];
    make_cell(points_ + 3 * i, layout_, level_, cell);
    for (int c = 0; c < kCorners; ++c) {
      if (read_) __builtin_prefetch(read_ + cell.rows[c] * f_, 0);
      if (written_) __builtin_prefetch(written_ + cell.rows[c] * f_, 1);
    }
  }

  const T* points_;
  const Layout& layout_;
  const int64_t level_, end_, f_;
  const T* read_;
  T* written_;
  Cell<T> slots_[kAhead];
};

// Levels own disjoint table rows and output slices, so they can run on different threads
// without races, and every sum keeps its serial order: results do not depend on the thread
// count. Kernels that accumulate per-point gradients over levels pass parallel = false.
template <typename Body>
void for_each_level(int64_t levels, bool parallel, const Body& body) {
  if (!parallel) {
    for (int64_t level = 0; level < levels; ++level) body(level);
    return;
  }
  at::parallel_for(0, levels, 1, [&](int64_t begin, int64_t end) {
    for (int64_t level = begin; level < end; ++level) body(level);
  });
}

// The forwards write point-major rows, features (N, L, F) and Jacobian (N, 3, L, F), which the
// module views as (N, D) without a copy: a level-by-level sweep over all points would touch a
// point's row once per level, so they sweep blocks of points (each block's rows stay cached
// across its levels); blocks run in parallel, as they write only their own points. The
// backwards read those point-major gradients level by level (measured faster), so each
// table row sums its points' contributions in the points' order.
constexpr int64_t kPointBlock = 512;

template <typename Body>
void for_each_point_block(int64_t n, const Body& body, int64_t levels) {
  at::parallel_for(0, n, kPointBlock, [&](int64_t begin, int64_t end) {
    for (int64_t start = begin; start < end; start += kPointBlock) {
      const int64_t stop = start + kPointBlock < end ? start + kPointBlock : end;
      for (int64_t level = 0; level < levels; ++level) body(level, start, stop);
    }
  });
}

Layout make_layout(const at::Tensor& resolution, const at::Tensor& offset, int64_t dense_levels, int64_t hash_mask) {
  TORCH_CHECK(resolution.device().is_cpu() && resolution.scalar_type() == at::kLong && resolution.is_contiguous(),
              "hashgrid: resolution must be a contiguous cpu int64 tensor");
  TORCH_CHECK(offset.device().is_cpu() && offset.scalar_type() == at::kLong && offset.is_contiguous(),
              "hashgrid: offset must be a contiguous cpu int64 tensor");
  TORCH_CHECK(resolution.numel() == offset.numel(), "hashgrid: resolution and offset differ in length");
  return Layout{resolution.data_ptr<int64_t>(), offset.data_ptr<int64_t>(), resolution.numel(), dense_levels, hash_mask};
}

void check_inputs(const at::Tensor& points, const at::Tensor& table) {
  TORCH_CHECK(points.device().is_cpu() && table.device().is_cpu(), "hashgrid: cpu tensors expected");
  TORCH_CHECK(points.dim() == 2 && points.size(1) == 3, "hashgrid: points must be (N, 3)");
  TORCH_CHECK(table.dim() == 2, "hashgrid: table must be (rows, F)");
  TORCH_CHECK(points.scalar_type() == table.scalar_type(), "hashgrid: points and table dtypes differ");
}

// kF > 0 fixes the feature count at compile time (the default grid has 2), 0 reads it from f_runtime.
template <typename T, int kF>
void forward_kernel(const T* __restrict__ points, const T* __restrict__ table, T* __restrict__ out, int64_t n,
                    int64_t f_runtime, const Layout& layout) {
  const int64_t f = kF > 0 ? kF : f_runtime;
  const int64_t levels = layout.levels;
  for_each_point_block(n, [&](int64_t level, int64_t begin, int64_t end) {
    CellRing<T> ring(points, layout, level, begin, end, f, table, nullptr);
    for (int64_t i = begin; i < end; ++i) {
      const Cell<T> cell = ring.take(i);
      T* o = out + (i * levels + level) * f;
#pragma GCC unroll 8
      for (int c = 0; c < kCorners; ++c) {
        const T w = cell.weight(c);
        const T* row = table + cell.rows[c] * f;
        for (int64_t k = 0; k < f; ++k) o[k] = c == 0 ? w * row[k] : o[k] + w * row[k];
      }
    }
  }, levels);
}

at::Tensor hashgrid_forward(const at::Tensor& points_in, const at::Tensor& table_in, const at::Tensor& resolution,
                            const at::Tensor& offset, int64_t dense_levels, int64_t hash_mask) {
  check_inputs(points_in, table_in);
  const auto layout = make_layout(resolution, offset, dense_levels, hash_mask);
  const auto points = points_in.contiguous();
  const auto table = table_in.contiguous();
  const int64_t n = points.size(0), f = table.size(1);
  auto out = at::empty({n, layout.levels, f}, table.options());
  AT_DISPATCH_FLOATING_TYPES(table.scalar_type(), "hashgrid_forward", [&] {
    const auto kernel = f == kDefaultFeatures ? forward_kernel<scalar_t, kDefaultFeatures> : forward_kernel<scalar_t, 0>;
    kernel(points.data_ptr<scalar_t>(), table.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(), n, f, layout);
  });
  return out;
}

template <typename T, int kF, bool kPoints, bool kTable>
void backward_kernel(const T* __restrict__ points, const T* __restrict__ table, const T* __restrict__ grad_out,
                     T* __restrict__ grad_points, T* __restrict__ grad_table, int64_t n, int64_t f_runtime,
                     const Layout& layout) {
  const int64_t f = kF > 0 ? kF : f_runtime;
  for_each_level(layout.levels, !kPoints, [&](int64_t level) {
    CellRing<T> ring(points, layout, level, 0, n, f, kPoints ? table : nullptr, kTable ? grad_table : nullptr);
    T dots[kCorners], grad_frac[3];
    for (int64_t i = 0; i < n; ++i) {
      const Cell<T> cell = ring.take(i);
      const T* g = grad_out + (i * layout.levels + level) * f;
#pragma GCC unroll 8
      for (int c = 0; c < kCorners; ++c) {
        if (kTable) {
          const T w = cell.weight(c);
          T* row = grad_table + cell.rows[c] * f;
          for (int64_t k = 0; k < f; ++k) row[k] += w * g[k];
        }
        if (kPoints) {
          const T* row = table + cell.rows[c] * f;
          T dot = T(0);
          for (int64_t k = 0; k < f; ++k) dot += row[k] * g[k];
          dots[c] = dot;
        }
      }
      if (kPoints) {
        cell.gradient_of(dots, grad_frac);
        for (int a = 0; a < 3; ++a) grad_points[3 * i + a] += grad_frac[a] * cell.scale[a];
      }
    }
  });
}

// Returns (grad_points, grad_table); an output not wanted is an empty tensor.
std::tuple<at::Tensor, at::Tensor> hashgrid_backward(const at::Tensor& points_in, const at::Tensor& table_in,
                                                     const at::Tensor& grad_out_in, const at::Tensor& resolution,
                                                     const at::Tensor& offset, int64_t dense_levels, int64_t hash_mask,
                                                     bool want_points, bool want_table) {
  check_inputs(points_in, table_in);
  const auto layout = make_layout(resolution, offset, dense_levels, hash_mask);
  const auto points = points_in.contiguous();
  const auto table = table_in.contiguous();
  const auto grad_out = grad_out_in.contiguous();
  const int64_t n = points.size(0), f = table.size(1);
  TORCH_CHECK(grad_out.sizes() == at::IntArrayRef({n, layout.levels, f}), "hashgrid: grad_out must be (N, L, F)");
  auto grad_points = want_points ? at::zeros({n, 3}, table.options()) : at::empty({0}, table.options());
  auto grad_table = want_table ? at::zeros_like(table) : at::empty({0}, table.options());
  AT_DISPATCH_FLOATING_TYPES(table.scalar_type(), "hashgrid_backward", [&] {
    using Kernel = decltype(&backward_kernel<scalar_t, 0, true, true>);
    Kernel kernel;
    if (f == kDefaultFeatures) {
      kernel = want_points ? (want_table ? backward_kernel<scalar_t, kDefaultFeatures, true, true>
                                         : backward_kernel<scalar_t, kDefaultFeatures, true, false>)
                           : backward_kernel<scalar_t, kDefaultFeatures, false, true>;
    } else {
      kernel = want_points ? (want_table ? backward_kernel<scalar_t, 0, true, true> : backward_kernel<scalar_t, 0, true, false>)
                           : backward_kernel<scalar_t, 0, false, true>;
    }
    kernel(points.data_ptr<scalar_t>(), table.data_ptr<scalar_t>(), grad_out.data_ptr<scalar_t>(),
           want_points ? grad_points.data_ptr<scalar_t>() : nullptr, want_table ? grad_table.data_ptr<scalar_t>() : nullptr,
           n, f, layout);
  });
  return {grad_points, grad_table};
}

template <typename T>
struct DoubleBackwardArgs {
  const T* points;
  const T* table;
  const T* grad_out;
  const T* upstream_points;  // (N, 3) or null
  const T* upstream_table;   // (rows, F) or null
  T* d_points;               // (N, 3) or null
  T* d_table;                // (rows, F) or null
  T* d_grad_out;             // (N, L, F) or null
};

template <typename T, int kF>
void double_backward_kernel(const DoubleBackwardArgs<T>& x, int64_t n, int64_t f_runtime, const Layout& layout) {
  const int64_t f = kF > 0 ? kF : f_runtime;
  for_each_level(layout.levels, x.d_points == nullptr, [&](int64_t level) {
    Cell<T> cell;
    T dw[3], upstream_dots[kCorners], feature_dots[kCorners], first[3], second[3];
    for (int64_t i = 0; i < n; ++i) {
      make_cell(x.points + 3 * i, layout, level, cell);
      const T* g = x.grad_out + (i * layout.levels + level) * f;
      T* dg = x.d_grad_out ? x.d_grad_out + (i * layout.levels + level) * f : nullptr;
      T scaled[3] = {T(0), T(0), T(0)};
      if (x.upstream_points) {
        for (int a = 0; a < 3; ++a) scaled[a] = cell.scale[a] * x.upstream_points[3 * i + a];
      }
#pragma GCC unroll 8
      for (int c = 0; c < kCorners; ++c) {
        if (x.upstream_table) {
          const T* up = x.upstream_table + cell.rows[c] * f;
          if (dg) {
            const T w = cell.weight(c);
            for (int64_t k = 0; k < f; ++k) dg[k] += w * up[k];
          }
          T dot = T(0);
          for (int64_t k = 0; k < f; ++k) dot += up[k] * g[k];
          upstream_dots[c] = dot;
        }
        if (x.upstream_points) {
          cell.weight_gradient(c, dw);
          const T directional = dw[0] * scaled[0] + dw[1] * scaled[1] + dw[2] * scaled[2];
          const T* feature = x.table + cell.rows[c] * f;
          if (dg) {
            for (int64_t k = 0; k < f; ++k) dg[k] += directional * feature[k];
          }
          if (x.d_table) {
            T* row = x.d_table + cell.rows[c] * f;
            for (int64_t k = 0; k < f; ++k) row[k] += directional * g[k];
          }
          T dot = T(0);
          for (int64_t k = 0; k < f; ++k) dot += feature[k] * g[k];
          feature_dots[c] = dot;
        }
      }
      if (x.d_points) {
        T d_frac[3] = {T(0), T(0), T(0)};
        if (x.upstream_table) {
          cell.gradient_of(upstream_dots, first);
          for (int a = 0; a < 3; ++a) d_frac[a] += first[a];
        }
        if (x.upstream_points) {
          cell.hessian_of_times(feature_dots, scaled, second);
          for (int a = 0; a < 3; ++a) d_frac[a] += second[a];
        }
        for (int a = 0; a < 3; ++a) x.d_points[3 * i + a] += d_frac[a] * cell.scale[a];
      }
    }
  });
}

// Gradients of (grad_points, grad_table) = backward(points, table, grad_out) given upstream
// gradients on both (an empty upstream means zero). Returns (d_points, d_table, d_grad_out);
// an output not needed is an empty tensor.
std::tuple<at::Tensor, at::Tensor, at::Tensor> hashgrid_double_backward(
    const at::Tensor& points_in, const at::Tensor& table_in, const at::Tensor& grad_out_in,
    const at::Tensor& upstream_points_in, const at::Tensor& upstream_table_in, const at::Tensor& resolution,
    const at::Tensor& offset, int64_t dense_levels, int64_t hash_mask, bool need_points, bool need_table,
    bool need_grad_out) {
  check_inputs(points_in, table_in);
  const auto layout = make_layout(resolution, offset, dense_levels, hash_mask);
  const auto points = points_in.contiguous();
  const auto table = table_in.contiguous();
  const auto grad_out = grad_out_in.contiguous();
  const auto upstream_points = upstream_points_in.contiguous();
  const auto upstream_table = upstream_table_in.contiguous();
  const int64_t n = points.size(0), f = table.size(1);
  const bool has_points = upstream_points.numel() > 0, has_table = upstream_table.numel() > 0;
  TORCH_CHECK(!has_points || upstream_points.sizes() == points.sizes(), "hashgrid: upstream points must be (N, 3)");
  TORCH_CHECK(!has_table || upstream_table.sizes() == table.sizes(), "hashgrid: upstream table must match the table");
  const auto empty = at::empty({0}, table.options());
  auto d_points = need_points ? at::zeros({n, 3}, table.options()) : empty;
  auto d_table = need_table && has_points ? at::zeros_like(table) : empty;
  auto d_grad_out = need_grad_out ? at::zeros_like(grad_out) : empty;
  AT_DISPATCH_FLOATING_TYPES(table.scalar_type(), "hashgrid_double_backward", [&] {
    DoubleBackwardArgs<scalar_t> args{
        points.data_ptr<scalar_t>(),
        table.data_ptr<scalar_t>(),
        grad_out.data_ptr<scalar_t>(),
        has_points ? upstream_points.data_ptr<scalar_t>() : nullptr,
        has_table ? upstream_table.data_ptr<scalar_t>() : nullptr,
        need_points ? d_points.data_ptr<scalar_t>() : nullptr,
        d_table.numel() ? d_table.data_ptr<scalar_t>() : nullptr,
        need_grad_out ? d_grad_out.data_ptr<scalar_t>() : nullptr,
    };
    const auto kernel =
        f == kDefaultFeatures ? double_backward_kernel<scalar_t, kDefaultFeatures> : double_backward_kernel<scalar_t, 0>;
    kernel(args, n, f, layout);
  });
  return {d_points, d_table, d_grad_out};
}

// Features and their Jacobian w.r.t. the unit points in one pass, for normals without a
// backward. Point-major layouts, so that callers reshape without a copy: features (N, L, F),
// jacobian (N, 3, L, F) with [a][l][k] = ∂feature_(l,k)/∂point_a.
template <typename T, int kF>
void jacobian_forward_kernel(const T* __restrict__ points, const T* __restrict__ table, T* __restrict__ out,
                             T* __restrict__ jacobian, int64_t n, int64_t f_runtime, const Layout& layout) {
  const int64_t f = kF > 0 ? kF : f_runtime;
  const int64_t levels = layout.levels;
  for_each_point_block(n, [&](int64_t level, int64_t begin, int64_t end) {
    CellRing<T> ring(points, layout, level, begin, end, f, table, nullptr);
    T weights[kCorners], values[kCorners], gradient[3];
    for (int64_t i = begin; i < end; ++i) {
      const Cell<T> cell = ring.take(i);
#pragma GCC unroll 8
      for (int c = 0; c < kCorners; ++c) weights[c] = cell.weight(c);
      T* o = out + (i * levels + level) * f;
      T* j = jacobian + (i * 3 * levels + level) * f;
      for (int64_t k = 0; k < f; ++k) {
        T sum = T(0);
#pragma GCC unroll 8
        for (int c = 0; c < kCorners; ++c) {
          values[c] = table[cell.rows[c] * f + k];
          sum = c == 0 ? weights[c] * values[c] : sum + weights[c] * values[c];
        }
        o[k] = sum;
        cell.gradient_of(values, gradient);
        for (int a = 0; a < 3; ++a) j[a * levels * f + k] = gradient[a] * cell.scale[a];
      }
    }
  }, levels);
}

std::tuple<at::Tensor, at::Tensor> hashgrid_jacobian_forward(const at::Tensor& points_in, const at::Tensor& table_in,
                                                             const at::Tensor& resolution, const at::Tensor& offset,
                                                             int64_t dense_levels, int64_t hash_mask) {
  check_inputs(points_in, table_in);
  const auto layout = make_layout(resolution, offset, dense_levels, hash_mask);
  const auto points = points_in.contiguous();
  const auto table = table_in.contiguous();
  const int64_t n = points.size(0), f = table.size(1);
  auto out = at::empty({n, layout.levels, f}, table.options());
  auto jacobian = at::empty({n, 3, layout.levels, f}, table.options());
  AT_DISPATCH_FLOATING_TYPES(table.scalar_type(), "hashgrid_jacobian_forward", [&] {
    const auto kernel = f == kDefaultFeatures ? jacobian_forward_kernel<scalar_t, kDefaultFeatures>
                                              : jacobian_forward_kernel<scalar_t, 0>;
    kernel(points.data_ptr<scalar_t>(), table.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(),
           jacobian.data_ptr<scalar_t>(), n, f, layout);
  });
  return {out, jacobian};
}

// Table gradient of (features, jacobian) given upstream gradients on both; the points are
// constants of this op (no gradient flows to them).
template <typename T, int kF>
void jacobian_backward_kernel(const T* __restrict__ points, const T* __restrict__ grad_out,
                              const T* __restrict__ grad_jacobian, T* __restrict__ grad_table, int64_t n,
                              int64_t f_runtime, const Layout& layout) {
  const int64_t f = kF > 0 ? kF : f_runtime;
  const int64_t levels = layout.levels, stride = levels * f;
  for_each_level(levels, true, [&](int64_t level) {
    CellRing<T> ring(points, layout, level, 0, n, f, nullptr, grad_table);
    T dw[3];
    for (int64_t i = 0; i < n; ++i) {
      const Cell<T> cell = ring.take(i);
      const T* g = grad_out + (i * levels + level) * f;
      const T* gj = grad_jacobian + (i * 3 * levels + level) * f;
#pragma GCC unroll 8
      for (int c = 0; c < kCorners; ++c) {
        const T w = cell.weight(c);
        cell.weight_gradient(c, dw);
        for (int a = 0; a < 3; ++a) dw[a] *= cell.scale[a];
        T* row = grad_table + cell.rows[c] * f;
        for (int64_t k = 0; k < f; ++k) {
          row[k] += w * g[k] + dw[0] * gj[k] + dw[1] * gj[stride + k] + dw[2] * gj[2 * stride + k];
        }
      }
    }
  });
}

at::Tensor hashgrid_jacobian_backward(const at::Tensor& points_in, const at::Tensor& table, const at::Tensor& grad_out_in,
                                      const at::Tensor& grad_jacobian_in, const at::Tensor& resolution,
                                      const at::Tensor& offset, int64_t dense_levels, int64_t hash_mask) {
  check_inputs(points_in, table);
  const auto layout = make_layout(resolution, offset, dense_levels, hash_mask);
  const auto points = points_in.contiguous();
  const auto grad_out = grad_out_in.contiguous();
  const auto grad_jacobian = grad_jacobian_in.contiguous();
  const int64_t n = points.size(0), f = table.size(1);
  TORCH_CHECK(grad_out.sizes() == at::IntArrayRef({n, layout.levels, f}), "hashgrid: grad_out must be (N, L, F)");
  TORCH_CHECK(grad_jacobian.sizes() == at::IntArrayRef({n, 3, layout.levels, f}),
              "hashgrid: grad_jacobian must be (N, 3, L, F)");
  auto grad_table = at::zeros_like(table);
  AT_DISPATCH_FLOATING_TYPES(table.scalar_type(), "hashgrid_jacobian_backward", [&] {
    const auto kernel = f == kDefaultFeatures ? jacobian_backward_kernel<scalar_t, kDefaultFeatures>
                                              : jacobian_backward_kernel<scalar_t, 0>;
    kernel(points.data_ptr<scalar_t>(), grad_out.data_ptr<scalar_t>(), grad_jacobian.data_ptr<scalar_t>(),
           grad_table.data_ptr<scalar_t>(), n, f, layout);
  });
  return grad_table;
}

}  // namespace

TORCH_LIBRARY(magicclay_hashgrid, m) {
  m.def("forward(Tensor points, Tensor table, Tensor resolution, Tensor offset, int dense_levels, int hash_mask) -> Tensor");
  m.def("backward(Tensor points, Tensor table, Tensor grad_out, Tensor resolution, Tensor offset, int dense_levels, "
        "int hash_mask, bool want_points, bool want_table) -> (Tensor, Tensor)");
  m.def("double_backward(Tensor points, Tensor table, Tensor grad_out, Tensor upstream_points, Tensor upstream_table, "
        "Tensor resolution, Tensor offset, int dense_levels, int hash_mask, bool need_points, bool need_table, "
        "bool need_grad_out) -> (Tensor, Tensor, Tensor)");
  m.def("jacobian_forward(Tensor points, Tensor table, Tensor resolution, Tensor offset, int dense_levels, "
        "int hash_mask) -> (Tensor, Tensor)");
  m.def("jacobian_backward(Tensor points, Tensor table, Tensor grad_out, Tensor grad_jacobian, Tensor resolution, "
        "Tensor offset, int dense_levels, int hash_mask) -> Tensor");
}

TORCH_LIBRARY_IMPL(magicclay_hashgrid, CPU, m) {
  m.impl("forward", &hashgrid_forward);
  m.impl("backward", &hashgrid_backward);
  m.impl("double_backward", &hashgrid_double_backward);
  m.impl("jacobian_forward", &hashgrid_jacobian_forward);
  m.impl("jacobian_backward", &hashgrid_jacobian_backward);
}
