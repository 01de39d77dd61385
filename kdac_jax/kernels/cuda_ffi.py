"""Building and registering this package's CUDA kernels (`kdac_jax/kernels/csrc/*.cu`) for the XLA FFI.

Each kernel is a `.cu` file compiled with nvcc on first use into a shared library (seconds; cached,
keyed by the source, the jax version and the target architectures, so a change of any of them is a
new build, never a stale hit) whose exported handler is registered with XLA under a target name.
"""

import ctypes
import functools
import hashlib
import os
import pathlib
import shutil
import subprocess
import tempfile

import jax

from kdac_jax.config import ConfigError

CSRC = pathlib.Path(__file__).resolve().parent / "csrc"
DEFAULT_ARCHS = ("80", "90")
"""GPU architectures compiled ahead (Ampere, Hopper) plus PTX of the last, which the driver JIT-compiles
for newer ones. KDAC_CUDA_ARCHS (comma-separated, e.g. `90`) overrides them."""


def cache_dir() -> pathlib.Path:
    """Where built libraries live: $KDAC_JAX_CACHE, else ~/.cache/kdac_jax."""
    root = os.environ.get("KDAC_JAX_CACHE") or pathlib.Path.home() / ".cache" / "kdac_jax"
    return pathlib.Path(root)


def find_nvcc(field: str) -> str:
    """nvcc on PATH or in $CUDA_HOME/bin; `field` (e.g. "sort_kernel='cuda'") names what needs it."""
    home = os.environ.get("CUDA_HOME")
    in_home = pathlib.Path(home, "bin", "nvcc") if home else None
    nvcc = shutil.which("nvcc") or (str(in_home) if in_home and in_home.exists() else None)
    if nvcc is None:
        name, _ = field.split("=")
        raise ConfigError(f"{field} is invalid here: building its kernel needs nvcc (the CUDA "
                          f"compiler) on PATH or in $CUDA_HOME/bin; install the CUDA toolkit or use "
                          f"{name}='xla'")
    return nvcc


def target_archs() -> tuple[str, ...]:
    return tuple(a for a in os.environ.get("KDAC_CUDA_ARCHS", "").split(",") if a) or DEFAULT_ARCHS


def nvcc_command(nvcc: str, source: pathlib.Path, output: pathlib.Path) -> list[str]:
    """The compile line of one kernel library."""
    archs = target_archs()
    gencode = [f"-gencode=arch=compute_{a},code=sm_{a}" for a in archs]
    gencode.append(f"-gencode=arch=compute_{archs[-1]},code=compute_{archs[-1]}")
    return [nvcc, "-O3", "-std=c++17", "-shared", "-Xcompiler", "-fPIC,-Wno-return-type",
            "-diag-suppress", "940,2473", *gencode, f"-I{jax.ffi.include_dir()}", str(source),
            "-o", str(output)]


def library_path(source: pathlib.Path) -> pathlib.Path:
    """Keyed by the source, the jax version (its FFI headers) and the target architectures."""
    key = source.read_bytes() + f"{jax.__version__} {','.join(target_archs())}".encode()
    digest = hashlib.sha256(key).hexdigest()[:16]
    return cache_dir() / f"lib{source.stem}-{digest}.so"


def build(source: pathlib.Path, field: str) -> pathlib.Path:
    """The kernel library of `source`, compiled now unless a build of it for this jax exists."""
    path = library_path(source)
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:  # built aside, moved in whole
        partial = pathlib.Path(tmp) / path.name
        done = subprocess.run(nvcc_command(find_nvcc(field), source, partial), capture_output=True,
                              text=True)
        if done.returncode != 0:
            raise RuntimeError(f"nvcc failed to build {source.name} (exit {done.returncode}):\n"
                               f"{done.stderr[-4000:]}")
        os.replace(partial, path)
    return path


@functools.cache
def _register(path: str, target_name: str, symbol: str) -> None:
    library = ctypes.cdll.LoadLibrary(path)
    jax.ffi.register_ffi_target(target_name, jax.ffi.pycapsule(getattr(library, symbol)),
                                platform="CUDA")


def ensure_available(source: pathlib.Path, target_name: str, symbol: str, field: str) -> None:
    """Checks that this process can run the kernel (a CUDA backend), then builds and registers it.
    Raises ConfigError naming `field` and what is missing, before anything is compiled."""
    backend = jax.default_backend()
    if backend != "gpu":
        name, _ = field.split("=")
        raise ConfigError(f"{field} is invalid here: it runs on a CUDA GPU and this process's JAX "
                          f"backend is {backend}; use {name}='xla'")
    _register(str(build(source, field)), target_name, symbol)
