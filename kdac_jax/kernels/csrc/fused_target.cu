// The per-state part of KDAC's KL-regularised target (eqs. 25 and 27) in one kernel: for each state,
// sort each of its 1 + n rows of N target-critic quantiles, then reduce the Boltzmann softmax over
// rows 1..n per sorted quantile index. Called from JAX through the XLA FFI (kdac_jax/kernels/fused_target.py
// builds and registers it).
//
// Input q [..., 1 + n, N] float32 (a state's rows: column 0 at the anchor action, 1..n at the
// Monte-Carlo actions) and eta [...] (each state's temperature). Outputs, each [..., N]:
//   anchor[i] = sorted(q[0])[i]
//   boltz[i]  = sum_j softmax_j(eta * sorted(q[j])[i]) * sorted(q[j])[i], j = 1..n
// Values only: no gradient flows into the target.
//
// One block per state. Each warp sorts whole rows in registers (a bitonic network over 32 lanes x
// ITEMS keys, the row padded to 32 * ITEMS with keys that sort last) and writes them, sorted, to a
// shared-memory tile [1 + n][N]; then each thread reduces one column of the tile. Only [..., N]
// outputs go back to memory, instead of the sorted [..., 1 + n, N] copy and its reductions.
//
// Order: the order of jnp.sort. Each value becomes its order-preserving 32-bit key; -0.0 and +0.0
// share the key of +0.0 and every NaN the key of the canonical NaN, above +inf, so the sorted values
// equal jnp.sort's (==, NaN where NaN) and are bit-equal except that a zero comes out as +0.0 and a
// NaN as the canonical NaN. The softmax follows jax.nn.softmax: x = eta * v, w = exp(x - max x) /
// sum exp(x - max x), then sum w * v; only the order of the sums differs from XLA's.
#include <cmath>
#include <cstdint>
#include <string>

#include <cuda_runtime.h>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kWarpThreads = 32;
constexpr int kWarpsPerBlock = 8;
constexpr int kMaxItems = 16;                     // rows of up to 32 * 16 = 512 quantiles
constexpr int64_t kMaxSharedBytes = 99 * 1024;    // the tile; fits every GPU from Ampere (sm_86) on
constexpr uint32_t kPadKey = 0xffffffffu;         // after every real key, NaN's included

__device__ __forceinline__ uint32_t OrderedKey(float v) {
  uint32_t u = __float_as_uint(v);
  if (v == 0.0f) u = 0u;          // -0.0 ties with +0.0
  if (isnan(v)) u = 0x7fc00000u;  // one NaN, above +inf
  return (u & 0x80000000u) ? ~u : (u | 0x80000000u);
}

__device__ __forceinline__ float KeyValue(uint32_t key) {
  return __uint_as_float((key & 0x80000000u) ? (key & 0x7fffffffu) : ~key);
}

// Ascending bitonic sort of a warp's 32 * ITEMS keys; key k of lane l is element l * ITEMS + k.
// Strides below ITEMS compare within a lane, larger ones across lanes (one shuffle per key).
template <int ITEMS>
__device__ __forceinline__ void WarpBitonicSort(uint32_t (&keys)[ITEMS], int lane) {
#pragma unroll
  for (int size = 2; size <= kWarpThreads * ITEMS; size <<= 1) {
#pragma unroll
    for (int stride = size >> 1; stride > 0; stride >>= 1) {
      if (stride >= ITEMS) {
        const int lane_stride = stride / ITEMS;
        const bool lower = (lane & lane_stride) == 0;
        const bool ascending = ((lane * ITEMS) & size) == 0;
#pragma unroll
        for (int k = 0; k < ITEMS; ++k) {
          const uint32_t other = __shfl_xor_sync(0xffffffffu, keys[k], lane_stride);
          keys[k] = (lower == ascending) ? min(keys[k], other) : max(keys[k], other);
        }
      } else {
#pragma unroll
        for (int k = 0; k < ITEMS; ++k) {
          const int partner = k ^ stride;
          if (partner > k) {
            const bool ascending = ((lane * ITEMS + k) & size) == 0;
            const uint32_t a = keys[k], b = keys[partner];
            keys[k] = ascending ? min(a, b) : max(a, b);
            keys[partner] = ascending ? max(a, b) : min(a, b);
          }
        }
      }
    }
  }
}

