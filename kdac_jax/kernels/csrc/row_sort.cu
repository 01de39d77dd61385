// Row sort for the quantile critic's outputs: ascending along the last axis of a float32 array, one
// warp per row, with the permutation (the argsort) beside the sorted values. Called from JAX through
// the XLA FFI (kdac_jax/kernels/cuda_sort.py builds and registers it).
//
// Why a kernel of our own: for rows of a few hundred values XLA:GPU emits a generic bitonic sort with
// one row per block. Here each row is one warp's register tile (32 lanes x ITEMS keys), sorted by
// CUB's warp merge sort, so a block of kWarpsPerBlock warps sorts that many rows.
//
// Order: the order of jnp.sort. -0.0 and +0.0 compare equal, NaN (any sign, any payload) sorts after
// +inf. Each key is the value's order-preserving 32-bit pattern in the high word and its column in
// the low word, so ties break by column (the sort is stable) and one 64-bit compare decides.
// Padding columns (n < 32 * ITEMS) get the all-ones key, after every real column.
#include <cstdint>
#include <string>

#include <cub/warp/warp_merge_sort.cuh>
#include <cuda_runtime.h>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kWarpThreads = 32;
constexpr int kWarpsPerBlock = 4;
constexpr int kMaxItems = 16;  // rows of up to 32 * 16 = 512 values

__device__ __forceinline__ uint32_t OrderedBits(float v) {
  uint32_t u = __float_as_uint(v);
  if (v == 0.0f) u = 0u;                      // -0.0 ties with +0.0
  if (isnan(v)) u = 0x7fc00000u;              // one NaN, above +inf
  return (u & 0x80000000u) ? ~u : (u | 0x80000000u);
}

struct Less {
  __device__ __forceinline__ bool operator()(const uint64_t& a, const uint64_t& b) const { return a < b; }
};

template <int ITEMS>
__global__ void __launch_bounds__(kWarpsPerBlock * kWarpThreads)
RowSortKernel(const float* __restrict__ x, float* __restrict__ y, int32_t* __restrict__ perm,
              int64_t rows, int n) {
  using WarpSort = cub::WarpMergeSort<uint64_t, ITEMS, kWarpThreads>;
  union Shared {
    typename WarpSort::TempStorage sort;
    uint64_t sorted[kWarpThreads * ITEMS];
  };
  __shared__ Shared shared[kWarpsPerBlock];
  const int warp = threadIdx.x / kWarpThreads, lane = threadIdx.x % kWarpThreads;
  const int64_t row = static_cast<int64_t>(blockIdx.x) * kWarpsPerBlock + warp;
  if (row >= rows) return;  // a whole warp at once: every sync below is warp-wide
  const float* in = x + row * n;

  uint64_t keys[ITEMS];  // striped load (coalesced); the sort does not care where keys start
#pragma unroll
  for (int k = 0; k < ITEMS; ++k) {
    const int col = k * kWarpThreads + lane;
    keys[k] = col < n ? (static_cast<uint64_t>(OrderedBits(in[col])) << 32) | static_cast<uint32_t>(col)
                      : ~0ull;
  }
  WarpSort(shared[warp].sort).Sort(keys, Less());
  __syncwarp();  // the temp storage is reused for the sorted tile
#pragma unroll
  for (int k = 0; k < ITEMS; ++k) shared[warp].sorted[lane * ITEMS + k] = keys[k];
  __syncwarp();
  for (int j = lane; j < n; j += kWarpThreads) {  // striped, coalesced store
    const int col = static_cast<int>(shared[warp].sorted[j] & 0xffffffffu);
    y[row * n + j] = in[col];  // the value itself, so -0.0 and NaN payloads come out unchanged
    perm[row * n + j] = col;
  }
}

template <int ITEMS>
void Launch(cudaStream_t stream, const float* x, float* y, int32_t* perm, int64_t rows, int n) {
  const int64_t blocks = (rows + kWarpsPerBlock - 1) / kWarpsPerBlock;
  RowSortKernel<ITEMS><<<static_cast<unsigned>(blocks), kWarpsPerBlock * kWarpThreads, 0, stream>>>(
      x, y, perm, rows, n);
}

ffi::Error RowSortImpl(cudaStream_t stream, ffi::Buffer<ffi::F32> x, ffi::ResultBuffer<ffi::F32> y,
                       ffi::ResultBuffer<ffi::S32> perm) {
  const auto dims = x.dimensions();
  if (dims.size() == 0) return ffi::Error::InvalidArgument("kdac_row_sort: the input is a scalar");
  const int64_t n = dims.back();
  if (n > kWarpThreads * kMaxItems)
    return ffi::Error::InvalidArgument("kdac_row_sort: rows of " + std::to_string(n) +
                                       " values; at most " + std::to_string(kWarpThreads * kMaxItems));
  const int64_t rows = n == 0 ? 0 : static_cast<int64_t>(x.element_count()) / n;
  if (rows == 0) return ffi::Error::Success();
  if ((rows + kWarpsPerBlock - 1) / kWarpsPerBlock > 0x7fffffff)
    return ffi::Error::InvalidArgument("kdac_row_sort: too many rows (" + std::to_string(rows) + ")");
  const float* in = x.typed_data();
  float* out = y->typed_data();
  int32_t* idx = perm->typed_data();
  const int width = static_cast<int>(n);
  if (width <= 32) Launch<1>(stream, in, out, idx, rows, width);
  else if (width <= 64) Launch<2>(stream, in, out, idx, rows, width);
  else if (width <= 128) Launch<4>(stream, in, out, idx, rows, width);
  else if (width <= 256) Launch<8>(stream, in, out, idx, rows, width);
  else Launch<16>(stream, in, out, idx, rows, width);
  const cudaError_t err = cudaGetLastError();
  if (err != cudaSuccess) return ffi::Error::Internal(std::string("kdac_row_sort: ") + cudaGetErrorString(err));
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(KdacRowSort, RowSortImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::PlatformStream<cudaStream_t>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>());
