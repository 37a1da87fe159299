#!/usr/bin/env bash
# Build the libFuzzer harnesses (clang, ASan + UBSan) into build-fuzz/ and run every
# firmware/fuzz/fuzz_*.c for FUZZ_SECONDS each (default 60) on its corpus
# firmware/fuzz/corpus/<name>/ (read only; new inputs go to build-fuzz/corpus/<name>/,
# crashes to fuzz-out/<name>/). `tools/fuzz.sh --short` runs a few seconds each (make test).
#   tools/fuzz.sh [SECONDS]    tools/fuzz.sh --short
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${FUZZ_SECONDS:-60}
case "${1:-}" in
  --short) seconds=${FUZZ_SHORT_SECONDS:-4} ;;
  "") ;;
  *) seconds=$1 ;;
esac
[[ $seconds =~ ^[0-9]+$ ]] || { echo "fuzz.sh: seconds must be an integer, got '$seconds'" >&2; exit 2; }

cmake -S . -B build-fuzz -G Ninja -Wno-dev -DCMAKE_C_COMPILER=clang -DCMAKE_BUILD_TYPE=RelWithDebInfo \
      -DBEAMCAL_FUZZ=ON -DBEAMCAL_SANITIZE=address,undefined -DBEAMCAL_NATIVE=OFF \
      -DCMAKE_C_FLAGS="-Wno-pass-failed" >/dev/null  # instrumentation defeats the SIMD pragmas
harnesses=()
for src in firmware/fuzz/fuzz_*.c; do
  harnesses+=("$(basename "$src" .c)")
done
cmake --build build-fuzz -j "${JOBS:-2}" --target "${harnesses[@]}"

status=0
for name in "${harnesses[@]}"; do
  seed=firmware/fuzz/corpus/$name
  work=build-fuzz/corpus/$name
  out=fuzz-out/$name
  mkdir -p "$seed" "$work" "$out"
  log=build-fuzz/$name.log
  echo "fuzz: $name for ${seconds}s (corpus $seed)"
  if ! build-fuzz/bin/"$name" -max_total_time="$seconds" -timeout=10 -rss_limit_mb=2048 \
        -print_final_stats=1 -artifact_prefix="$out/" "$work" "$seed" >"$log" 2>&1; then
    echo "fuzz: $name FAILED; see $log and $out/ (add the input to $seed once fixed)" >&2
    tail -n 30 "$log" >&2
    status=1
  else
    grep -E "stat::number_of_executed_units|stat::new_units_added" "$log" | tr '\n' ' ' | sed "s/^/fuzz: $name /"
    echo
  fi
done
exit $status