template <int ITEMS>
__global__ void __launch_bounds__(kWarpsPerBlock * kWarpThreads)
FusedTargetKernel(const float* __restrict__ q, const float* __restrict__ eta,
                  float* __restrict__ anchor, float* __restrict__ boltz, int rows, int width) {
  extern __shared__ float tile[];  // [rows][width], each row sorted
  const int warp = threadIdx.x / kWarpThreads, lane = threadIdx.x % kWarpThreads;
  const int64_t state = blockIdx.x;
  const float* in = q + state * rows * width;
  for (int r = warp; r < rows; r += kWarpsPerBlock) {
    uint32_t keys[ITEMS];
#pragma unroll
    for (int k = 0; k < ITEMS; ++k) {  // striped load (coalesced); the sort does not care where keys start
      const int col = k * kWarpThreads + lane;
      keys[k] = col < width ? OrderedKey(in[r * width + col]) : kPadKey;
    }
    WarpBitonicSort<ITEMS>(keys, lane);
#pragma unroll
    for (int k = 0; k < ITEMS; ++k) {
      const int rank = lane * ITEMS + k;
      if (rank < width) tile[r * width + rank] = KeyValue(keys[k]);
    }
  }
  __syncthreads();
  const float temperature = eta[state];
  for (int i = threadIdx.x; i < width; i += blockDim.x) {
    float top = -INFINITY;
    for (int j = 1; j < rows; ++j) top = fmaxf(top, temperature * tile[j * width + i]);
    float total = 0.0f;
    for (int j = 1; j < rows; ++j) total += expf(temperature * tile[j * width + i] - top);
    float mean = 0.0f;
    for (int j = 1; j < rows; ++j) {
      const float v = tile[j * width + i];
      mean += (expf(temperature * v - top) / total) * v;
    }
    anchor[state * width + i] = tile[i];
    boltz[state * width + i] = mean;
  }
}

template <int ITEMS>
cudaError_t Launch(cudaStream_t stream, const float* q, const float* eta, float* anchor, float* boltz,
                   int64_t states, int rows, int width) {
  const size_t shared = static_cast<size_t>(rows) * width * sizeof(float);
  if (shared > 48 * 1024) {
    const cudaError_t err = cudaFuncSetAttribute(
        FusedTargetKernel<ITEMS>, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(shared));
    if (err != cudaSuccess) return err;
  }
  FusedTargetKernel<ITEMS><<<static_cast<unsigned>(states), kWarpsPerBlock * kWarpThreads, shared, stream>>>(
      q, eta, anchor, boltz, rows, width);
  return cudaGetLastError();
}

ffi::Error FusedTargetImpl(cudaStream_t stream, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> eta,
                           ffi::ResultBuffer<ffi::F32> anchor, ffi::ResultBuffer<ffi::F32> boltz) {
  const auto dims = q.dimensions();
  if (dims.size() < 2) return ffi::Error::InvalidArgument("kdac_fused_target: q must be [..., 1 + n, N]");
  const int64_t width = dims[dims.size() - 1], rows = dims[dims.size() - 2];
  if (width < 1 || width > kWarpThreads * kMaxItems)
    return ffi::Error::InvalidArgument("kdac_fused_target: rows of " + std::to_string(width) +
                                       " quantiles; 1 to " + std::to_string(kWarpThreads * kMaxItems));
  if (rows < 2) return ffi::Error::InvalidArgument("kdac_fused_target: needs 1 + n >= 2 rows a state");
  if (rows * width * static_cast<int64_t>(sizeof(float)) > kMaxSharedBytes)
    return ffi::Error::InvalidArgument("kdac_fused_target: (1 + n) * N * 4 bytes exceeds " +
                                       std::to_string(kMaxSharedBytes));
  const int64_t states = static_cast<int64_t>(q.element_count()) / (rows * width);
  if (static_cast<int64_t>(eta.element_count()) != states)
    return ffi::Error::InvalidArgument("kdac_fused_target: eta has " + std::to_string(eta.element_count()) +
                                       " values for " + std::to_string(states) + " states");
  if (states == 0) return ffi::Error::Success();
  if (states > 0x7fffffff) return ffi::Error::InvalidArgument("kdac_fused_target: too many states");
  const float* in = q.typed_data();
  const float* temperature = eta.typed_data();
  float* out_anchor = anchor->typed_data();
  float* out_boltz = boltz->typed_data();
  const int r = static_cast<int>(rows), w = static_cast<int>(width);
  cudaError_t err;
  if (w <= 32) err = Launch<1>(stream, in, temperature, out_anchor, out_boltz, states, r, w);
  else if (w <= 64) err = Launch<2>(stream, in, temperature, out_anchor, out_boltz, states, r, w);
  else if (w <= 128) err = Launch<4>(stream, in, temperature, out_anchor, out_boltz, states, r, w);
  else if (w <= 256) err = Launch<8>(stream, in, temperature, out_anchor, out_boltz, states, r, w);
  else err = Launch<16>(stream, in, temperature, out_anchor, out_boltz, states, r, w);
  if (err != cudaSuccess) return ffi::Error::Internal(std::string("kdac_fused_target: ") + cudaGetErrorString(err));
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(KdacFusedTarget, FusedTargetImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::PlatformStream<cudaStream_t>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
