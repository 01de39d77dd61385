"""This package's GPU kernels: for the XLA FFI the build and registration harness (`cuda_ffi`),
the warp-per-row quantile sort (`cuda_sort`) and the fused KL target (`fused_target`), with their
`.cu` sources in `csrc/`, each built with nvcc on first use; the target critic's pass as a
Pallas (Triton) kernel (`pallas_target`), which Pallas's interpreter also runs on a CPU; and the
quantiles' row sort as a sorting network of XLA's elementwise operations (`sorting_network`), the
sort KDAC uses on a CPU."""
