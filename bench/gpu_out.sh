# Sourced by the GPU scripts (gpu_suite.sh, gpu_diagnose.sh) as `. gpu_out.sh NAME DEFAULT_DIR`: sets
# `out`, the folder they write to, and `pack`, which they call after each section. The device tool
# brings back at most 8 files from $OUT, and a lease suite writes a dozen, so on the device ($OUT
# set) the files go to a staging folder and `pack` puts all of them into one $OUT/NAME.tar (written
# whole, then renamed: a call cut short still returns every section that ended). Unpack it here with
# `tar -xf <files_at>/NAME.tar -C DIR`. Without $OUT the files go to DEFAULT_DIR as they are.
gpu_out_name=${1:?usage: . gpu_out.sh NAME DEFAULT_DIR}
if [ -n "${OUT:-}" ]; then
  out=${GPU_STAGE:-/tmp/kdac_out}/$gpu_out_name  # GPU_STAGE: where the staging folders go
  rm -rf "$out" && mkdir -p "$out"
  pack() { tar -cf "$OUT/$gpu_out_name.tar.part" -C "$out" . && mv "$OUT/$gpu_out_name.tar.part" "$OUT/$gpu_out_name.tar"; }
else
  mkdir -p "${2:?}" && out=$(cd "$2" && pwd)
  pack() { :; }
fi
