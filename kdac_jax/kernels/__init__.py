"""This package's CUDA kernels for the XLA FFI: the build and registration harness (`cuda_ffi`),
the warp-per-row quantile sort (`cuda_sort`) and the fused KL target (`fused_target`), with their
`.cu` sources in `csrc/`. Each is built with nvcc on first use; on other devices nothing here runs."""
