// Trilinear reads of a dense grid at points on the CPU: torch's grid_sample (3-D, bilinear,
// border padding, corners aligned) for a batch of one, with the same arithmetic in the same
// order (so the same bits), and each point's corners prefetched a few points ahead. The
// grids read this way (the residual weight, the bias SDF's cache) are megabytes, and the
// volume render's points come in rays whose samples stride across them.

#include <ATen/ATen.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>

namespace {

constexpr int64_t kAhead = 8;  // a power of two

template <typename T>
struct Corners {
  int64_t x, y, z;  // the lower corner's indices
  T ix, iy, iz;     // the source coordinates
};

// grid_sample's source index with corners aligned and border padding.
template <typename T>
inline T source_index(T coord, int64_t size) {
  const T unnormalized = ((coord + 1) / 2) * (size - 1);
  return std::min(static_cast<T>(size - 1), std::max(unnormalized, static_cast<T>(0)));
}

template <typename T>
void trilinear_kernel(const T* grid, const int64_t* size, const int64_t* stride, int64_t channels,
                      const T* where, T* out, int64_t n) {
  const int64_t D = size[0], H = size[1], W = size[2];
  const int64_t sC = stride[0], sD = stride[1], sH = stride[2], sW = stride[3];
  Corners<T> ring[kAhead];
  auto fill = [&](int64_t i) {
    Corners<T>& c = ring[i & (kAhead - 1)];
    c.ix = source_index(where[3 * i], W);
    c.iy = source_index(where[3 * i + 1], H);
    c.iz = source_index(where[3 * i + 2], D);
    c.x = static_cast<int64_t>(std::floor(c.ix));
    c.y = static_cast<int64_t>(std::floor(c.iy));
    c.z = static_cast<int64_t>(std::floor(c.iz));
    const T* base = grid + c.z * sD + c.y * sH + c.x * sW;
    __builtin_prefetch(base);
    __builtin_prefetch(base + sH);
    __builtin_prefetch(base + sD);
    __builtin_prefetch(base + sD + sH);
  };
  for (int64_t i = 0; i < n && i < kAhead; ++i) fill(i);
  for (int64_t i = 0; i < n; ++i) {
    const Corners<T> c = ring[i & (kAhead - 1)];
    if (i + kAhead < n) fill(i + kAhead);
    const T ix = c.ix, iy = c.iy, iz = c.iz;
    const int64_t x0 = c.x, y0 = c.y, z0 = c.z, x1 = x0 + 1, y1 = y0 + 1, z1 = z0 + 1;
    // grid_sample's corner weights, each product in its order (t: z0, b: z1; n: y0, s: y1; w: x0, e: x1).
    const T tnw = (x1 - ix) * (y1 - iy) * (z1 - iz);
    const T tne = (ix - x0) * (y1 - iy) * (z1 - iz);
    const T tsw = (x1 - ix) * (iy - y0) * (z1 - iz);
    const T tse = (ix - x0) * (iy - y0) * (z1 - iz);
    const T bnw = (x1 - ix) * (y1 - iy) * (iz - z0);
    const T bne = (ix - x0) * (y1 - iy) * (iz - z0);
    const T bsw = (x1 - ix) * (iy - y0) * (iz - z0);
    const T bse = (ix - x0) * (iy - y0) * (iz - z0);
    // Clamped coordinates keep the lower corner inside; the upper one may be one past the end.
    const bool ex = x1 < W, sy = y1 < H, bz = z1 < D;
    const int64_t w0 = x0 * sW, w1 = x1 * sW, n0 = y0 * sH, n1 = y1 * sH, t0 = z0 * sD, t1 = z1 * sD;
    for (int64_t k = 0; k < channels; ++k) {
      const T* g = grid + k * sC;
      T value = static_cast<T>(0);
      value += g[t0 + n0 + w0] * tnw;
      if (ex) value += g[t0 + n0 + w1] * tne;
      if (sy) value += g[t0 + n1 + w0] * tsw;
      if (ex && sy) value += g[t0 + n1 + w1] * tse;
      if (bz) value += g[t1 + n0 + w0] * bnw;
      if (bz && ex) value += g[t1 + n0 + w1] * bne;
      if (bz && sy) value += g[t1 + n1 + w0] * bsw;
      if (bz && ex && sy) value += g[t1 + n1 + w1] * bse;
      out[k * n + i] = value;
    }
  }
}

// grid (1, C, D, H, W) in any memory format, where (N, 3) as (x, y, z) in [-1, 1] -> (C, N).
at::Tensor trilinear(const at::Tensor& grid, const at::Tensor& where_in) {
  TORCH_CHECK(grid.device().is_cpu() && where_in.device().is_cpu(), "trilinear: cpu tensors expected");
  TORCH_CHECK(grid.dim() == 5 && grid.size(0) == 1, "trilinear: grid must be (1, C, D, H, W)");
  TORCH_CHECK(where_in.dim() == 2 && where_in.size(1) == 3, "trilinear: points must be (N, 3)");
  TORCH_CHECK(grid.scalar_type() == where_in.scalar_type(), "trilinear: grid and points dtypes differ");
  TORCH_CHECK(grid.size(2) > 0 && grid.size(3) > 0 && grid.size(4) > 0, "trilinear: the grid has an empty dimension");
  const auto where = where_in.contiguous();
  const int64_t channels = grid.size(1), n = where.size(0);
  const int64_t size[3] = {grid.size(2), grid.size(3), grid.size(4)};
  const int64_t stride[4] = {grid.stride(1), grid.stride(2), grid.stride(3), grid.stride(4)};
  auto out = at::empty({channels, n}, grid.options());
  AT_DISPATCH_FLOATING_TYPES(grid.scalar_type(), "trilinear", [&] {
    trilinear_kernel(grid.data_ptr<scalar_t>(), size, stride, channels, where.data_ptr<scalar_t>(),
                     out.data_ptr<scalar_t>(), n);
  });
  return out;
}

}  // namespace

TORCH_LIBRARY(magicclay_dense_grid, m) {
  m.def("trilinear(Tensor grid, Tensor points) -> Tensor");
}

TORCH_LIBRARY_IMPL(magicclay_dense_grid, CPU, m) {
  m.impl("trilinear", &trilinear);
}
